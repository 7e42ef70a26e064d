"""Tool kinematics on two array backends (numpy for env.step, torch for differentiable rollouts),
checked against explicit formulas and against each other: numpy's closed-form path for moving
tools against the generic array-API formulas that torch runs."""

import numpy as np
import pytest
import torch

from diffskill_ros.sim import kinematics as K
from diffskill_ros.sim.sdf import quat_to_matrix as quat_to_matrix_ref
from diffskill_ros.tasks import load_task

TASKS = ("LiftSpread", "GatherTransport", "CutRearrange", "Lift", "Spread")


def _unit_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def test_products_match_explicit_formulas():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(7, 4)), rng.normal(size=(7, 4))
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    hamilton = np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                         aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)
    np.testing.assert_allclose(K.quat_mul(a, b), hamilton, atol=1e-14)
    u, v = rng.normal(size=(7, 3)), rng.normal(size=(7, 3))
    np.testing.assert_allclose(K.cross(u, v), np.cross(u, v), atol=1e-14)
    q = _unit_quats(rng, 7)
    np.testing.assert_allclose(K.quat_to_matrix(q), quat_to_matrix_ref(q), atol=1e-14)
    np.testing.assert_allclose(K.quat_rotate(q, v), np.einsum("nij,nj->ni", quat_to_matrix_ref(q), v), atol=1e-14)
    np.testing.assert_allclose(K.quat_rotate_inv(q, K.quat_rotate(q, v)), v, atol=1e-14)
    # broadcasting: one quaternion, many vectors (what the board check does)
    np.testing.assert_allclose(K.quat_rotate(q[:1], v), K.quat_rotate(np.repeat(q[:1], 7, 0), v), atol=1e-15)


def test_mixing_numpy_and_torch_is_an_error():
    with pytest.raises(TypeError):
        K.quat_mul(np.ones(4), torch.ones(4, dtype=torch.float64))


@pytest.mark.parametrize("task_name", TASKS)
def test_numpy_and_torch_rigs_agree(task_name):
    """env.step's numpy path and the rollout's torch path give the same poses over an episode of
    large random actions (which drive the tools into the board, where there is one)."""
    task = load_task(task_name)
    rig = K.ToolRig(task, 15)
    rng = np.random.default_rng(1)
    st_np, st_t = rig.initial_states(numpy=True), rig.initial_states()
    actions = rng.uniform(-1.0, 1.0, size=(25, task.action_dim))
    for i, t in enumerate(task.actuated_tools):  # every tool also rests some steps (a fast path)
        actions[3 + 5 * i: 6 + 5 * i, rig.slices[t.name]] = 0.0
    actions[-2:] = 0.0
    for a in actions:
        pos_n, quat_n, st_np = rig.step(st_np, a)
        with torch.no_grad():
            pos_t, quat_t, st_t = rig.step(st_t, torch.from_numpy(a))
        assert isinstance(pos_n, np.ndarray) and pos_n.shape == (16, len(rig.colliders), 3)
        np.testing.assert_allclose(pos_n, pos_t.numpy(), atol=1e-12)
        np.testing.assert_allclose(quat_n, quat_t.numpy(), atol=1e-12)
        for name in st_np:
            for x_n, x_t in zip(st_np[name], st_t[name]):
                np.testing.assert_allclose(x_n, x_t.numpy(), atol=1e-12)


@pytest.mark.parametrize("task_name", TASKS)
def test_still_tools_give_the_same_poses_and_gradients(task_name):
    """``still`` tools (numpy poses, no graph) give bitwise the torch path's poses, and the moving
    tool's action gradients are unchanged, over an episode that pushes tools into the board."""
    task = load_task(task_name)
    rig = K.ToolRig(task, 15)
    rng = np.random.default_rng(2)
    for mover in task.actuated_tools:
        still = frozenset(t.name for t in task.tools if t.name != mover.name)
        actions = np.zeros((12, task.action_dim))
        actions[:, rig.slices[mover.name]] = rng.uniform(-1.0, 1.0, size=(12, mover.action.dim))
        outs = []
        for s in (frozenset(), still):
            a = torch.tensor(actions, requires_grad=True)
            st = rig.initial_states()
            loss, poses = 0.0, []
            for t in range(len(actions)):
                pos, quat, st = rig.step(st, a[t], s)
                poses.append((pos.detach(), quat.detach()))
                loss = loss + (pos * torch.linspace(0.5, 1.5, pos.numel()).reshape(pos.shape)).sum() + quat[..., 1].sum()
            loss.backward()
            outs.append((poses, a.grad[:, rig.slices[mover.name]].clone()))
        for (p0, q0), (p1, q1) in zip(outs[0][0], outs[1][0]):
            assert torch.equal(p0, p1) and torch.equal(q0, q1)
        assert torch.equal(outs[0][1], outs[1][1])
        assert outs[1][1].abs().sum() > 0


