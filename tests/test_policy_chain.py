"""Policy chains (``generate --after SKILL --after-policy MODELS``): the next skill's demo starts
where the models' own plan leaves the dough after its first skill, as evaluation runs it."""

import dataclasses

import numpy as np
import pytest

from diffskill_ros.data import read_trajectory
from diffskill_ros.generate import generate
from diffskill_ros.generate.__main__ import main as cli_main

H = 3
PLAN = (8, 2)  # planner seeds, iterations: tiny, the procedure is the same at (1000, 500)


def _gen(out, **kw):
    return generate("LiftSpread", 1, out, workers=0, profile="tiny", iterations=0, progress=False, horizon=H,
                    log=lambda s: None, start=0, stages=["spatula_sphere->flat_box"], **kw)


def _tiny_run(root):
    """Tiny VAE and skills trained on ``root/ds`` into ``root/run``, with the log planner."""
    from diffskill_ros.train import TrainConfig
    from diffskill_ros.train.run import train_run
    cfg = TrainConfig(vae_epochs=1, skill_epochs=1, bc_epochs=0, batch_size=4, vae_batch_size=4, n_buffer_neg=4,
                      n_random_neg=4, head_hidden=(16,), tensorboard=False, progress=False, stage="vae")
    train_run(root / "ds", root / "run", cfg)
    train_run(root / "ds", root / "run", dataclasses.replace(cfg, stage="skills"))
    (root / "run" / "planner.json").write_text('{"objective": "log"}\n')
    return root / "run"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("pchain")
    assert _gen(root / "ds", skills=["spatula"])["done"] == 1
    assert _gen(root / "ds", skills=["rolling_pin"])["done"] == 1
    return _tiny_run(root)


def _plan_and_run_first(run, env, base, skills, n):
    """By hand: plan ``skills`` (tool names) with the run's models from ``base`` with the log
    objective and PLAN's budget, run the first ``n`` policies toward their decoded subgoals.
    Returns (the dough's particles after them, the execution trace)."""
    from diffskill_ros.models.checkpoint import load_skill_models
    from diffskill_ros.planning.config import PlannerConfig
    from diffskill_ros.planning.execute import SkillExecutor, execute_plan, models_policy
    from diffskill_ros.planning.search import plan_goal_images, plan_with_models
    models = load_skill_models(run, parts=("vae", "skills"))
    models.eval()
    env.reset(base)
    goal = env.goal_images()
    obs = lambda rgb, depth: models.observation(rgb, depth)[None]  # noqa: E731
    seq = tuple(models.config.action_tools.index(k) for k in skills)
    cfg = PlannerConfig(horizon=len(seq), n_seeds=PLAN[0], iterations=PLAN[1], objective="log")
    res = plan_with_models(models, obs(*env.render()), obs(*goal), cfg, [seq])
    rgb, depth = plan_goal_images(models, res.latents, goal, cfg)
    trace = execute_plan(env, SkillExecutor(models_policy(models), list(seq[:n]),
                                            [obs(rgb[k], depth[k]) for k in range(n)], env.action_dim), obs,
                         record=False)
    return env.particles(), trace


def test_policy_chain_starts_where_the_models_plan_leaves_the_dough(run, tmp_path):
    import diffskill_ros.generate.jobs as jobs
    from diffskill_ros.evaluation.imitation_gap import demo_start
    from diffskill_ros.generate.policy_chain import policy_id, split_chain_name
    from diffskill_ros.planning.config import ExecutorConfig
    from diffskill_ros.tasks import load_task
    from diffskill_ros.tasks.generators import make_configuration

    out = tmp_path / "ds"
    s = _gen(out, skills=["rolling_pin"], after="spatula", after_policy=str(run), after_plan=PLAN)
    assert s["done"] == 1, s["errors"]  # no spatula demo needed
    pid = policy_id(run, *PLAN)
    (f,) = out.glob("*.npz")
    assert f.name == f"train_00000_rolling_pin-after-spatula-policy-{pid}.npz"
    assert split_chain_name(f.stem.split("_", 2)[2]) == ("rolling_pin", "spatula", pid)
    c = read_trajectory(f)
    base = make_configuration(load_task("LiftSpread"), "train", 0, 0, "tiny")
    assert c.meta.skill == "rolling_pin" and c.meta.extra["stage"] == "after_spatula->" + base.stage.split("->")[1]
    assert c.meta.extra["after_policy_id"] == pid and c.meta.extra["after_plan"] == list(PLAN)
    assert 1 <= c.meta.extra["after_policy_steps"] <= ExecutorConfig().max_steps
    # The chain start is the documented procedure, step by step: plan (spatula, pin) with the
    # models' planner.json, run the spatula's policy toward the first decoded subgoal, reset, settle.
    env = jobs.get_env("LiftSpread", "tiny")
    x, _ = _plan_and_run_first(run, env, base, ("spatula", "rolling_pin"), 1)
    assert float(np.abs(x - base.init_particles).max()) > 1e-3  # the spatula moved the dough
    job = jobs.Job("LiftSpread", "train", 0, 0, "rolling_pin", "tiny", "fast", 0, str(out), horizon=H,
                   after="spatula", after_policy=str(run), after_policy_id=pid, after_plan=PLAN)
    from diffskill_ros.generate.policy_chain import policy_chain_configuration
    conf, info = policy_chain_configuration(env, job, base)
    np.testing.assert_allclose(conf.init_particles, x, atol=1e-6)
    np.testing.assert_array_equal(conf.goal_particles, base.goal_particles)
    assert info["after_ni"] == pytest.approx(c.meta.extra["after_ni"], abs=1e-6)
    np.testing.assert_allclose(demo_start(env, out, f.name, c).init_particles, x, atol=1e-6)  # imitation_gap
    # Resume skips it; another planner budget is other models' chain, a file beside it.
    assert _gen(out, skills=["rolling_pin"], after="spatula", after_policy=str(run), after_plan=PLAN)["skipped"] == 1
    assert _gen(out, skills=["rolling_pin"], after="spatula", after_policy=str(run), after_plan=(4, 1))["done"] == 1
    assert len(list(out.glob("*-policy-*.npz"))) == 2
    # Models changed after the jobs were planned: refused, not silently another chain.
    with pytest.raises(ValueError, match="not the deadbeef"):
        policy_chain_configuration(env, dataclasses.replace(job, after_policy_id="deadbeef"), base)


