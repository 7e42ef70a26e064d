"""The hand-written adjoint of the grid update against Taichi's autodiff of the same kernel.

The grid update (gravity, tool contact with friction and softness, floor friction, walls) is
differentiated by hand in ``MPMSolver.grid_grad``; Taichi's autodiff of ``grid_op`` is the
reference here. Both run on the same recorded substep with the same random cotangent, with
every collider kind (box, capsule, knife, the gripper's two boxes) in contact with the dough.
"""

import numpy as np
import pytest

from diffskill_ros.sim.backend import init_taichi
from diffskill_ros.sim.env import DoughEnv
from diffskill_ros.tasks import load_task

pytestmark = pytest.mark.skipif(init_taichi().precision != "f64", reason="exact comparison in float64")


def ball(center, radius, n, seed=0):
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, size=(8 * n, 3))
    return u[np.linalg.norm(u, axis=1) <= 1][:n] * radius + np.asarray(center)


def grads_after(solver, s, seed_g, kernel):
    """Seed grid_v.grad[s], zero the accumulators, run ``kernel(s)``; return what it accumulated."""
    solver.grid_mm.grad.fill(0)
    solver.col_pos.grad.fill(0)
    solver.col_quat.grad.fill(0)
    solver.grid_v.grad.from_numpy(seed_g)
    kernel(s)
    return {name: getattr(solver, name).grad.to_numpy()
            for name in ("grid_mm", "col_pos", "col_quat")}


def compare(env, actions, substeps):
    for a in actions:
        env.step(a)
    solver = env.solver
    rng = np.random.default_rng(0)
    shape = solver.grid_v.grad.shape + (3,)
    for s in substeps:
        g = rng.normal(size=shape)
        ref = grads_after(solver, s, g, solver.grid_op.grad)
        ours = grads_after(solver, s, g, solver.grid_grad)
        for name, r in ref.items():
            err = np.abs(ours[name] - r).max() / (np.abs(r).max() + 1e-300)
            assert err < 1e-9, f"substep {s}, {name}.grad: relative error {err:.2e}"
        # The tools really touch the dough: every collider gets a pose gradient.
        touching = np.abs(ref["col_pos"][s + 1]).max(-1) > 0
        yield touching


def test_grid_adjoint_matches_autodiff_box_capsule_floor():
    env = DoughEnv(load_task("LiftSpread"), "tiny")
    # One ball on the floor against the board's side with the spatula inside its edge (box,
    # floor friction, the board: a static box); one on the board under the pin (capsule).
    dough = np.concatenate([ball((0.5, 0.05, 0.5), 0.045, 300), ball((0.3, 0.17, 0.5), 0.045, 300, seed=1)])
    env.reset_particles(dough,
                        tool_overrides={"spatula": np.array([0.56, 0.03, 0.5]),
                                        "rolling_pin": np.array([0.3, 0.2, 0.5]),
                                        # off the node lattice: a node exactly on a face is a kink
                                        # where the two adjoints may pick different one-sided slopes
                                        "board": np.array([0.3013, 0.0507, 0.5011])})
    sl = env.task.action_slices()
    a = np.zeros(env.action_dim)
    a[sl["spatula"].start + 0] = -0.7   # into the dough
    a[sl["spatula"].start + 1] = 0.5    # and up
    a[sl["spatula"].start + 5] = 0.6    # rotating about z
    a[sl["rolling_pin"].start + 0] = 0.8  # spin (rolling)
    a[sl["rolling_pin"].start + 2] = -0.9  # press down
    a[sl["rolling_pin"].start + 1] = 0.5  # yaw
    touched = np.zeros(env.solver.K, bool)
    for t in compare(env, [a] * 3, range(0, env.solver.S, 3)):
        touched |= t
    assert touched.all(), f"colliders in contact (rolling pin, spatula, board): {touched}"


def test_grid_adjoint_matches_autodiff_knife_gripper():
    env = DoughEnv(load_task("CutRearrange"), "cpu")  # the profile test_mpm's knife test compiles
    # The blade's edge inside the dough, the gripper's fingers either side of it (off the lattice).
    env.reset_particles(ball((0.5, 0.075, 0.5), 0.07, 600),
                        tool_overrides={"knife": np.array([0.5037, 0.19, 0.5011]),
                                        "gripper": np.array([0.5371, 0.08, 0.5013])})
    sl = env.task.action_slices()
    a = np.zeros(env.action_dim)
    a[sl["knife"].start + 1] = -1.0      # cut down
    a[sl["knife"].start + 0] = 0.3
    a[sl["gripper"].start + 6] = -1.0    # close
    a[sl["gripper"].start + 1] = 0.3
    touched = np.zeros(env.solver.K, bool)
    for t in compare(env, [a] * 3, range(0, env.solver.S, 3)):
        touched |= t
    assert touched.all(), f"colliders in contact: {touched}"
