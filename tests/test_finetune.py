"""Policy fine-tune (DAgger-style, ``train.finetune``) on tiny synthetic data: only the named
tools' policies change, held-out loss never ends above where it began, plans stay reusable."""

import json

import pytest
import torch

from diffskill_ros.data import make_synthetic_dataset
from diffskill_ros.evaluation.config import EvalConfig
from diffskill_ros.models import load_skill_models
from diffskill_ros.models.checkpoint import planning_weights_digest
from diffskill_ros.train import TrainConfig
from diffskill_ros.train.finetune import FinetuneConfig, finetune_policies, main
from diffskill_ros.train.run import train_run

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A briefly trained run (every part) and a second dataset of other configurations."""
    root = tmp_path_factory.mktemp("finetune")
    make_synthetic_dataset(root / "old", n_traj=12, T=4, seed=0)
    make_synthetic_dataset(root / "new", n_traj=10, T=6, seed=3)
    cfg = TrainConfig(vae_epochs=2, skill_epochs=1, bc_epochs=1, batch_size=16, vae_batch_size=16, n_buffer_neg=16,
                      n_random_neg=16, head_hidden=(32, 32), policy_ensemble=2, tensorboard=False, progress=False)
    train_run(root / "old", root / "run", cfg)
    return root


def _file_bytes(path):
    return path.read_bytes()


def test_only_the_named_policy_moves_and_the_held_out_loss_does_not_rise(base, tmp_path):
    out = tmp_path / "ft"
    m = finetune_policies(base / "new", out, FinetuneConfig(init=str(base / "run"), tools=("rolling_pin",), epochs=4,
                                                            lr=1e-3, progress=False))
    a, b = load_skill_models(base / "run", parts=("vae", "skills", "bc")), load_skill_models(out, parts=("vae", "skills", "bc"))
    moved = {k for k, v in a.state_dict().items() if not torch.equal(b.state_dict()[k], v)}
    assert moved and all(k.startswith("policies.0.") for k in moved)  # rolling_pin is tool 0
    assert _file_bytes(out / "vae.safetensors") == _file_bytes(base / "run" / "vae.safetensors")
    assert _file_bytes(out / "bc.safetensors") == _file_bytes(base / "run" / "bc.safetensors")
    # each member keeps its best held-out epoch, the starting weights included
    assert m["finetune/after/val_loss"] <= m["finetune/before/val_loss"]
    assert m["finetune/after/val_loss"] < m["finetune/before/val_loss"]  # a few epochs on new data do help here
    assert m["finetune/tools"] == ["rolling_pin"] and m["finetune/n_val"] >= 1
    assert "action_mse/rolling_pin" not in m and "action_mse/spatula" in m  # the stale metric goes, the kept stays
    doc = json.loads((out / "checkpoint.json").read_text())
    old = json.loads((base / "run" / "checkpoint.json").read_text())
    assert doc["dataset_manifest_sha256"] == old["dataset_manifest_sha256"]  # what the VAE and heads learnt on
    assert doc["extra"]["finetunes"][0]["tools"] == ["rolling_pin"]
    assert (out / "loss_curves.png").stat().st_size > 0
    # the plans of the starting models are this run's plans; its episodes are its own
    before, after = EvalConfig(models=str(base / "run")), EvalConfig(models=str(out))
    assert before.plan_fingerprint() == after.plan_fingerprint() and before.fingerprint() != after.fingerprint()
    assert planning_weights_digest(out) == planning_weights_digest(base / "run") is not None


def test_a_float16_bundle_and_its_fine_tune_share_plans(base, tmp_path):
    """The bundle's float16 heads, cast to float32 in the fine-tuned run, are the same heads."""
    from diffskill_ros.models.export import export_bundle
    export_bundle(base / "run", tmp_path / "bundle", half=("skills", "bc"))
    finetune_policies(base / "new", tmp_path / "ft", FinetuneConfig(init=str(tmp_path / "bundle"), epochs=1,
                                                                    progress=False))
    a, b = EvalConfig(models=str(tmp_path / "bundle")), EvalConfig(models=str(tmp_path / "ft"))
    assert a.plan_fingerprint() == b.plan_fingerprint() and a.fingerprint() != b.fingerprint()
    assert a.plan_fingerprint() != EvalConfig(models=str(base / "run")).plan_fingerprint()  # rounded heads


def test_a_bundle_saved_before_feasibility_ensembles_and_its_fine_tune_share_plans(base, tmp_path):
    """A bundle whose checkpoint predates ``feasibility_ensemble`` (one member, the key absent) and
    its fine-tune, which records the key, plan alike; a real ensemble does not."""
    import shutil
    old = tmp_path / "old"
    shutil.copytree(base / "run", old)
    doc = json.loads((old / "checkpoint.json").read_text())
    assert doc["config"].pop("feasibility_ensemble") == 1
    (old / "checkpoint.json").write_text(json.dumps(doc))
    finetune_policies(base / "new", tmp_path / "ft", FinetuneConfig(init=str(old), epochs=1, progress=False))
    assert json.loads((tmp_path / "ft" / "checkpoint.json").read_text())["config"]["feasibility_ensemble"] == 1
    a, b = EvalConfig(models=str(old)), EvalConfig(models=str(tmp_path / "ft"))
    assert a.plan_fingerprint() == b.plan_fingerprint() and a.fingerprint() != b.fingerprint()
    doc["config"]["feasibility_ensemble"] = 3
    (old / "checkpoint.json").write_text(json.dumps(doc))
    assert EvalConfig(models=str(old)).plan_fingerprint() != b.plan_fingerprint()


