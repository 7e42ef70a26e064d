"""evaluation.placement: the dough's centroid after a skill against its goal's (slope, correlation)."""

import dataclasses
import json

import numpy as np
import pytest

from diffskill_ros.data.synthetic import make_synthetic_trajectory
from diffskill_ros.data.trajectory import trajectory_filename, write_trajectory
from diffskill_ros.evaluation.placement import main, placement_stats


def _write(directory, goal_x, end_x, start_x, skill="spatula"):
    """Synthetic demos whose goal / last / first frame centroids sit at the given x (m)."""
    directory.mkdir(parents=True, exist_ok=True)
    for i, (g, e, s) in enumerate(zip(goal_x, end_x, start_x)):
        t = make_synthetic_trajectory(("rolling_pin", "spatula"), skill, i, T=4, seed=0, particles=True)
        parts = t.particles.copy()
        parts[0, :, 0] += s - parts[0, :, 0].mean()
        parts[-1, :, 0] += e - parts[-1, :, 0].mean()
        goal = t.goal_particles.copy()
        goal[:, 0] += g - goal[:, 0].mean()
        write_trajectory(directory / trajectory_filename("train", i, skill),
                         dataclasses.replace(t, particles=parts, goal_particles=goal))


def test_a_skill_that_tracks_its_goal_has_slope_one_and_one_that_ignores_it_slope_zero(tmp_path):
    goal = np.array([0.25, 0.28, 0.31, 0.35])
    _write(tmp_path / "d", goal, goal + 0.01, np.full(4, 0.26))
    end = placement_stats(tmp_path / "d", at="end")
    assert end["n"] == 4 and end["slope"] == pytest.approx(1.0, abs=1e-4)
    assert end["corr"] == pytest.approx(1.0, abs=1e-4)
    assert end["median_abs_diff"] == pytest.approx(0.01, abs=1e-5)
    assert end["goal_mean"] == pytest.approx(goal.mean(), abs=1e-5)
    start = placement_stats(tmp_path / "d", at="start")
    assert start["slope"] == pytest.approx(0.0, abs=1e-4) and np.isnan(start["corr"])
    assert start["dough_mean"] == pytest.approx(0.26, abs=1e-5)


def test_skill_filter_bad_arguments_and_the_cli(tmp_path, capsys):
    _write(tmp_path / "d", [0.3, 0.32], [0.2, 0.4], [0.3, 0.3])
    with pytest.raises(ValueError, match="no demos"):
        placement_stats(tmp_path / "d", skill="rolling_pin")
    with pytest.raises(ValueError, match="axis"):
        placement_stats(tmp_path / "d", axis="w")
    assert main([str(tmp_path / "d"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out.strip())
    assert doc["n"] == 2 and doc["slope"] == pytest.approx(10.0, rel=1e-3)
    assert main([str(tmp_path / "empty_dir_that_is_missing")]) == 2
    assert "no demos" in capsys.readouterr().err


def test_an_evaluate_json_is_measured_where_its_first_skill_ended(tmp_path):
    eps = [{"index": i, "centroid_after_skill": [[0.2 + 0.5 * g, 0.1, 0.5], [g, 0.1, 0.5]],
            "goal_centroid": [g, 0.08, 0.5]} for i, g in enumerate((0.26, 0.30, 0.34))]
    eps.append({"index": 3, "normalized_improvement": 0.5})  # a row from before centroids: skipped
    path = tmp_path / "LiftSpread_diffskill.json"
    path.write_text(json.dumps({"episodes": eps}))
    first = placement_stats(path)
    assert first["n"] == 3 and first["slope"] == pytest.approx(0.5) and first["corr"] == pytest.approx(1.0)
    assert placement_stats(path, after_skill=1)["median_abs_diff"] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="no episodes with centroids"):
        placement_stats(path, after_skill=5)


def test_imitation_gap_rows_measure_the_policy_from_each_demo_start(tmp_path):
    """An imitation_gap JSON: --at start reads the rebuilt starts, --at end where the policy left the dough."""
    goal = [0.25, 0.30, 0.35]
    rows = [{"skill": "rolling_pin", "start_centroid": [0.2, 0.1, 0.5], "policy_centroid": [g, 0.1, 0.5],
             "demo_centroid": [g, 0.1, 0.5], "goal_centroid": [g, 0.1, 0.5]} for g in goal]
    rows.append({"skill": "spatula", "start_centroid": [0.6, 0.1, 0.5], "policy_centroid": [0.3, 0.1, 0.5],
                 "goal_centroid": [0.3, 0.1, 0.5]})
    rows.append({"skill": "rolling_pin", "demo_ni": 0.5})  # a row from before centroids: skipped
    f = tmp_path / "imitation_gap.json"
    f.write_text(json.dumps({"data": "d", "models": "m", "summary": [], "rows": rows}))
    end = placement_stats(f, skill="rolling_pin", at="end")
    assert end["n"] == 3 and end["slope"] == pytest.approx(1.0) and end["median_abs_diff"] == pytest.approx(0.0)
    start = placement_stats(f, skill="rolling_pin", at="start")
    assert start["slope"] == pytest.approx(0.0, abs=1e-9) and start["dough_mean"] == pytest.approx(0.2)
    assert placement_stats(f, at="start")["n"] == 4
    with pytest.raises(ValueError, match="imitation-gap rows with centroids of skill 'knife'"):
        placement_stats(f, skill="knife")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json: not readable as JSON"):
        placement_stats(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text(json.dumps({"summary": []}))
    with pytest.raises(ValueError, match="neither an evaluate run"):
        placement_stats(tmp_path / "other.json")
