"""The README's main job: ``python -m diffskill_ros.demo`` (its ROS path is the evaluate --through-ros
episode, tested in tests/ros/test_plan_execute.py)."""

import json

from diffskill_ros.demo import main


def test_scripted_demo_writes_strip_and_summary(tmp_path, capsys):
    assert main(["--scripted", "--profile", "tiny", "--steps", "10", "--out", str(tmp_path), "--json"]) == 0
    out = capsys.readouterr().out
    summary = json.loads(out.strip().splitlines()[-1])
    assert "normalized improvement" in out and -1.0 < summary["normalized_improvement"] <= 1.0
    assert (tmp_path / "summary.json").exists() and (tmp_path / summary["strip"].split("/")[-1]).stat().st_size > 0


def test_main_job_without_models_says_how_to_build_them(tmp_path, capsys):
    assert main(["--models", str(tmp_path / "missing"), "--out", str(tmp_path)]) == 1
    assert "train_bundled.sh" in capsys.readouterr().err
