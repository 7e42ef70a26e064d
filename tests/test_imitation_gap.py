"""The closed-loop imitation gap: policies run from their own demos' (and chain demos') starts."""

import json

import numpy as np
import pytest

from diffskill_ros.evaluation.imitation_gap import build_parser, main, measure
from diffskill_ros.generate import generate

H = 3


@pytest.fixture(scope="module")
def demos_and_run(tmp_path_factory):
    from diffskill_ros.train import TrainConfig
    from diffskill_ros.train.run import train_run
    root = tmp_path_factory.mktemp("gap")
    gen = lambda **kw: generate("LiftSpread", 1, root / "ds", workers=0, profile="tiny", iterations=0, progress=False,
                                horizon=H, log=lambda s: None, start=0, stages=["spatula_sphere->flat_box"], **kw)
    assert gen(skills=["spatula"])["done"] == 1
    assert gen(skills=["rolling_pin"], after="spatula")["done"] == 1
    cfg = TrainConfig(vae_epochs=1, skill_epochs=1, bc_epochs=0, batch_size=4, vae_batch_size=4, n_buffer_neg=4,
                      n_random_neg=4, head_hidden=(16,), tensorboard=False, progress=False, stage="vae")
    train_run(root / "ds", root / "run", cfg)
    from dataclasses import replace
    train_run(root / "ds", root / "run", replace(cfg, stage="skills"))
    return root / "ds", root / "run"


def test_replaying_each_demo_closes_the_gap_and_chain_starts_are_rebuilt(demos_and_run):
    from diffskill_ros.data.trajectory import read_trajectory
    data, run = demos_and_run

    def replay(tr):
        """A 'policy' that plays the demo's own actions back, never done."""
        it = iter(tr.actions)
        return lambda tool, obs, goal: (np.asarray(next(it), np.float64), 0.0)

    rows = measure(data, run, progress=False, policy=replay)
    assert sorted(r.skill for r in rows) == ["rolling_pin", "spatula"]
    chain = next(r for r in rows if r.skill == "rolling_pin")
    assert chain.stage.startswith("after_spatula") and chain.file.endswith("-after-spatula.npz")
    for r in rows:
        assert r.start_error_m <= 1e-6, r  # the start (the chain's through its spatula demo) is the demo's
        assert r.policy_steps == H
        assert r.policy_ni == pytest.approx(r.demo_ni, abs=1e-6), r
        own = read_trajectory(data / r.file).meta.normalized_improvement
        assert np.isfinite(r.demo_ni) and r.demo_ni == pytest.approx(own, abs=0.05)
        # where the dough is: the replay ends where the demo did; start and goal are the demo's
        tr = read_trajectory(data / r.file)
        np.testing.assert_allclose(r.policy_centroid, r.demo_centroid, atol=1e-5)
        np.testing.assert_allclose(r.demo_centroid, tr.particles[-1].mean(0), atol=1e-6)
        np.testing.assert_allclose(r.start_centroid, tr.particles[0].mean(0), atol=1e-5)
        np.testing.assert_allclose(r.goal_centroid, tr.goal_particles.mean(0), atol=1e-6)
        assert len(r.goal_centroid) == 3


def test_cli_runs_the_trained_policies_and_writes_json_and_plot(demos_and_run, tmp_path, capsys):
    data, run = demos_and_run
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["--help"])
    assert e.value.code == 0
    assert main(["--data", str(data), "--models", str(run), "--skills", "rolling_pin", "--out", str(tmp_path),
                 "--no-progress", "--done-threshold", "2"]) == 0
    doc = json.loads((tmp_path / "imitation_gap.json").read_text())
    assert [r["skill"] for r in doc["rows"]] == ["rolling_pin"] and doc["rows"][0]["policy_steps"] == H
    assert doc["summary"][0]["n"] == 1 and (tmp_path / "imitation_gap.png").stat().st_size > 0
    assert "rolling_pin" in capsys.readouterr().out
    with pytest.raises(ValueError, match="not \\['knife'\\]"):
        measure(data, run, skills=["knife"], progress=False)


def test_demos_select_files_and_unknown_ones_are_named(demos_and_run):
    data, run = demos_and_run
    (spat,) = [p.name for p in data.glob("*_spatula.npz")]
    rows = measure(data, run, progress=False, demos=[spat])
    assert [r.file for r in rows] == [spat]
    with pytest.raises(ValueError, match="no demos"):
        measure(data, run, progress=False, demos=["nope.npz"])
