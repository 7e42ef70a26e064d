"""Evaluation harness end to end on the tiny sim profile with tiny models trained on synthetic demos."""

import dataclasses
import json
import os

import numpy as np
import pytest
import torch

from diffskill_ros.evaluate import build_parser, config_from_args, main, run_evaluation
from diffskill_ros.evaluation import EvalConfig
from diffskill_ros.planning import ExecutorConfig, PlannerConfig

torch.set_num_threads(1)


def train_tiny_models(root):
    """Tiny VAE + skills + BC on a synthetic (rolling_pin, spatula) dataset: LiftSpread's action layout."""
    from diffskill_ros.data import make_synthetic_dataset
    from diffskill_ros.train import TrainConfig
    from diffskill_ros.train.run import train_run

    make_synthetic_dataset(root / "data", n_traj=4, T=4, seed=0)
    cfg = TrainConfig(vae_epochs=1, skill_epochs=1, bc_epochs=1, batch_size=8, vae_batch_size=16, n_buffer_neg=16,
                      n_random_neg=16, head_hidden=(32,), tensorboard=False, progress=False)
    train_run(root / "data", root / "run", cfg)
    return root / "run"


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    return train_tiny_models(tmp_path_factory.mktemp("eval_models"))


def tiny_config(models, out, method="diffskill", **kw):
    kw.setdefault("configs", 1)
    return EvalConfig(task="LiftSpread", method=method, profile="tiny", models=str(models), out=str(out),
                      planner=PlannerConfig(n_seeds=8, iterations=3, dtype="float32"),
                      executor=ExecutorConfig(max_steps=2, zero_steps=1), ni_every=100, **kw)


def test_cli_help_and_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["--help"])
    assert e.value.code == 0
    assert "direct_execution_oracle" in capsys.readouterr().out
    cfg = config_from_args(build_parser().parse_args(["--task", "GatherTransport", "--configs", "3", "--seeds", "10"]))
    assert (cfg.task, cfg.configs, cfg.planner.n_seeds, cfg.planner.iterations) == ("GatherTransport", 3, 10, 500)
    assert cfg.planner.reward_scale == 10.0  # the reference's r_bar = exp(10 min(R, 0))
    scaled = config_from_args(build_parser().parse_args(["--task", "GatherTransport", "--reward-scale", "30"]))
    assert scaled.planner.reward_scale == 30.0 and scaled.plan_fingerprint() != cfg.plan_fingerprint()
    assert main(["--method", "bc", "--through-ros"]) == 2
    assert main(["--models", str(tmp_path / "none"), "--configs", "1"]) == 1
    assert "no models" in capsys.readouterr().err


def test_diffskill_episode_outputs(tiny_models, tmp_path):
    try:
        import cv2  # noqa: F401 - the MP4 needs opencv-python-headless (pin it in pyproject)
        video = True
    except ImportError:
        video = False
    doc = run_evaluation(tiny_config(tiny_models, tmp_path, video=video), log=lambda s: None)
    ep = doc["episodes"][0]
    assert doc["n"] == 1 and np.isfinite(doc["ni_mean"]) and doc["success_rate"] in (0.0, 1.0)
    assert len(ep["plan"]["skills"]) == 2 and set(ep["plan"]["skills"]) <= {"rolling_pin", "spatula"}
    assert len(ep["plan"]["sequences"]) == 4 and ep["plan"]["planning_s_per_sequence"] > 0
    # the load its planning time was measured under, shown next to it in the per-episode table
    load = ep["plan"]["machine_load"]
    assert load["cpus"] == os.cpu_count() and load["load_avg_1min"] >= 0
    assert f"({load['load_avg_1min']:.2f} / {load['cpus']}) |" in (tmp_path / "LiftSpread_diffskill.md").read_text()
    # 2 skills x (<= 2 policy steps + 1 zero step); the first step of a skill never stops on done
    assert 2 * 2 <= ep["steps"] <= 2 * 3 and all(1 <= s <= 2 for s in ep["skill_steps"])
    for f in ("LiftSpread_diffskill.json", "LiftSpread_diffskill.md", "summary.json", "table.md",
              "LiftSpread_diffskill/config_0.png", *(["LiftSpread_diffskill/config_0.mp4"] if video else [])):
        assert (tmp_path / f).stat().st_size > 0, f
    table = (tmp_path / "table.md").read_text()
    assert "| diffskill |" in table and "LiftSpread" in table and "paper DiffSkill" in table
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["LiftSpread"]["diffskill"]["n"] == 1
    again = run_evaluation(tiny_config(tiny_models, tmp_path / "again", figure=False, video=False), log=lambda s: None)
    assert again["episodes"][0]["normalized_improvement"] == ep["normalized_improvement"], "not deterministic"


