"""Trajectory optimiser on a tiny Lift scene: loss drops, the spatula carries the dough to the goal,
masking, reset motion, oracle. One env for the module (its solver compiles once per process)."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from diffskill_ros.sim.env import DoughEnv
from diffskill_ros.tasks import load_task
from diffskill_ros.tasks.generators import make_configuration
from diffskill_ros.trajopt import (SkillObjective, TrajOptConfig, evaluated_steps, optimize_actions, preset, settle,
                                   skill_mask, solve)
from diffskill_ros.trajopt.reset_motion import controller_action, reset_motion

H = 16  # short horizon keeps the module fast; the objective is the same as at T = 50


@pytest.fixture(scope="module")
def lift():
    task = load_task("Lift")
    env = DoughEnv(task, "tiny")
    conf = make_configuration(task, "train", 0, profile="tiny")
    return task, env, conf


def test_config_presets_and_validation():
    ref = TrajOptConfig.reference("Lift")
    assert (ref.lr, ref.iterations, ref.schedule, ref.subsample, ref.step_stride) == (0.02, 200, "constant", 500, 1)
    assert TrajOptConfig.reference("CutRearrange").lr == 0.01
    assert preset("fast", "Lift").iterations < ref.iterations
    with pytest.raises(ValueError):
        TrajOptConfig(schedule="linear")
    with pytest.raises(ValueError):
        TrajOptConfig(step_stride=0)
    assert evaluated_steps(50, 1) == list(range(1, 51))
    assert evaluated_steps(50, 5)[-1] == 50 and len(evaluated_steps(50, 5)) == 10
    assert evaluated_steps(7, 3) == [1, 4, 7]
    from diffskill_ros.planning import ExecutorConfig
    assert ref.rest_steps == 0 and preset("fast", "Lift").rest_steps == ExecutorConfig().zero_steps
    with pytest.raises(ValueError):
        TrajOptConfig(rest_steps=-1)


def test_skill_mask():
    task = load_task("Lift")
    m = skill_mask(task, "spatula")
    sl = task.action_slices()
    assert m[sl["spatula"]].all() and not m[sl["rolling_pin"]].any()
    assert skill_mask(task, "all").all() and skill_mask(task, None).all()


def test_objective_batched_matches_per_step():
    task = load_task("Lift")
    g = torch.Generator().manual_seed(0)
    goal = torch.rand(60, 3, generator=g, dtype=torch.float64) * 0.05 + 0.3
    xs = [torch.rand(60, 3, generator=g, dtype=torch.float64) * 0.05 + 0.3 + 0.01 * t for t in range(5)]
    obj = SkillObjective(task, goal.numpy(), (), subsample=60, step_stride=1, dtype=torch.float64)
    idx, gidx = torch.arange(60), torch.arange(60)
    tools = [{}] * 5
    parts = obj(xs, torch.zeros(60, 3, dtype=torch.float64), tools, idx, gidx)
    from diffskill_ros.losses import sinkhorn_distance
    per = sum(float(sinkhorn_distance(x, goal)) for x in xs[1:])
    assert parts.shape == pytest.approx(per, rel=2e-3)
    strided = SkillObjective(task, goal.numpy(), (), subsample=60, step_stride=2, dtype=torch.float64)
    ps = strided(xs, torch.zeros(60, 3, dtype=torch.float64), tools, idx, gidx)
    exp = (float(sinkhorn_distance(xs[2], goal)) + float(sinkhorn_distance(xs[4], goal))) * 4 / 2
    assert ps.shape == pytest.approx(exp, rel=2e-3)


def test_optimizer_lowers_loss_and_moves_dough_toward_goal(lift):
    task, env, conf = lift
    cfg = TrajOptConfig.fast(task, iterations=5, lr=0.25, schedule="constant", settle_steps=2)
    res = solve(env, conf, "spatula", cfg, horizon=H)
    assert res.actions.shape == (H, task.action_dim)
    assert np.abs(res.actions).max() <= 1.0 + 1e-6
    assert not res.actions[:, task.action_slices()["rolling_pin"]].any()       # masked to the skill
    # a clear margin: over a 16-step horizon even a perfect lift lowers the summed distance ~20%
    assert res.best_loss < 0.95 * res.initial_loss
    assert {"forward", "backward", "loss", "total"} <= set(res.timings)
    # replay from the settled start: the dough's centroid gets closer to the goal's
    goal_c = conf.goal_particles.mean(0)
    d_start = np.linalg.norm(env.particles().mean(0) - goal_c)
    sp0 = env.tool_states()["spatula"].pos.copy()
    for a in res.actions:
        env.step(a.astype(np.float64))
    d_end = np.linalg.norm(env.particles().mean(0) - goal_c)
    sp1 = env.tool_states()["spatula"].pos
    assert d_end < d_start - 0.01                                               # >= 1 cm closer
    assert np.linalg.norm(sp1 - sp0) > 0.01                                    # the spatula moved
    assert res.normalized_improvement > 0.05


def test_reset_motion_returns_spatula(lift):
    task, env, conf = lift
    env.reset(conf)
    start = env.tool_states()
    a = np.zeros(task.action_dim)
    sl = task.action_slices()["spatula"]
    a[sl] = [-1.0, 1.0, 0, 0, 0, 0.5]
    for _ in range(4):
        env.step(a)
    _, err0 = controller_action(task, ["spatula"], env.tool_states(), start)
    assert err0 > 0.02
    rm = reset_motion(env, ["spatula"], start, max_frames=5)
    assert rm.converged and rm.final_error < 5e-3
    assert 1 <= len(rm.frame_steps) <= 5 and rm.frame_steps[-1] == rm.n_steps - 1
    assert rm.rgb.shape[0] == rm.tool_states.shape[0] == len(rm.frame_steps)
    assert np.linalg.norm(env.tool_states()["spatula"].pos - start["spatula"].pos) < 5e-3


def test_reset_motion_ends_at_a_diverging_step_and_keeps_what_came_before(lift):
    """A real divergence (every particle's deformation gradient tripled: the stress is no longer
    finite) on the first reset step: the motion ends there unconverged and flagged, and the env
    keeps its last healthy state."""
    task, env, conf = lift
    env.reset(conf)
    start = env.tool_states()
    a = np.zeros(task.action_dim)
    a[task.action_slices()["spatula"].start] = 1.0
    for _ in range(3):
        env.step(a)
    state = env.get_state()
    env.set_state(dataclasses.replace(state, F=3.0 * state.F))
    rm = reset_motion(env, ["spatula"], start, max_frames=5)
    assert rm.diverged and not rm.converged and rm.n_steps == 0 and rm.rgb.shape[0] == 0
    assert rm.final_error > 5e-3
    np.testing.assert_array_equal(env.particles(), state.x.astype(np.float32))  # nothing moved


def test_oracle_all_tools(lift):
    from diffskill_ros.trajopt import trajopt_oracle
    task, env, conf = lift
    cfg = TrajOptConfig.reference(task, iterations=1, settle_steps=1)
    actions, ni = trajopt_oracle(env, conf, cfg, horizon=4)
    assert actions.shape == (4, task.action_dim) and math.isfinite(ni)


def test_optimize_actions_from_current_state(lift):
    task, env, conf = lift
    env.reset(conf)
    settle(env, 1)
    r = optimize_actions(env, None, TrajOptConfig(iterations=0), horizon=3)
    assert r.iterations == 0 and len(r.losses) == 1 and r.best_iteration == 0
    assert not r.actions.any()


def test_rest_steps_score_the_dough_where_it_comes_to_rest(lift):
    """The metric of a result with rest steps is that of its actions followed by zero actions."""
    from diffskill_ros.losses.metrics import ShapeMetric
    task, env, conf = lift
    env.reset(conf)
    start = env.particle_state()
    cfg = TrajOptConfig(iterations=2, lr=0.3, rest_steps=4, select="metric")
    metric = ShapeMetric(task.loss)
    metric.reset(start.x.numpy(), np.asarray(conf.goal_particles, np.float32), rng=cfg.seed)
    r = optimize_actions(env, "spatula", cfg, horizon=6, metric=metric)
    assert r.actions.shape == (6, task.action_dim)  # the rest steps are not part of the demo
    env.reset(conf)
    for a in r.actions:
        env.step(a)
    for _ in range(4):
        env.step(np.zeros(task.action_dim))
    assert math.isclose(metric.normalized_improvement(env.particles()), r.normalized_improvement, abs_tol=1e-4)


def test_action_hold_optimises_held_rows(lift):
    """With action_hold h the result is piecewise constant in blocks of h steps (the last block
    cut at T), it still lowers the loss, and the loss it reports is that of its actions."""
    task, env, conf = lift
    T, h = 11, 4
    cfg = TrajOptConfig.fast(task, iterations=3, lr=0.25, schedule="constant", settle_steps=2, action_hold=h)
    res = solve(env, conf, "spatula", cfg, horizon=T)
    a = res.actions
    assert a.shape == (T, task.action_dim)
    for j in range(0, T, h):
        assert (a[j:j + h] == a[j]).all()
    changes = set(np.abs(np.diff(a, axis=0)).sum(1).nonzero()[0].tolist())  # a[t+1] != a[t]
    assert changes <= {h - 1, 2 * h - 1}                                        # only between blocks
    assert np.abs(a).max() > 0 and res.best_loss < res.initial_loss
    with pytest.raises(ValueError):
        TrajOptConfig(action_hold=0)
    with pytest.raises(ValueError):
        TrajOptConfig(smooth_weight=float("nan"))


def test_smooth_weight_penalises_action_changes(lift):
    """The smoothness term's gradient makes the actions change less from step to step than the
    same optimisation without it, and it is part of the reported loss."""
    task, env, conf = lift
    T = 8
    base = TrajOptConfig.fast(task, iterations=3, lr=0.25, schedule="constant", settle_steps=1)

    def tv(cfg):
        r = solve(env, conf, "spatula", cfg, horizon=T)
        return float((np.diff(r.actions, axis=0) ** 2).sum()), r

    tv0, r0 = tv(base)
    tv1, r1 = tv(base.replace(smooth_weight=50.0))
    assert tv1 < 0.5 * tv0
    # iteration 0 has zero actions: the term is 0 there, so the first losses agree
    assert r1.losses[0] == pytest.approx(r0.losses[0], rel=1e-6)


def _losses_from_each_init(env, conf, cfg, inits, T):
    """Each restart's own result: what optimize_actions reaches from that init (spatula skill)."""
    losses = {}
    for name, a0 in inits.items():
        env.reset(conf)
        settle(env, cfg.settle_steps)
        losses[name] = optimize_actions(env, "spatula", cfg, init=a0, horizon=T).best_loss
    return losses