def test_policy_chain_bad_input_fails_before_anything_is_written(run, tmp_path, capsys):
    from diffskill_ros.models.checkpoint import CheckpointError
    out = tmp_path / "x"
    with pytest.raises(ValueError, match="needs after"):
        _gen(out, skills=["rolling_pin"], after_policy=str(run))
    with pytest.raises(ValueError, match="a policy chain has none"):
        _gen(out, skills=["rolling_pin"], after="spatula", after_policy=str(run), after_min_ni=0.5)
    with pytest.raises(ValueError, match="after_plan"):
        _gen(out, skills=["rolling_pin"], after="spatula", after_policy=str(run), after_plan=(0, 5))
    with pytest.raises(CheckpointError):
        _gen(out, skills=["rolling_pin"], after="spatula", after_policy=str(tmp_path / "none"))
    assert not out.exists()
    assert cli_main(["--task", "LiftSpread", "--configs", "1", "--profile", "tiny", "--out", str(out),
                     "--tools", "rolling_pin", "--after", "spatula", "--after-policy", str(tmp_path / "none")]) == 2
    assert "checkpoint.json" in capsys.readouterr().err and not out.exists()


@pytest.fixture(scope="module")
def cr_run(tmp_path_factory):
    """Tiny CutRearrange models (knife and gripper) on one knife and one gripper demo."""
    root = tmp_path_factory.mktemp("crchain")
    for tool, stage in (("knife", "uncut"), ("gripper", "cut")):
        s = generate("CutRearrange", 1, root / "ds", skills=[tool], workers=0, profile="tiny", iterations=0,
                     progress=False, horizon=H, log=lambda s: None, stages=[stage])
        assert s["done"] == 1, s["errors"]
    return _tiny_run(root)


def test_a_policy_chain_after_two_skills_runs_the_plans_first_two(cr_run, tmp_path):
    """``after='knife+gripper'``: plan (knife, gripper, gripper) and run the first two policies, each
    toward its decoded subgoal; the demo of the third skill starts there, toward the goal stage."""
    import diffskill_ros.generate.jobs as jobs
    from diffskill_ros.generate.policy_chain import policy_chain_configuration, policy_id, split_chain_name
    from diffskill_ros.tasks import load_task
    from diffskill_ros.tasks.generators import indices_with_stages, make_configuration

    out = tmp_path / "ds"
    gen = lambda **kw: generate("CutRearrange", 1, out, workers=0, profile="tiny", iterations=0, progress=False,  # noqa: E731
                                horizon=H, log=lambda s: None, stages=["uncut"], skills=["gripper"],
                                after_policy=str(cr_run), after_plan=PLAN, **kw)
    with pytest.raises(ValueError, match="only a policy chain"):
        generate("CutRearrange", 1, out, workers=0, profile="tiny", skills=["gripper"], after="knife+gripper",
                 goal_stage="both_moved", log=lambda s: None)
    with pytest.raises(ValueError, match="not a skill"):
        gen(after="knife+spoon", goal_stage="both_moved")
    s = gen(after="knife+gripper", goal_stage="both_moved")
    assert s["done"] == 1, s["errors"]
    pid = policy_id(cr_run, *PLAN)
    (f,) = out.glob("*.npz")
    assert f.name.endswith(f"_gripper-after-knife+gripper-policy-{pid}-to-both_moved.npz")
    assert split_chain_name(f.stem.split("_", 2)[2]) == ("gripper", "knife+gripper", pid)
    c = read_trajectory(f)
    assert c.meta.extra["stage"] == "after_knife+gripper->both_moved"
    # by hand: plan the three skills, execute the first two
    cr = load_task("CutRearrange")
    (i,) = indices_with_stages(cr, "train", ["uncut"], 1, 0, 0, "tiny")
    base = make_configuration(cr, "train", i, 0, "tiny", goal_stage="both_moved")
    env = jobs.get_env("CutRearrange", "tiny")
    x, trace = _plan_and_run_first(cr_run, env, base, ("knife", "gripper", "gripper"), 2)
    job = jobs.Job("CutRearrange", "train", i, 0, "gripper", "tiny", "fast", 0, str(out), horizon=H,
                   after="knife+gripper", after_policy=str(cr_run), after_policy_id=pid, after_plan=PLAN,
                   goal_stage="both_moved")
    conf, info = policy_chain_configuration(env, job, base)
    np.testing.assert_allclose(conf.init_particles, x, atol=1e-6)
    assert info["after_policy_steps"] == sum(trace.skill_steps[:2]) == c.meta.extra["after_policy_steps"]
    with pytest.raises(ValueError, match="leave no step"):
        policy_chain_configuration(env, dataclasses.replace(job, after="knife+gripper+gripper"), base)
