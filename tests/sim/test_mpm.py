"""Physics regression tests of the MLS-MPM dough simulator (tiny profile, CPU, float64)."""

import dataclasses

import numpy as np
import pytest
import torch

from diffskill_ros.config import PROFILES, resolve
from diffskill_ros.sim.env import DoughEnv, SimulationDiverged
from diffskill_ros.tasks import load_task

ELASTIC = {"physics": {"material": {"yield_stress": 1e9}}}


def ball(center, radius, n, seed=0):
    """n points uniformly in a ball."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, size=(8 * n, 3))
    return u[np.linalg.norm(u, axis=1) <= 1][:n] * radius + np.asarray(center)


def slab(lo, hi, spacing):
    """Regular lattice of points in the box [lo, hi]."""
    axes = [np.arange(a + spacing / 2, b, spacing) for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


@pytest.fixture(scope="module")
def task():
    return load_task("LiftSpread")


@pytest.fixture(scope="module")
def env(task):
    return DoughEnv(task, "tiny")


def test_substeps_use_round_and_paper_profile_matches_original(task):
    paper = resolve(PROFILES["paper"], task.physics)
    assert paper.substeps == 20 and abs(paper.dx - 1 / 64) < 1e-12  # round(2e-3 / 1e-4)
    legacy = resolve(dataclasses.replace(PROFILES["paper"], substep_rounding="floor"), task.physics)
    assert legacy.substeps == 19  # the original's float floor
    assert abs(resolve(dataclasses.replace(PROFILES["paper"], particle_volume="legacy_2d"), task.physics).p_vol
               - (0.5 / 64) ** 2) < 1e-15


def test_grid_mass_equals_particle_mass(env):
    x = ball((0.65, 0.15, 0.5), 0.04, 300)
    env.reset_particles(x)
    env.step(np.zeros(env.action_dim))
    s = env.solver
    lo, hi = s.grid_box(0)
    grid_mass = s.grid_mm.to_numpy()[0, lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2], 3].sum()
    assert grid_mass == pytest.approx(env.n_particles * s._p_mass, rel=1e-9)  # B-splines partition unity
    assert env.particles().shape == (300, 3)


def test_dough_at_rest_stays_at_rest(env, task):
    floor = task.physics.floor_height
    x = slab((0.6, floor, 0.45), (0.7, floor + 0.04, 0.55), env.res.dx / 2)
    env.reset_particles(x, tool_overrides={"spatula": np.array([0.65, 0.3, 0.8])})
    for _ in range(10):  # settle
        env.step(np.zeros(env.action_dim))
    before = env.particles()
    for _ in range(10):
        env.step(np.zeros(env.action_dim))
    after = env.particles()
    assert np.abs(after - before).max() < 0.1 * env.res.dx
    assert np.abs(after.mean(0) - before.mean(0)).max() < 0.01 * env.res.dx
    # Residual MPM jitter is of order dt * g per substep; it must not add up to motion: less than
    # a tenth of a cell over 10 action steps (2 ms each).
    assert np.linalg.norm(env.get_state().v, axis=1).mean() < 0.1 * env.res.dx / (10 * 2e-3)


def _press(task_overrides):
    """Press the spatula 2 cm into a dough slab, lift it off, let the dough settle.

    Returns the loss of slab thickness (5th-95th percentile of particle heights), metres.
    """
    task = load_task("LiftSpread", task_overrides)
    env = DoughEnv(task, "cpu")  # the tiny profile's dx = 1/32 is too coarse: the thin spatula cuts in
    floor = task.physics.floor_height
    top = floor + 0.06
    x = slab((0.55, floor, 0.4), (0.75, top, 0.6), env.res.dx / 2)
    thickness = lambda p: np.percentile(p[:, 1], 95) - np.percentile(p[:, 1], 5)  # noqa: E731
    env.reset_particles(x, tool_overrides={"spatula": np.array([0.65, top + 0.021, 0.5])})
    for _ in range(5):
        env.step(np.zeros(env.action_dim))
    before = thickness(env.particles())
    a = np.zeros(env.action_dim)
    iy = task.action_slices()["spatula"].start + 1
    for u, n in ((-0.2, 10), (0.3, 10), (0.0, 30)):  # down 2 cm slowly, up 3 cm, rest
        a[iy] = u
        for _ in range(n):
            env.step(a)
    return before - thickness(env.particles())


def test_plastic_dent_stays_elastic_springs_back():
    plastic = _press({})
    elastic = _press(ELASTIC)
    assert plastic > 0.004, f"plastic dough should stay thinner after a 2 cm press, lost only {plastic:.4f} m"
    assert abs(elastic) < 0.3 * plastic, f"elastic dough should spring back: {elastic:.4f} vs plastic {plastic:.4f}"


def test_bitwise_deterministic(env):
    x = ball((0.65, 0.12, 0.5), 0.04, 250, seed=3)
    a = np.zeros(env.action_dim)
    a[env.task.action_slices()["spatula"].start + 1] = 0.7
    runs = []
    for _ in range(2):
        env.reset_particles(x)
        for _ in range(5):
            env.step(a)
        runs.append((env.particles(), env.tool_state_array()))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])


def test_bad_actions_raise_before_state_changes_and_clip(env):
    x = ball((0.65, 0.12, 0.5), 0.04, 200, seed=1)
    env.reset_particles(x)
    before = env.get_state()
    for bad in (np.full(env.action_dim, np.nan), np.full(env.action_dim, np.inf), np.zeros(3)):
        with pytest.raises(ValueError):
            env.step(bad)
    after = env.get_state()
    assert np.array_equal(before.x, after.x) and after.step == before.step
    assert np.array_equal(env.tool_state_array(), np.stack([t.as_vector() for t in before.tools.values()]))
    big = np.zeros(env.action_dim)
    big[env.task.action_slices()["spatula"].start] = 7.0
    env.step(big)
    moved = env.tool_states()["spatula"].pos[0] - before.tools["spatula"].pos[0]
    assert moved == pytest.approx(env.task.tool("spatula").action.scale[0])  # clipped to 1


def test_capacity_and_nonfinite_particles_are_errors(env):
    with pytest.raises(ValueError, match="capacity"):
        env.reset_particles(ball((0.65, 0.12, 0.5), 0.05, 10) .repeat(500, axis=0))
    with pytest.raises(ValueError):
        env.reset_particles(np.full((10, 3), np.nan))


def test_diverging_simulation_raises_naming_the_step(env):
    x = ball((0.65, 0.15, 0.5), 0.04, 200, seed=2)
    env.reset_particles(x)
    env.step(np.zeros(env.action_dim))
    st = env.get_state()
    blown = dataclasses.replace(st, F=st.F * 40.0)  # a huge stretch: stress explodes
    env.set_state(blown)
    with pytest.raises(SimulationDiverged, match="step"):
        for _ in range(5):
            before = env.get_state()
            env.step(np.zeros(env.action_dim))
    after = env.get_state()
    assert np.isfinite(after.x).all()  # never left NaN in the state
    for got, want in zip((after.x, after.v, after.C, after.F), (before.x, before.v, before.C, before.F)):
        np.testing.assert_array_equal(got, want)  # the failed step changed nothing
    assert after.step == before.step
    np.testing.assert_array_equal(after.tools["spatula"].pos, before.tools["spatula"].pos)


def test_particle_volume_formula_does_not_change_dynamics(task):
    x = ball((0.65, 0.12, 0.5), 0.04, 200, seed=5)
    out = []
    for pv in ("physical", "legacy_2d"):
        env = DoughEnv(task, dataclasses.replace(PROFILES["tiny"], particle_volume=pv))
        env.reset_particles(x)
        for _ in range(4):
            env.step(np.zeros(env.action_dim))
        out.append(env.particles())
    np.testing.assert_allclose(out[0], out[1], atol=1e-9)


def test_rollout_matches_step(env):
    x = ball((0.65, 0.12, 0.5), 0.04, 200, seed=7)
    env.reset_particles(x)
    actions = torch.zeros(3, env.action_dim, dtype=torch.float64)
    actions[:, env.task.action_slices()["spatula"].start + 1] = 0.8
    states, tools = env.rollout(actions)
    for a in actions.numpy():
        env.step(a)
    np.testing.assert_allclose(states[-1].x.detach().numpy(), env.particles(), atol=1e-6)
    np.testing.assert_allclose(tools[-1]["spatula"][0].numpy(), env.tool_states()["spatula"].pos, atol=1e-12)


def test_envs_sharing_a_solver_keep_their_own_dough(task, env):
    other = DoughEnv(task, "tiny")
    assert other.solver is env.solver  # one compiled solver per task and profile
    env.reset_particles(ball((0.65, 0.12, 0.5), 0.04, 200, seed=8))
    other.reset_particles(ball((0.4, 0.2, 0.5), 0.03, 150, seed=9))
    a = np.zeros(env.action_dim)
    mine = env.particles().copy()
    for _ in range(2):
        other.step(a)
    assert env.n_particles == 200 and np.array_equal(env.particles(), mine)
    env.step(a)
    assert other.n_particles == 150 and other.particles()[:, 0].mean() < 0.5


@pytest.mark.parametrize("dt_factor", [1.0, 0.5])
def test_knife_cuts_the_dough_in_two(dt_factor):
    """At the cpu profile's 12 substeps and at twice as many: the knife's penetration correction
    is a rate, so it clears the blade's path alike (set per substep, 12 substeps left 0.6%)."""
    from diffskill_ros.tasks.generators import make_configuration
    task = load_task("CutRearrange")
    cfg = next(c for c in (make_configuration(task, "train", i) for i in range(30)) if c.stage.startswith("uncut"))
    env = DoughEnv(task, dataclasses.replace(PROFILES["cpu"], base_dt=PROFILES["cpu"].base_dt * dt_factor))
    env.reset(cfg)
    knife = env.tool_states()["knife"]
    cut_x = 0.5 + 0.3 * env.res.dx  # off the node plane, so no face-normal tie at the blade's centre
    env.set_tool_state("knife", dataclasses.replace(knife, pos=np.array([cut_x, *knife.pos[1:]])))
    a = np.zeros(env.action_dim)
    iy = task.action_slices()["knife"].start + 1
    for u, n in ((-0.5, 20), (0.5, 20)):  # down through the dough to the floor, and back up
        a[iy] = u
        for _ in range(n):
            env.step(a)
    x = env.particles()
    left, right = (x[:, 0] < cut_x).sum(), (x[:, 0] > cut_x).sum()
    assert (np.abs(x[:, 0] - cut_x) < 0.01).sum() < 0.005 * len(x), "dough left in the blade's path"
    assert min(left, right) > 0.3 * len(x), (left, right)


def test_differentiable_rollout_diverges_where_step_does(env):
    """A runaway state raises in env.rollout as in env.step (the same speed limit), so the
    trajectory optimiser backs off instead of keeping actions that their replay rejects."""
    x = ball((0.65, 0.15, 0.5), 0.04, 200, seed=2)
    env.reset_particles(x)
    env.step(np.zeros(env.action_dim))
    st = env.get_state()
    env.set_state(dataclasses.replace(st, F=st.F * 40.0))  # a huge stretch: stress explodes
    with pytest.raises(SimulationDiverged, match="limit"):
        env.rollout(torch.zeros((5, env.action_dim), dtype=torch.float64))