def test_heads_change_the_plan_fingerprint(base, tmp_path):
    import shutil

    from diffskill_ros.models.checkpoint import save_checkpoint
    run = tmp_path / "run"
    shutil.copytree(base / "run", run)
    models = load_skill_models(run, parts=("vae", "skills", "bc"))
    before = EvalConfig(models=str(run)).plan_fingerprint()
    with torch.no_grad():
        next(models.feasibility[1].parameters()).add_(0.01)
    info = json.loads((run / "checkpoint.json").read_text())
    save_checkpoint(run, models, ["skills"], info["dataset_manifest_sha256"])
    assert EvalConfig(models=str(run)).plan_fingerprint() != before
    (run / "skills.safetensors").write_bytes(b"not safetensors")
    assert planning_weights_digest(run) is None


def test_bad_inputs_fail_clearly(base, tmp_path, capsys):
    init = str(base / "run")
    with pytest.raises(ValueError, match="is --init"):
        finetune_policies(base / "new", base / "run", FinetuneConfig(init=init, epochs=0, progress=False))
    with pytest.raises(ValueError, match="unknown tools"):
        finetune_policies(base / "new", tmp_path / "a", FinetuneConfig(init=init, tools=("knife",), progress=False))
    make_synthetic_dataset(tmp_path / "pin_only", n_traj=4, T=3, tools=("rolling_pin",), seed=1)
    with pytest.raises(ValueError, match="is not the models'"):
        finetune_policies(tmp_path / "pin_only", tmp_path / "b", FinetuneConfig(init=init, progress=False))
    with pytest.raises(ValueError, match="val_fraction"):
        FinetuneConfig(init=init, val_fraction=0.0)
    assert main(["--init", str(tmp_path / "none"), "--data", str(base / "new"), "--out", str(tmp_path / "c"),
                 "--no-progress"]) == 2
    assert "not found" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "DAgger" in capsys.readouterr().out


def test_the_cli_aggregates_several_rounds_of_demos(base, tmp_path, capsys):
    """``--data A B``: DAgger's aggregate, every round's demos in one fine-tune, recorded in the run."""
    make_synthetic_dataset(tmp_path / "round2", n_traj=6, T=5, seed=7)
    out = tmp_path / "ft"
    assert main(["--init", str(base / "run"), "--data", str(base / "new"), str(tmp_path / "round2"), "--out", str(out),
                 "--tools", "rolling_pin", "--epochs", "1", "--no-progress"]) == 0
    printed = json.loads(capsys.readouterr().out)
    one = finetune_policies(base / "new", tmp_path / "one", FinetuneConfig(init=str(base / "run"), tools=("rolling_pin",),
                                                                          epochs=1, progress=False))
    assert printed["finetune/n_train"] + printed["finetune/n_val"] == one["finetune/n_train"] + one["finetune/n_val"] + 6
    hist = json.loads((out / "checkpoint.json").read_text())["extra"]["finetunes"][-1]
    assert hist["data"] == [str(base / "new"), str(tmp_path / "round2")]
    assert hist["data_manifest_sha256"] != one["finetune/data_manifest_sha256"]
    assert hist["data_manifest_sha256s"][0] == one["finetune/data_manifest_sha256"] and len(hist["data_manifest_sha256s"]) == 2


def test_policy_weight_decay_shrinks_the_fine_tuned_policy_and_is_recorded(base, tmp_path):
    """The same fine-tune with a strong decay ends with smaller policy weights; the setting
    defaults to the trained one (0 here) and is kept in the run's fine-tune history."""
    def norm(run):
        m = load_skill_models(run, parts=("vae", "skills"))
        return sum(float(p.detach().norm()) for n, p in m.named_parameters() if n.startswith("policies.0.") and p.ndim >= 2)

    common = dict(init=str(base / "run"), tools=("rolling_pin",), epochs=3, lr=1e-3, progress=False)
    finetune_policies(base / "new", tmp_path / "plain", FinetuneConfig(**common))
    finetune_policies(base / "new", tmp_path / "wd", FinetuneConfig(**common, policy_weight_decay=5.0))
    assert norm(tmp_path / "wd") < norm(tmp_path / "plain")
    hist = [json.loads((tmp_path / r / "checkpoint.json").read_text())["extra"]["finetunes"][-1]["config"]
            for r in ("plain", "wd")]
    assert hist[0]["policy_weight_decay"] == 0.0 and hist[1]["policy_weight_decay"] == 5.0
    with pytest.raises(ValueError, match="policy_weight_decay"):
        FinetuneConfig(init="x", policy_weight_decay=-1.0)


def test_the_cli_sets_the_image_shift_and_reconstructed_goals_of_the_fine_tune(base, tmp_path, capsys):
    """``--policy-shift`` / ``--goal-recon-p`` override the trained settings (0 here), which are
    the defaults; both are kept in the run's fine-tune history, and a negative shift is refused."""
    args = ["--init", str(base / "run"), "--data", str(base / "new"), "--tools", "rolling_pin", "--epochs", "1",
            "--no-progress"]
    assert main(args + ["--out", str(tmp_path / "plain")]) == 0
    assert main(args + ["--out", str(tmp_path / "aug"), "--policy-shift", "2", "--goal-recon-p", "0.5"]) == 0
    capsys.readouterr()
    hist = [json.loads((tmp_path / r / "checkpoint.json").read_text())["extra"]["finetunes"][-1]["config"]
            for r in ("plain", "aug")]
    assert (hist[0]["policy_shift"], hist[0]["goal_recon_p"]) == (0, 0.0)
    assert (hist[1]["policy_shift"], hist[1]["goal_recon_p"]) == (2, 0.5)
    with pytest.raises(ValueError, match="policy_shift"):
        FinetuneConfig(init="x", policy_shift=-1)