def test_lift_restarts_try_lift_first_inits_and_keep_the_lowest_objective(lift):
    """lift_restarts n adds n inits with the spatula's y at +1 for the first 10, 20, ... steps;
    solve runs them all and returns the one of lowest objective (each restart's own result is
    what optimize_actions gives from that init)."""
    from diffskill_ros.trajopt.optimizer import _restart_inits
    task, env, conf = lift
    T = 12
    cfg = TrajOptConfig.fast(task, iterations=2, lr=0.25, schedule="constant", settle_steps=1, lift_restarts=1)
    inits = dict(_restart_inits(task, conf, "spatula", T, cfg))
    y = task.action_slices()["spatula"].start + task.tool("spatula").action.names.index("y")
    assert set(inits) == {"zeros", "lift10"}
    assert (inits["lift10"][:10, y] == 1).all() and inits["lift10"][10:].sum() == 0
    assert np.count_nonzero(inits["lift10"]) == 10
    res = solve(env, conf, "spatula", cfg, horizon=T)
    assert res.iterations == 2 * cfg.iterations
    losses = _losses_from_each_init(env, conf, cfg, inits, T)
    assert res.restart == min(losses, key=losses.get)
    assert res.best_loss == pytest.approx(min(losses.values()), rel=1e-6)
    # the longest lift leaves a step to act; a skill without a y action, or a bad count, is refused
    long = dict(_restart_inits(task, conf, "spatula", T, cfg.replace(lift_restarts=2)))
    assert (long["lift11"][:11, y] == 1).all() and long["lift11"][11:].sum() == 0
    assert list(dict(_restart_inits(task, conf, "spatula", T, cfg.replace(lift_restarts=3)))) == ["zeros", "lift10", "lift11"]
    with pytest.raises(ValueError, match="lift_restarts"):
        TrajOptConfig(lift_restarts=-1)
    with pytest.raises(ValueError, match="lift_restarts"):
        TrajOptConfig(lift_restarts=1.5)
    with pytest.raises(ValueError, match="no tool"):
        _restart_inits(task, conf, "rolling_pin", T, cfg)
    assert preset("fast", task).lift_restarts == 0  # off by default (the reference)


