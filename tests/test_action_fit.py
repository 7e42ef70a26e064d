"""evaluation.action_fit: each policy on its demos' frames, per split of the run that trained it."""

import json

import numpy as np
import pytest
import torch

from diffskill_ros.data import make_synthetic_dataset
from diffskill_ros.evaluation.action_fit import _dim_stats, action_fit, main
from diffskill_ros.train import TrainConfig
from diffskill_ros.train.finetune import FinetuneConfig, finetune_policies
from diffskill_ros.train.run import train_run

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("fit")
    make_synthetic_dataset(root / "data", n_traj=10, T=4, seed=0)
    make_synthetic_dataset(root / "other", n_traj=4, T=4, seed=5)
    cfg = TrainConfig(vae_epochs=1, skill_epochs=1, bc_epochs=0, batch_size=16, vae_batch_size=16, n_buffer_neg=16,
                      n_random_neg=16, head_hidden=(16,), tensorboard=False, progress=False, val_fraction=0.2)
    train_run(root / "data", root / "run", cfg)
    return root


def test_statistics_measure_amplitude_and_agreement():
    rng = np.random.default_rng(0)
    demo = rng.normal(size=(200, 3))
    demo[:, 2] = 0.5  # a saturated dimension: no spread, no correlation
    s = _dim_stats(demo, np.c_[0.5 * demo[:, 0], -demo[:, 1], np.full(200, 0.4)])
    assert s["slope"][0] == pytest.approx(0.5) and s["corr"][0] == pytest.approx(1.0)
    assert s["slope"][1] == pytest.approx(-1.0) and s["corr"][1] == pytest.approx(-1.0)
    assert np.isnan(s["slope"][2]) and np.isnan(s["corr"][2]) and s["mse"][2] == pytest.approx(0.01)
    assert s["policy_std"][0] == pytest.approx(0.5 * s["demo_std"][0])


def test_rows_follow_the_runs_split_and_other_data_is_all(run, tmp_path, capsys):
    rows = action_fit(run / "data", run / "run")
    assert {(r["skill"], r["split"]) for r in rows} == {(t, s) for t in ("rolling_pin", "spatula") for s in ("train", "val")}
    pin = next(r for r in rows if (r["skill"], r["split"]) == ("rolling_pin", "train"))
    assert pin["demos"] == 8 and pin["frames"] == 32 and len(pin["corr"]) == 4  # the pin's 4 action dims
    assert all(np.isfinite(pin["mse"])) and min(pin["demo_std"]) >= 0
    assert [r["split"] for r in action_fit(run / "other", run / "run", skills=["spatula"])] == ["all"]
    # a fine-tune on the run's own dataset trained under its own split: the run's split no longer holds
    finetune_policies(run / "data", tmp_path / "ft", FinetuneConfig(init=str(run / "run"), epochs=1, progress=False))
    assert {r["split"] for r in action_fit(run / "data", tmp_path / "ft")} == {"all"}
    assert main(["--data", str(run / "data"), "--models", str(run / "run"), "--skills", "spatula", "--json"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [x["split"] for x in lines] == ["train", "val"] and len(lines[0]["slope"]) == 6
    assert main(["--data", str(run / "data"), "--models", str(run / "run"), "--max-demos", "1"]) == 0
    assert "| rolling_pin | train | 1 | 4 |" in capsys.readouterr().out
    assert main(["--data", str(run / "data"), "--models", str(run / "run"), "--skills", "knife"]) == 2
    assert "not ['knife']" in capsys.readouterr().err
