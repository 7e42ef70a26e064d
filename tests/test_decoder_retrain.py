"""Decoder retrain (``train.decoder``) on tiny synthetic data: only the decoder moves, held-out
reconstruction never ends above where it began, and plans stay reusable unless the planner
re-ranks through the decoder."""

import json

import pytest
import torch

from diffskill_ros.data import make_synthetic_dataset
from diffskill_ros.evaluation.config import EvalConfig
from diffskill_ros.models import load_skill_models
from diffskill_ros.models.checkpoint import encoder_weights_digest
from diffskill_ros.planning.config import PlannerConfig
from diffskill_ros.train import TrainConfig
from diffskill_ros.train.decoder import DecoderConfig, main, retrain_decoder
from diffskill_ros.train.run import train_run

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A briefly trained run (every part) and a second dataset of other configurations."""
    root = tmp_path_factory.mktemp("decoder")
    make_synthetic_dataset(root / "old", n_traj=12, T=4, seed=0)
    make_synthetic_dataset(root / "new", n_traj=10, T=6, seed=3)
    cfg = TrainConfig(vae_epochs=1, skill_epochs=1, bc_epochs=1, batch_size=16, vae_batch_size=16, n_buffer_neg=16,
                      n_random_neg=16, head_hidden=(32, 32), tensorboard=False, progress=False)
    train_run(root / "old", root / "run", cfg)
    return root


def test_only_the_decoder_moves_and_plans_are_kept(base, tmp_path):
    out = tmp_path / "dec"
    m = retrain_decoder(base / "new", out, DecoderConfig(init=str(base / "run"), epochs=3, lr=1e-3, progress=False))
    a, b = load_skill_models(base / "run", parts=("vae", "skills", "bc")), load_skill_models(out, parts=("vae", "skills", "bc"))
    moved = {k for k, v in a.state_dict().items() if not torch.equal(b.state_dict()[k], v)}
    assert moved and all(k.startswith(("vae.from_z.", "vae.decoder.")) for k in moved)
    for part in ("skills", "bc"):
        assert (out / f"{part}.safetensors").read_bytes() == (base / "run" / f"{part}.safetensors").read_bytes()
    # the best held-out epoch, the starting weights included; a few epochs on a barely trained VAE do help
    assert m["decoder/after/recon_mse"] < m["decoder/before/recon_mse"]
    assert m["decoder/n_val_images"] >= 1 and m["decoder/epochs"] == 3
    x = torch.rand(2, 4, 64, 64)
    assert torch.equal(a.encode(x), b.encode(x)) and not torch.equal(a.decode(a.encode(x)), b.decode(b.encode(x)))
    doc = json.loads((out / "checkpoint.json").read_text())
    old = json.loads((base / "run" / "checkpoint.json").read_text())
    assert doc["dataset_manifest_sha256"] == old["dataset_manifest_sha256"]  # what the encoder and heads learnt on
    assert doc["extra"]["decoder_retrains"][0]["config"]["epochs"] == 3
    assert (out / "loss_curves.png").stat().st_size > 0 and (out / "vae_grid.png").stat().st_size > 0
    # the same encoder, so the same plans ...
    assert encoder_weights_digest(out) == encoder_weights_digest(base / "run") is not None
    before, after = EvalConfig(models=str(base / "run")), EvalConfig(models=str(out))
    assert before.plan_fingerprint() == after.plan_fingerprint() and before.fingerprint() != after.fingerprint()
    # ... unless the planner re-ranks its seeds at encode(decode(z)), which goes through the decoder
    rr = PlannerConfig(rerank=2)
    assert EvalConfig(models=str(base / "run"), planner=rr).plan_fingerprint() != \
        EvalConfig(models=str(out), planner=rr).plan_fingerprint()


def test_an_encoder_change_changes_the_plan_fingerprint(base, tmp_path):
    import shutil

    from diffskill_ros.models.checkpoint import save_checkpoint
    run = tmp_path / "run"
    shutil.copytree(base / "run", run)
    models = load_skill_models(run, parts=("vae", "skills", "bc"))
    before = EvalConfig(models=str(run)).plan_fingerprint()
    with torch.no_grad():
        next(models.vae.encoder.parameters()).add_(0.01)
    save_checkpoint(run, models, ["vae"], json.loads((run / "checkpoint.json").read_text())["dataset_manifest_sha256"])
    assert EvalConfig(models=str(run)).plan_fingerprint() != before
    (run / "vae.safetensors").write_bytes(b"not safetensors")
    assert encoder_weights_digest(run) is None


def test_bad_inputs_fail_clearly(base, tmp_path, capsys):
    init = str(base / "run")
    with pytest.raises(ValueError, match="is --init"):
        retrain_decoder(base / "new", base / "run", DecoderConfig(init=init, epochs=0, progress=False))
    with pytest.raises(ValueError, match="latent_noise"):
        DecoderConfig(init=init, latent_noise=-1.0)
    with pytest.raises(ValueError, match="val_fraction"):
        DecoderConfig(init=init, val_fraction=1.0)
    assert main(["--init", str(tmp_path / "none"), "--data", str(base / "new"), "--out", str(tmp_path / "c"),
                 "--no-progress"]) == 2
    assert "not found" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "encoder frozen" in capsys.readouterr().out
