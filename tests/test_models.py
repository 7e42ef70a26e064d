"""Model shapes, config validation and checkpoint round trips / failure modes (CPU, fast)."""

import json

import pytest
import torch
from safetensors.torch import save_file

from diffskill_ros.data import Normalization
from diffskill_ros.models import (
    CheckpointError, HeadConfig, PolicyConfig, SkillModels, SkillModelsConfig, VAEConfig, load_skill_models,
    save_checkpoint,
)

torch.set_num_threads(1)
TOOLS = ("rolling_pin", "spatula")


def _config(**kw):
    return SkillModelsConfig(task="LiftSpread", action_tools=TOOLS, action_slices=((0, 4), (4, 10)), **kw)


@pytest.fixture(scope="module")
def models():
    torch.manual_seed(0)
    return SkillModels(_config(), Normalization(0.5, 1.2, -0.1, 0.05)).eval()


def test_shapes(models):
    x = torch.rand(3, 4, 64, 64)
    recon, mu, logvar = models.vae(x)
    assert recon.shape == x.shape and mu.shape == (3, 8) and logvar.shape == (3, 8)
    assert recon[:, :3].min() >= 0 and recon[:, :3].max() <= 1
    a, done = models.policies[1](x, x)
    assert a.shape == (3, 6) and done.shape == (3,) and a.abs().max() <= 1
    full, p = models.act(0, x, x)
    assert full.shape == (3, 10) and torch.all(full[:, 4:] == 0) and torch.all((p >= 0) & (p <= 1))
    z = torch.randn(5, 8)
    f = models.feasibility_prob(1, z, z.flip(0))
    assert f.shape == (5,) and torch.all((f >= 0) & (f <= 1))
    assert models.reward_value(z, z).shape == (5,)
    assert models.act_bc(x, x)[0].shape == (3, 10)
    assert models.tool_id("spatula") == 1


def test_config_validation():
    with pytest.raises(ValueError, match="latent_dim"):
        VAEConfig(latent_dim=0)
    with pytest.raises(ValueError, match="conv_strides"):
        PolicyConfig(action_dim=3, conv_channels=(32, 32), conv_strides=(2,))
    with pytest.raises(ValueError, match="hidden"):
        HeadConfig(hidden=())
    with pytest.raises(ValueError, match="latent_dim"):
        _config(head=HeadConfig(latent_dim=4))
    with pytest.raises(ValueError, match="action slice"):
        SkillModelsConfig(task="x", action_tools=("a",), action_slices=((3, 2),))


def test_checkpoint_size_budget(models, tmp_path):
    save_checkpoint(tmp_path, models, ["vae", "skills", "bc"], "d" * 64)
    total = sum(p.stat().st_size for p in tmp_path.iterdir())
    assert total <= 10 * 1024 * 1024, f"checkpoint {total / 1e6:.1f} MB > 10 MB"


def test_checkpoint_round_trip(models, tmp_path):
    save_checkpoint(tmp_path, models, ["vae", "skills"], "a" * 64)
    back = load_skill_models(tmp_path, expected_manifest_digest="a" * 64)
    assert back.config == models.config and back.normalization == models.normalization
    x = torch.rand(2, 4, 64, 64)
    torch.testing.assert_close(back.encode(x), models.encode(x), rtol=0, atol=0)
    z = torch.randn(4, 8)
    torch.testing.assert_close(back.feasibility_prob(0, z, z), models.feasibility_prob(0, z, z), rtol=0, atol=0)
    with pytest.raises(CheckpointError, match="bc"):
        load_skill_models(tmp_path, parts=("vae", "skills", "bc"))
    # The same weights give the same bytes (and SHA-256) every time.
    first = json.loads((tmp_path / "checkpoint.json").read_text())["weights"]
    for _ in range(6):
        save_checkpoint(tmp_path, models, ["vae", "skills"], "a" * 64)
        assert json.loads((tmp_path / "checkpoint.json").read_text())["weights"] == first
    # A later stage keeps the earlier parts listed.
    save_checkpoint(tmp_path, models, ["bc"], "a" * 64)
    load_skill_models(tmp_path, parts=("vae", "skills", "bc"))