@pytest.mark.parametrize("method", ["bc", "single_tool_b", "no_discrete_planning", "direct_execution_oracle",
                                    "oracle_sequence_planning"])
def test_baselines_and_ablations_run(tiny_models, tmp_path, method):
    doc = run_evaluation(tiny_config(tiny_models, tmp_path, method, figure=False, video=False), log=lambda s: None)
    ep = doc["episodes"][0]
    assert np.isfinite(ep["normalized_improvement"])
    if method == "single_tool_b":
        assert ep["plan"]["skills"] == ["spatula", "spatula"] and len(ep["plan"]["sequences"]) == 1
    if method == "direct_execution_oracle":
        assert ep["plan"]["skills"] == ["spatula", "rolling_pin"]  # the task's skill order
    if method == "oracle_sequence_planning":  # that order, with planned subgoals
        assert ep["plan"]["skills"] == ["spatula", "rolling_pin"] and len(ep["plan"]["sequences"]) == 1
        assert ep["plan"]["planning_s_per_sequence"] > 0 and len(ep["plan"]["latents"]) == 2
    if method == "bc":
        assert ep["plan"]["skills"] == ["bc"] and 2 <= ep["steps"] <= 2 * 2 + 1
    assert "Ablations" in (tmp_path / "table.md").read_text() or method == "bc"


def test_oracle_sequence_is_the_task_order_with_the_last_skill_repeated():
    from diffskill_ros.evaluation.episode import oracle_sequence
    from diffskill_ros.tasks import load_task
    assert oracle_sequence(load_task("LiftSpread"), ("rolling_pin", "spatula"), 2) == (1, 0)
    # one cut, then a move per piece (it cycled to knife, gripper, knife before session 11)
    assert oracle_sequence(load_task("CutRearrange"), ("knife", "gripper"), 3) == (0, 1, 1)


def test_episodes_resume_and_ranges_merge(tiny_models, tmp_path):
    """A run keeps each finished episode; a later run with the same settings reuses it, not a changed one."""
    quiet = dict(figure=False, video=False)
    logs = []
    second = run_evaluation(tiny_config(tiny_models, tmp_path, start=1, **quiet), log=logs.append)
    assert [e["index"] for e in second["episodes"]] == [1]
    row1 = tmp_path / "LiftSpread_diffskill" / "config_1.json"
    assert json.loads(row1.read_text())["row"]["index"] == 1
    after = second["episodes"][0]["ni_after_skill"]  # each of the plan's 2 skills, then the end (settled)
    assert len(after) == 3 and after[-1] == second["episodes"][0]["normalized_improvement"]
    # where each skill left the dough (evaluation.placement), and where the goal wants it
    from diffskill_ros.tasks import load_task
    from diffskill_ros.tasks.generators import make_configuration
    conf = make_configuration(load_task("LiftSpread"), "test", 1, 0, profile="tiny")
    row = second["episodes"][0]
    assert row["goal_centroid"] == pytest.approx(np.asarray(conf.goal_particles, dtype=np.float64).mean(0).tolist())
    cents = np.array(row["centroid_after_skill"])
    assert cents.shape == (3, 3) and np.isfinite(cents).all()
    assert not np.allclose(cents[0], np.asarray(conf.init_particles).mean(0), atol=1e-9)  # frames of the episode, not its start
    curve = row["centroid_curve"]  # the centroid where the metric was taken: the start, then as the dough moves
    assert curve.keys() == row["ni_curve"].keys() and "0" in curve
    assert curve["0"] == pytest.approx(np.asarray(conf.init_particles, dtype=np.float64).mean(0).tolist(), abs=1e-6)
    assert curve[max(curve, key=int)] == pytest.approx(cents[-1].tolist())
    logs.clear()
    both = run_evaluation(tiny_config(tiny_models, tmp_path, configs=2, **quiet), log=logs.append)
    assert [e["index"] for e in both["episodes"]] == [0, 1] and both["n"] == 2
    assert sum("finished earlier" in m for m in logs) == 1 and "config 1:" in next(m for m in logs if "earlier" in m)
    assert both["episodes"][1] == second["episodes"][0]
    # a torn file is rerun, and so is every episode when a setting that changes results changes
    row1.write_text('{"fingerprint": ')
    logs.clear()
    run_evaluation(tiny_config(tiny_models, tmp_path, configs=2, **quiet), log=logs.append)
    assert sum("finished earlier" in m for m in logs) == 1 and "config 0:" in next(m for m in logs if "earlier" in m)
    # an episode of another configuration under the same index (a generator change) is rerun too
    row0 = tmp_path / "LiftSpread_diffskill" / "config_0.json"
    doc = json.loads(row0.read_text())
    from diffskill_ros.tasks import load_task
    from diffskill_ros.tasks.generators import make_configuration
    assert doc["configuration"] == make_configuration(load_task("LiftSpread"), "test", 0, profile="tiny").content_sha256()
    row0.write_text(json.dumps({**doc, "configuration": "0" * 16}))
    logs.clear()
    run_evaluation(tiny_config(tiny_models, tmp_path, configs=2, **quiet), log=logs.append)
    assert sum("finished earlier" in m for m in logs) == 1 and "config 1:" in next(m for m in logs if "earlier" in m)
    logs.clear()
    changed = EvalConfig(**{**tiny_config(tiny_models, tmp_path, configs=2, **quiet).__dict__, "metric_seed": 1})
    run_evaluation(changed, log=logs.append)
    assert not any("finished earlier" in m for m in logs)
    with pytest.raises(ValueError, match="start"):
        tiny_config(tiny_models, tmp_path, start=-1)


