"""The committed bundles under models/<task>/ load whole, fit the size budget and match their task.

They are what the README's demo, planner_node, policy_node and `evaluate` load by default, so a
bundle replaced by hand (scripts/train_bundled.sh copies six or seven files) must still be complete.
"""

from pathlib import Path

import pytest
import torch

from diffskill_ros.models import load_skill_models
from diffskill_ros.planning.config import bundle_auto, resolve_for_run
from diffskill_ros.tasks import load_task

ROOT = Path(__file__).resolve().parents[1]
BUNDLED = ("LiftSpread", "GatherTransport", "CutRearrange")
MAX_BYTES = 10 * 2**20  # issue 6: <= 10 MB per task


@pytest.mark.parametrize("task", BUNDLED)
def test_bundle_loads_whole_and_matches_its_task(task):
    d = ROOT / "models" / task
    size = sum(p.stat().st_size for p in d.glob("*.safetensors"))
    assert 0 < size <= MAX_BYTES, f"{d}: {size} bytes of weights"
    assert (d / "README.md").is_file(), f"{d}: no README with the commands that reproduce it"
    models = load_skill_models(d, parts=("vae", "skills", "bc"))  # checks every file's SHA-256
    cfg = load_task(task)
    assert models.config.task == task
    assert tuple(models.config.action_tools) == tuple(t.name for t in cfg.actuated_tools)
    with torch.no_grad():
        z = models.encode(torch.zeros(1, models.config.vae.in_channels, 64, 64))
    assert z.shape == (1, models.config.vae.latent_dim) and torch.isfinite(z).all()
    # The planner settings the bundle was validated with, if it names any, are valid.
    resolved = resolve_for_run(bundle_auto(), d)
    assert resolved.objective in ("product", "log") and resolved.latent_prior in ("standard", "data")
    assert resolved.rerank >= 0
    from diffskill_ros.planning import ExecutorConfig
    assert ExecutorConfig().bundle_auto().resolve_for_run(d).repeat_last >= 0  # and the execution's
    if resolved.latent_prior == "data":  # then its latent_prior.json belongs to its VAE
        assert models.latent_prior is not None, models.latent_prior_error
        assert models.latent_prior.dim == models.config.vae.latent_dim


def test_bench_planner_times_what_the_bundle_runs():
    """``bench planner --models D`` applies D's planner.json (planner_node's settings), the
    reference's without ``--models``."""
    import json

    from diffskill_ros.planning import bench_planner
    d = ROOT / "models" / "CutRearrange"
    named = json.loads((d / "planner.json").read_text())
    r = bench_planner("CutRearrange", str(d), n_seeds=12, iterations=2, dtype="float32")
    for k, v in named.items():
        assert r[k] == v, (k, r[k], v)
    ref = bench_planner("CutRearrange", None, n_seeds=12, iterations=2, dtype="float32")
    assert (ref["objective"], ref["latent_prior"], ref["rerank"]) == ("product", "standard", 0)


def test_bench_takes_the_task_from_the_models_and_names_a_mismatch(capsys):
    """``bench planner/policy --models D`` time D's own task (its horizon and tools: CutRearrange's
    2^3 sequences, not LiftSpread's 2^2); a --task that names another task is an error, not a
    timing reported under the wrong name."""
    from diffskill_ros.bench import main
    from diffskill_ros.planning import bench_planner, bench_policy
    d = str(ROOT / "models" / "CutRearrange")
    r = bench_planner(None, d, n_seeds=4, iterations=2, dtype="float32")
    assert (r["task"], r["horizon"], r["sequences"]) == ("CutRearrange", 3, 8)
    assert bench_policy(None, d, steps=2)["task"] == "CutRearrange"
    with pytest.raises(ValueError, match="holds CutRearrange models, not LiftSpread's"):
        bench_policy("LiftSpread", d, steps=2)
    with pytest.raises(SystemExit) as e:
        main(["policy", "--task", "LiftSpread", "--models", d])
    assert e.value.code == 2 and "holds CutRearrange models" in capsys.readouterr().err


def test_the_cutrearrange_recipe_of_train_bundled_is_its_readmes():
    """``DRY_RUN=1 bash scripts/train_bundled.sh CutRearrange`` prints the s41 recipe: the demos by
    stage, the gripper's two chain sets from the session-37 bundle (a commit this repository holds),
    3-member policies, that bundle's knife grafted in, the float16 export with the README's
    planner settings; the s39 recipe exports the run without the graft."""
    import subprocess
    env = {**__import__("os").environ, "DRY_RUN": "1", "THREADS": "2"}
    out = subprocess.run(["bash", "scripts/train_bundled.sh", "CutRearrange"], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    gen = [ln for ln in lines if "diffskill_ros.generate" in ln]
    assert [ln.split("--stages ")[1].split()[0] for ln in gen] == ["uncut", "one_moved", "cut", "uncut", "cut"]
    assert all("--after-policy" in ln and "side_restarts=1" in ln for ln in gen[3:])
    assert "--goal-stage one_moved" in gen[3] and "--goal-stage both_moved" in gen[4]
    train = [ln for ln in lines if "diffskill_ros.train " in ln]
    assert [ln.split("--stage ")[1].split()[0] for ln in train] == ["vae", "skills", "bc"]
    assert "--policy-ensemble 3" in train[1] and "--vae-init" in train[0] and "--threads 2" in train[0]
    graft = next(ln for ln in lines if "models.graft" in ln)
    assert "--tool knife" in graft and "models/CutRearrange" in graft.split("--donor ")[1]
    export = next(ln for ln in lines if "models.export" in ln)
    assert "--half skills bc" in export and "rerank" in export and "_graft" in export.split("--run ")[1].split()[0]
    s39 = subprocess.run(["bash", "scripts/train_bundled.sh", "CutRearrange"], cwd=ROOT,
                         env={**env, "CUTREARRANGE_RECIPE": "s39"}, capture_output=True, text=True, timeout=60)
    assert s39.returncode == 0 and "models.graft" not in s39.stdout
    assert "runs/CutRearrange_bundled " in next(ln for ln in s39.stdout.splitlines() if "models.export" in ln)
    readme = (ROOT / "models" / "CutRearrange" / "README.md").read_text()
    assert "97919df" in readme and "git archive 97919df" in out.stdout
    shallow = subprocess.run(["git", "rev-parse", "--is-shallow-repository"], cwd=ROOT, capture_output=True, text=True)
    if shallow.stdout.strip() == "false":  # a full clone holds the bundle the chains start from
        assert subprocess.run(["git", "cat-file", "-e", "97919df:models/CutRearrange/checkpoint.json"], cwd=ROOT).returncode == 0
    bad = subprocess.run(["bash", "scripts/train_bundled.sh", "LiftSpread"], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "DRY_RUN" in bad.stderr