def test_checkpoint_errors(models, tmp_path):
    save_checkpoint(tmp_path, models, ["vae", "skills"], "a" * 64)
    with pytest.raises(CheckpointError, match="dataset manifest"):
        load_skill_models(tmp_path, expected_manifest_digest="b" * 64)
    with pytest.raises(CheckpointError, match="config differs"):
        load_skill_models(tmp_path, expected_config=_config(head=HeadConfig(hidden=(64,))))
    # Corrupt weights.
    p = tmp_path / "skills.safetensors"
    raw = bytearray(p.read_bytes())
    raw[-10] ^= 0xFF
    p.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="skills.safetensors.*SHA-256"):
        load_skill_models(tmp_path)
    # Shapes that do not match the config (the hash updated, as if someone edited both).
    state = {k: v for k, v in models.part_state("skills").items()}
    state["reward.net.0.weight"] = torch.zeros(3, 3)
    save_file(state, str(p))
    doc = json.loads((tmp_path / "checkpoint.json").read_text())
    from diffskill_ros.data import file_sha256
    doc["weights"]["skills"] = file_sha256(p)
    (tmp_path / "checkpoint.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="reward.net.0.weight has shape"):
        load_skill_models(tmp_path)
    # Corrupt JSON, missing run.
    (tmp_path / "checkpoint.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="invalid JSON"):
        load_skill_models(tmp_path)
    with pytest.raises(CheckpointError, match="not found"):
        load_skill_models(tmp_path / "nope")


def test_export_bundle_halves_skills_and_bc_and_loads_back(models, tmp_path):
    """A 3-member LiftSpread bundle is ~14 MB in float32; the exporter stores the skills and BC
    parts as float16 (the budget is 10 MB) and the loader casts them back."""
    from diffskill_ros.models.export import export_bundle, main as export_main
    run, out = tmp_path / "run", tmp_path / "bundle"
    save_checkpoint(run, models, ["vae", "skills", "bc"], "d" * 64)
    (run / "planner.json").write_text('{"objective": "log"}\n')
    out.mkdir()
    (out / "README.md").write_text("kept")
    (out / "planner.json").write_text('{"rerank": 10}\n')
    rep = export_bundle(run, out, half=("skills", "bc"))
    for part in ("skills", "bc"):
        full = (run / f"{part}.safetensors").stat().st_size
        assert rep.bytes_by_part[part] < 0.55 * full, (part, rep.bytes_by_part[part], full)
    assert rep.bytes_by_part["vae"] == (run / "vae.safetensors").stat().st_size  # copied as it is
    assert (out / "README.md").read_text() == "kept"
    assert json.loads((out / "planner.json").read_text()) == {"objective": "log"}  # the run's, replacing the old
    info = json.loads((out / "checkpoint.json").read_text())
    assert info["extra"]["float16_parts"] == ["skills", "bc"]
    back = load_skill_models(out, parts=("vae", "skills", "bc"))  # SHA-256 of the new files checked
    assert all(p.dtype == torch.float32 for p in back.parameters())
    assert 0 < max(rep.max_abs_diff.values()) < 1e-2, rep.max_abs_diff
    assert rep.max_abs_diff.keys() == {"action", "done", "feasibility", "reward", "bc_action"}
    # reproducible: exporting again gives the same bytes (safetensors writes a metadata map in hash order)
    again = tmp_path / "again"
    for _ in range(6):
        export_bundle(run, again, half=("skills", "bc"))
        assert json.loads((again / "checkpoint.json").read_text())["weights"] == info["weights"]
    # float32 export: the files are byte copies and the outputs identical
    same = export_bundle(run, tmp_path / "same", planner={})
    assert max(same.max_abs_diff.values()) == 0 and not (tmp_path / "same" / "planner.json").exists()
    # bad input: clear errors, nothing written
    with pytest.raises(ValueError, match="VAE stays float32"):
        export_bundle(run, tmp_path / "x", half=("vae",))
    with pytest.raises(ValueError, match="keys among"):
        export_bundle(run, tmp_path / "x", planner={"lr": 3})
    with pytest.raises(ValueError, match="objective must be one of"):
        export_bundle(run, tmp_path / "x", planner={"objective": "best"})
    with pytest.raises(ValueError, match="objective must be one of"):  # 'auto' is no bundle setting
        export_bundle(run, tmp_path / "x", planner={"objective": "auto"})
    (run / "planner.json").write_text('{"rerank": -1}')
    with pytest.raises(ValueError, match="planner.json: rerank must be"):
        export_bundle(run, tmp_path / "x")
    assert not (tmp_path / "x").exists()
    assert export_main(["--run", str(tmp_path / "none"), "--out", str(tmp_path / "x")]) == 2
    assert export_main(["--run", str(run), "--out", str(tmp_path / "x"), "--planner", "[1]"]) == 2
    with pytest.raises(SystemExit) as e:
        export_main(["--help"])
    assert e.value.code == 0