def test_fingerprint_follows_the_weights_a_method_loads(tiny_models, tmp_path):
    import shutil
    models = tmp_path / "models"
    shutil.copytree(tiny_models, models)
    ds, bc = tiny_config(models, tmp_path), tiny_config(models, tmp_path, "bc")
    before = (ds.fingerprint(), bc.fingerprint())
    ckpt = json.loads((models / "checkpoint.json").read_text())
    ckpt["weights"]["bc"] = "0" * 64  # a retrained BC: diffskill episodes stay valid, BC's do not
    (models / "checkpoint.json").write_text(json.dumps(ckpt))
    assert ds.fingerprint() == before[0] and bc.fingerprint() != before[1]
    ckpt["weights"]["skills"] = "1" * 64
    (models / "checkpoint.json").write_text(json.dumps(ckpt))
    assert ds.fingerprint() != before[0]
    # the last skill's own step budget: another result from the same plan
    longer = dataclasses.replace(ds, executor=dataclasses.replace(ds.executor, last_max_steps=70))
    assert longer.fingerprint() != ds.fingerprint() and longer.plan_fingerprint() == ds.plan_fingerprint()


def test_the_models_planner_json_sets_the_auto_objective(tiny_models, tmp_path):
    import shutil
    models = tmp_path / "models"
    shutil.copytree(tiny_models, models)
    auto = dataclasses.replace(tiny_config(models, tmp_path).planner, objective="auto")
    plain = dataclasses.replace(tiny_config(models, tmp_path), planner=auto)
    assert plain.planner.objective == "product"
    (models / "planner.json").write_text('{"objective": "log"}')
    bundled = dataclasses.replace(tiny_config(models, tmp_path), planner=auto)
    assert bundled.planner.objective == "log" and bundled.fingerprint() != plain.fingerprint()
    explicit = dataclasses.replace(tiny_config(models, tmp_path), planner=dataclasses.replace(auto, objective="product"))
    assert explicit.planner.objective == "product" and explicit.fingerprint() == plain.fingerprint()
    assert config_from_args(build_parser().parse_args(["--models", str(models)])).planner.objective == "log"
    # an EvalConfig built without planner settings (the README's demo builds one) follows them too
    assert EvalConfig(task="LiftSpread", models=str(models), out=str(tmp_path)).planner.objective == "log"


def test_plan_counts_groups_plans_by_stage():
    from diffskill_ros.evaluation.report import plan_counts
    rows = [{"stage": "a->b", "plan": {"skills": ["spatula", "rolling_pin"]}, "normalized_improvement": 0.8},
            {"stage": "a->b", "plan": {"skills": ["spatula", "rolling_pin"]}, "normalized_improvement": 0.6},
            {"stage": "a->b", "plan": {"skills": ["spatula", "spatula"]}, "normalized_improvement": 0.1},
            {"stage": "a->c", "plan": None, "normalized_improvement": 0.5}]
    lines = plan_counts(rows).splitlines()[2:]
    assert lines == ["| a->b | spatula -> rolling_pin | 2 | 0.700 |", "| a->b | spatula -> spatula | 1 | 0.100 |",
                     "| a->c | - | 1 | 0.500 |"]