@pytest.mark.parametrize("task_name", ["LiftSpread", "GatherTransport"])
def test_board_push_out_leaves_no_sample_inside(task_name):
    """Driving a board-colliding tool down into the board: after the push-out no surface sample
    is inside the board at any substep (checked on freshly computed samples, not the rig's)."""
    task = load_task(task_name)
    tool = next(t for t in task.tools if t.collides_with)
    board = task.tool(tool.collides_with[0])
    rig = K.ToolRig(task, 15)
    st = rig.initial_states(numpy=True)
    over = np.array(board.init_pos, np.float64) + np.array([0.0, 0.5 * board.size[1] + 0.03, 0.0])
    st[tool.name] = (over, *st[tool.name][1:])
    sl = rig.slices[tool.name]
    a = np.zeros(task.action_dim)
    a[sl.start + 1] = -1.0  # straight down
    pts = K.box_sample_points(tool.size)
    touched = False
    for _ in range(8):
        pos, quat, st = rig.step(st, a)
        ci = [i for i, c in enumerate(rig.colliders) if c.tool == tool.name]
        for i in ci:
            world = np.einsum("sij,pj->spi", quat_to_matrix_ref(quat[:, i]), pts) + pos[:, i, None]
            depth = (np.abs(world - np.array(board.init_pos)) - np.array(board.size[:3])).max(-1)
            assert depth.min() > -1e-9, f"{tool.name} sample {-depth.min():.2e} m inside the board"
            touched |= bool((depth.min(-1) < 1e-6).any())
    assert touched, "the tool never reached the board: the test does not exercise the push-out"


def test_axis_quaternions_match_rotation_vectors():
    angle = np.linspace(-2.0, 2.0, 9)[:, None]
    for comp, axis in ((1, (1.0, 0.0, 0.0)), (2, (0.0, 1.0, 0.0)), (3, (0.0, 0.0, 1.0))):
        np.testing.assert_allclose(K._axis_quat(angle, comp), K.quat_from_rotvec(angle * np.array(axis)), atol=1e-15)


def test_rolling_pin_rolls_without_slip_and_yaws_about_up():
    """Closed-form check of the rolling motion: a pure spin moves the centre by spin * radius
    along axis x up, a pure yaw turns the pin axis about +y by -yaw."""
    task = load_task("LiftSpread")
    pin = task.tool("rolling_pin")
    sc = np.asarray(pin.action.scale)
    pos, quat, aux = (np.array(pin.init_pos, np.float64), np.array(pin.init_quat, np.float64), np.zeros(1))
    axis = K.quat_rotate(quat, np.array([0.0, 0.0, 1.0]))
    d = np.cross(axis, [0.0, 1.0, 0.0])
    d /= np.linalg.norm(d)
    p, q, x = K.tool_substep_poses(pin, pos, quat, aux, np.array([0.5, 0.0, 0.0, 0.0]), 10)
    np.testing.assert_allclose(p[-1] - p[0], 0.5 * sc[0] * pin.size[1] * d, atol=1e-12)
    np.testing.assert_allclose(x[-1], [0.5 * sc[0]], atol=1e-12)
    p, q, x = K.tool_substep_poses(pin, pos, quat, aux, np.array([0.0, 0.5, 0.0, 0.0]), 10)
    yaw = -0.5 * sc[1]
    ry = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    np.testing.assert_allclose(K.quat_rotate(q[-1], np.array([0.0, 0.0, 1.0])), ry @ axis, atol=1e-12)