def test_side_restarts_try_sideways_inits_and_keep_the_lowest_objective(lift):
    """side_restarts n adds the skill's tools' x at -1 and +1 for the first 10, 20, ... steps; solve
    returns the restart of lowest objective. On CutRearrange's cut dough, whose 'auto' restarts are
    the same 10-step pair, each init appears once."""
    from diffskill_ros.trajopt.optimizer import _restart_inits
    task, env, conf = lift
    T = 12
    cfg = TrajOptConfig.fast(task, iterations=2, lr=0.25, schedule="constant", settle_steps=1, side_restarts=1)
    inits = dict(_restart_inits(task, conf, "spatula", T, cfg))
    x = task.action_slices()["spatula"].start + task.tool("spatula").action.names.index("x")
    assert list(inits) == ["zeros", "spatula_x-1", "spatula_x+1"]
    for name, val in (("spatula_x-1", -1.0), ("spatula_x+1", 1.0)):
        assert (inits[name][:10, x] == val).all() and np.count_nonzero(inits[name]) == 10
    res = solve(env, conf, "spatula", cfg, horizon=T)
    assert res.iterations == 3 * cfg.iterations
    losses = _losses_from_each_init(env, conf, cfg, inits, T)
    assert res.restart == min(losses, key=losses.get)
    assert res.best_loss == pytest.approx(min(losses.values()), rel=1e-6)
    assert list(dict(_restart_inits(task, conf, "spatula", T, cfg.replace(side_restarts=2)))) == \
        ["zeros", "spatula_x-1", "spatula_x+1", "spatula_x-1_11", "spatula_x+1_11"]
    cr = load_task("CutRearrange")
    cut = dataclasses.replace(make_configuration(cr, "train", 1, profile="tiny"), stage="cut->one_moved")
    auto = dict(_restart_inits(cr, cut, "gripper", 50, TrajOptConfig.fast(cr)))
    both = dict(_restart_inits(cr, cut, "gripper", 50, TrajOptConfig.fast(cr, side_restarts=1)))
    assert list(both) == list(auto) == ["zeros", "gripper_x-1", "gripper_x+1"]
    assert all(np.array_equal(auto[k], both[k]) for k in auto)
    moved = dataclasses.replace(cut, stage="one_moved->both_moved")
    assert list(dict(_restart_inits(cr, moved, "gripper", 50, TrajOptConfig.fast(cr)))) == ["zeros"]
    assert list(dict(_restart_inits(cr, moved, "gripper", 50, TrajOptConfig.fast(cr, side_restarts=1)))) == \
        ["zeros", "gripper_x-1", "gripper_x+1"]
    for bad in (-1, 1.5, 5):
        with pytest.raises(ValueError, match="side_restarts"):
            TrajOptConfig(side_restarts=bad)
    with pytest.raises(ValueError, match="no tool"):
        _restart_inits(task, conf, "rolling_pin", T, cfg)
    assert preset("fast", task).side_restarts == 0