def test_plan_figure_captions_say_what_the_last_skill_was_given():
    from diffskill_ros.evaluation.report import subgoal_captions
    assert subgoal_captions(["spatula", "rolling_pin"], 2) == ["subgoal 1: spatula", "subgoal 2: rolling_pin"]
    assert subgoal_captions(["spatula", "rolling_pin"], 2, "goal_decoded")[1] == "subgoal 2: rolling_pin (G(E(goal)))"
    assert subgoal_captions(["knife"], 2, "goal") == ["subgoal 1: knife", "subgoal 2: ? (the goal)"]


def test_compare_pairs_runs_by_configuration(tmp_path, capsys):
    """evaluation.compare: the paired mean and its standard error over common indices, per stage,
    and clear errors for files that are not runs or runs of other configurations."""
    from diffskill_ros.evaluation.compare import compare, main as compare_main

    def run(nis, stages, start=0):
        return {"episodes": [{"index": start + i, "stage": s, "normalized_improvement": v, "success": v >= 0.88,
                              "plan": {"skills": ["spatula", "rolling_pin"]}, "ni_after_skill": [v / 2, v]}
                             for i, (v, s) in enumerate(zip(nis, stages))]}
    st = ["x->flat", "x->flat", "x->ball", "x->ball"]
    a, b = run([0.5, 0.6, 0.7, 0.2], st), run([0.9, 0.2, 0.1], st[1:], start=1)  # b lacks index 0
    r = compare(a, b)
    d = np.array([0.9 - 0.6, 0.2 - 0.7, 0.1 - 0.2])
    assert r["n"] == 3 and r["diff_mean"] == pytest.approx(d.mean())
    assert r["diff_se"] == pytest.approx(d.std(ddof=1) / np.sqrt(3))
    assert r["by_stage"]["x->ball"]["n"] == 2 and r["by_stage"]["x->flat"]["diff_mean"] == pytest.approx(0.3)
    assert r["b_success"] == 1 and r["a_success"] == 0
    with pytest.raises(ValueError, match="stage"):
        compare(a, run([0.1], ["x->ball"]))
    with pytest.raises(ValueError, match="no configuration"):
        compare(a, run([0.1], ["x->flat"], start=9))
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps(a))
    pb.write_text(json.dumps(b))
    assert compare_main([str(pa), str(pb), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["diff_mean"] == pytest.approx(d.mean())
    assert compare_main([str(pa), str(pb)]) == 0
    assert "0.45 / 0.90" in capsys.readouterr().out  # B's NI after each skill, config 1
    pb.write_text('{"task": ')
    assert compare_main([str(pa), str(pb)]) == 2 and "not readable" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        compare_main(["--help"])
    assert e.value.code == 0


def test_reused_plans_replay_the_episode_and_make_execution_ablations_cheap(tiny_models, tmp_path):
    """--reuse-plans executes an earlier run's plans: the same episode as replanning, for
    execution-only changes too; plans made with other planner settings are not taken."""
    quiet = dict(configs=2, figure=False, video=False)
    first = run_evaluation(tiny_config(tiny_models, tmp_path / "a", **quiet), log=lambda s: None)
    logs = []

    def no_planning(*a, **k):
        raise AssertionError("planned although the plan was reused")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("diffskill_ros.evaluation.episode.plan_with_models", no_planning)
        again = run_evaluation(tiny_config(tiny_models, tmp_path / "b", reuse_plans=str(tmp_path / "a"), **quiet),
                               log=logs.append)
    assert sum("executing the plan of" in m for m in logs) == 2
    for ep, ref in zip(again["episodes"], first["episodes"]):
        assert ep["plan"]["reused_from"].endswith(f"config_{ref['index']}.json")
        assert ep["plan"]["latents"] == ref["plan"]["latents"] and ep["plan"]["tool_ids"] == ref["plan"]["tool_ids"]
        assert ep["ni_curve"] == ref["ni_curve"] and ep["normalized_improvement"] == ref["normalized_improvement"]
    # an execution-only ablation reuses them (its own results are new: another fingerprint)
    base = tiny_config(tiny_models, tmp_path / "c", **quiet)
    ablation = dataclasses.replace(base, planner=dataclasses.replace(base.planner, last_subgoal="goal"),
                                   executor=ExecutorConfig(max_steps=3, zero_steps=1),
                                   reuse_plans=str(tmp_path / "a" / "LiftSpread_diffskill"))
    assert ablation.plan_fingerprint() == base.plan_fingerprint() and ablation.fingerprint() != base.fingerprint()
    logs.clear()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("diffskill_ros.evaluation.episode.plan_with_models", no_planning)
        run_evaluation(ablation, log=logs.append)
    assert sum("executing the plan of" in m for m in logs) == 2
    # other planner settings plan afresh, and so does a malformed plan
    row0 = tmp_path / "a" / "LiftSpread_diffskill" / "config_0.json"
    doc = json.loads(row0.read_text())
    doc["row"]["plan"]["latents"] = doc["row"]["plan"]["latents"][:1]
    row0.write_text(json.dumps(doc))
    other = dataclasses.replace(base, out=str(tmp_path / "d"), planner=dataclasses.replace(base.planner, iterations=4),
                                reuse_plans=str(tmp_path / "a"))
    assert other.plan_fingerprint() != base.plan_fingerprint()
    logs.clear()
    run_evaluation(dataclasses.replace(base, out=str(tmp_path / "e"), reuse_plans=str(tmp_path / "a")),
                   log=logs.append)
    assert any("malformed plan" in m for m in logs) and sum("executing the plan of" in m for m in logs) == 1
    logs.clear()
    run_evaluation(other, log=logs.append)
    assert sum("planned with other models or planner settings" in m for m in logs) == 2
    # an episode saved before plans had fingerprints gets one when it is reused as a finished episode
    row1 = tmp_path / "a" / "LiftSpread_diffskill" / "config_1.json"
    doc = json.loads(row1.read_text())
    row1.write_text(json.dumps({k: v for k, v in doc.items() if k != "plan_fingerprint"}))
    logs.clear()
    run_evaluation(tiny_config(tiny_models, tmp_path / "a", start=1, configs=1, figure=False, video=False),
                   log=logs.append)
    assert "finished earlier" in logs[0] and json.loads(row1.read_text())["plan_fingerprint"] == base.plan_fingerprint()
    row1.write_text(json.dumps({k: v for k, v in doc.items() if k != "plan_fingerprint"}))
    logs.clear()
    run_evaluation(dataclasses.replace(base, out=str(tmp_path / "f"), start=1, configs=1,
                                       reuse_plans=str(tmp_path / "a")), log=logs.append)
    assert any("predates plan fingerprints" in m for m in logs)
    with pytest.raises(ValueError, match="reuse_plans"):
        tiny_config(tiny_models, tmp_path, "bc", reuse_plans=str(tmp_path / "a"))
    assert config_from_args(build_parser().parse_args(["--reuse-plans", "x"])).reuse_plans == "x"


def test_data_latent_prior_episodes_and_their_fingerprint(tiny_models, tmp_path):
    import shutil
    models = tmp_path / "models"
    shutil.copytree(tiny_models, models)
    base = tiny_config(models, tmp_path / "out", figure=False, video=False)
    data = dataclasses.replace(base, planner=dataclasses.replace(base.planner, latent_prior="data"))
    ep = run_evaluation(data, log=lambda s: None)["episodes"][0]
    assert np.isfinite(ep["normalized_improvement"]) and len(ep["plan"]["latents"]) == 2
    assert data.fingerprint() != base.fingerprint() and data.plan_fingerprint() != base.plan_fingerprint()
    prior = json.loads((models / "latent_prior.json").read_text())
    before = data.fingerprint()
    (models / "latent_prior.json").write_text(json.dumps({**prior, "std": [2 * s for s in prior["std"]]}))
    assert data.fingerprint() != before and base.fingerprint() == tiny_config(models, tmp_path).fingerprint()
    (models / "planner.json").write_text('{"latent_prior": "data"}')
    cli = config_from_args(build_parser().parse_args(["--models", str(models)]))
    assert cli.planner.latent_prior == "data"
    assert config_from_args(build_parser().parse_args(["--models", str(models), "--latent-prior", "standard"])
                            ).planner.latent_prior == "standard"


def test_the_planner_precision_is_hashed_as_it_resolves_on_this_cpu(tiny_models, tmp_path):
    """'auto' is bfloat16 or float32 by CPU: episodes record which, so a run resumed on a machine
    of the other kind plans again instead of mixing the two."""
    from diffskill_ros.planning.config import resolve_dtype
    base = tiny_config(tiny_models, tmp_path)
    base = dataclasses.replace(base, planner=dataclasses.replace(base.planner, dtype="auto"))
    here = resolve_dtype("auto")
    other = "float32" if here == "bfloat16" else "bfloat16"
    same = dataclasses.replace(base, planner=dataclasses.replace(base.planner, dtype=here))
    diff = dataclasses.replace(base, planner=dataclasses.replace(base.planner, dtype=other))
    assert same.fingerprint() == base.fingerprint() and same.plan_fingerprint() == base.plan_fingerprint()
    assert diff.fingerprint() != base.fingerprint() and diff.plan_fingerprint() != base.plan_fingerprint()
