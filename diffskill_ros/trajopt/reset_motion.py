"""Tool reset motion appended to each demonstration (reference section 3, generate_reset_motion).

A proportional controller drives the skill's tools back to their poses at the start of the skill,
in the simulator (it may touch the dough), for at most 200 steps or until every error is below
5e-3 (metres / radians), and the recorded motion is subsampled to at most 20 frames. A step that
diverges (a closed gripper dragging the dough back at full speed can exceed the MPM speed limit)
ends the motion there, unconverged: the skill's own frames before it are sound and are what
training uses, so one bad reset step must not throw the demonstration away.

Control law, per action dimension with scale s (world units per step at action 1): the normalized
action is ``clip(g * error, -1, 1)`` with gain g = 40 per metre for translations and the gripper
gap, 100 per radian for rotations (the reference's numbers), **capped at 1/s** so that one step
never moves further than the remaining error (the reference gains times some of our scales, e.g.
100 x 0.05 rad for the spatula's yaw, would overshoot and oscillate forever). Per motion model:

- rigid / knife: world translation error -> x, y, z; world rotation error (rotation vector of
  q_start q^-1) -> rx, ry, rz.
- gripper: translation as rigid; local rotation error (q^-1 q_start) -> rx, ry, rz; gap error -> gap
  (a positive gap action closes).
- rolling pin: the error along the rolling direction is driven by spin (travel spin * radius), the
  vertical error by dy, the horizontal axis angle by yaw; slide stays 0. The spin angle itself is
  not reset (the capsule is symmetric about its axis).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TRANSLATION_GAIN = 40.0   # per metre (reference)
ROTATION_GAIN = 100.0     # per radian (reference)
MAX_STEPS = 200
TOLERANCE = 5e-3
MAX_FRAMES = 20
UP = np.array([0.0, 1.0, 0.0])


@dataclass
class ResetMotion:
    """The recorded reset motion.

    Args:
        rgb: (R, H, W, 3) uint8 observations after the selected reset steps (R <= max_frames).
        depth: (R, H, W) float32 metric depth, metres (NaN = no return).
        tool_states: (R, K, 8) float32 tool states (``env.tool_state_array``).
        actions: (n_steps, A) float32 every controller action.
        frame_steps: (R,) int indices (0-based, into the n_steps steps) of the kept frames.
        n_steps: controller steps run.
        converged: whether every error fell below the tolerance.
        final_error: largest remaining error (metres or radians).
        diverged: whether a step raised ``SimulationDiverged`` (the motion ends before it; the env
            is left as after the last healthy step).
    """

    rgb: np.ndarray
    depth: np.ndarray
    tool_states: np.ndarray
    actions: np.ndarray
    frame_steps: np.ndarray
    n_steps: int
    converged: bool
    final_error: float
    diverged: bool = False


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def _qconj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) of a unit quaternion (shortest rotation)."""
    q = q / np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    s = np.linalg.norm(q[1:])
    if s < 1e-12:
        return 2.0 * q[1:]
    return q[1:] / s * 2.0 * np.arctan2(s, q[0])


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    u, w = q[1:], q[0]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _gain(g: float, scale: float) -> float:
    return min(g, 1.0 / scale) if scale > 0 else 0.0


def controller_action(task, tools: list[str], current: dict, target: dict) -> tuple[np.ndarray, float]:
    """One proportional-controller action and the largest current error.

    Args:
        task: the task config.
        tools: names of the tools to drive (others get 0).
        current, target: tool name -> ``ToolState`` (pos, quat, gap, spin).

    Returns:
        (A,) normalized action in [-1, 1] and the largest error (metres or radians).
    """
    a = np.zeros(task.action_dim)
    slices = task.action_slices()
    err_max = 0.0
    for name in tools:
        spec = task.tool(name)
        if not spec.actuated:
            continue
        sl, scale = slices[name], np.asarray(spec.action.scale, np.float64)
        cur, tgt = current[name], target[name]
        e = np.asarray(tgt.pos, np.float64) - np.asarray(cur.pos, np.float64)
        u = np.zeros(spec.action.dim)
        if spec.motion == "rolling":
            radius = spec.size[1]
            axis = _rotate(np.asarray(cur.quat, np.float64), np.array([0.0, 0.0, 1.0]))
            d = np.cross(axis, UP)
            d /= max(np.linalg.norm(d), 1e-12)
            e_d, e_y = float(e @ d), float(e[1])
            u[0] = _gain(TRANSLATION_GAIN, scale[0] * radius) * e_d
            u[2] = _gain(TRANSLATION_GAIN, scale[2]) * e_y
            a0 = _rotate(np.asarray(tgt.quat, np.float64), np.array([0.0, 0.0, 1.0]))
            ac, at = axis.copy(), a0.copy()
            ac[1] = at[1] = 0.0
            theta = float(np.arctan2(np.cross(ac, at) @ UP, ac @ at)) if np.linalg.norm(ac) > 1e-9 else 0.0
            # the axis is symmetric: rotate by the smaller of theta and theta -+ pi
            if theta > np.pi / 2:
                theta -= np.pi
            elif theta < -np.pi / 2:
                theta += np.pi
            u[1] = -_gain(ROTATION_GAIN, scale[1]) * theta  # the yaw action rotates by -yaw about +y
            errs = [abs(e_d), abs(e_y), abs(theta) if scale[1] > 0 else 0.0]
        else:
            n_t = min(3, spec.action.dim)
            for i in range(n_t):
                u[i] = _gain(TRANSLATION_GAIN, scale[i]) * e[i]
            errs = [float(np.linalg.norm(e[:3] * (scale[:3] > 0)))]
            if spec.action.dim >= 6:
                qc, qt = np.asarray(cur.quat, np.float64), np.asarray(tgt.quat, np.float64)
                r = _rotvec(_qmul(_qconj(qc), qt)) if spec.motion == "gripper" else _rotvec(_qmul(qt, _qconj(qc)))
                for j in range(3):
                    u[3 + j] = _gain(ROTATION_GAIN, scale[3 + j]) * r[j]
                errs.append(float(np.linalg.norm(r * (scale[3:6] > 0))))
            if spec.motion == "gripper":
                eg = float(tgt.gap - cur.gap)
                u[6] = -_gain(TRANSLATION_GAIN, scale[6]) * eg
                errs.append(abs(eg) if scale[6] > 0 else 0.0)
        a[sl] = np.clip(u, -1.0, 1.0)
        err_max = max(err_max, *errs)
    return a, err_max


def reset_motion(env, tools: list[str], target: dict, max_steps: int = MAX_STEPS, tolerance: float = TOLERANCE,
                 max_frames: int = MAX_FRAMES, render: bool = True) -> ResetMotion:
    """Drive ``tools`` back to ``target`` poses in the simulator and record the motion.

    Args:
        env: the ``DoughEnv`` right after the skill (it moves).
        tools: tool names to reset (the skill's tools).
        target: tool name -> ``ToolState`` to return to (e.g. ``env.tool_states()`` at the skill start).
        max_steps: controller step limit (reference 200).
        tolerance: stop once every error is below this (metres / radians; reference 5e-3).
        max_frames: frames kept, evenly subsampled, the last step always included (reference 20).
        render: record RGB-D (False: empty image arrays, e.g. for timing).

    Returns:
        :class:`ResetMotion`.
    """
    from diffskill_ros.sim.mpm import SimulationDiverged

    snaps, actions = [], []
    converged = diverged = False
    err = 0.0
    for _ in range(int(max_steps)):
        a, err = controller_action(env.task, tools, env.tool_states(), target)
        if err < tolerance:
            converged = True
            break
        try:
            env.step(a)
        except SimulationDiverged:
            diverged = True
            break
        actions.append(a.astype(np.float32))
        pos, quat = env.collider_poses()
        snaps.append((env.particles(), pos, quat, env.tool_state_array()))
    else:
        _, err = controller_action(env.task, tools, env.tool_states(), target)
        converged = err < tolerance
    n = len(snaps)
    keep = np.unique(np.linspace(0, n - 1, min(n, max_frames)).round().astype(int)) if n else np.zeros(0, int)
    H, W = env.camera.height, env.camera.width
    rgb = np.zeros((len(keep), H, W, 3), np.uint8)
    depth = np.zeros((len(keep), H, W), np.float32)
    K = len(env.task.tools)
    ts = np.zeros((len(keep), K, 8), np.float32)
    for j, i in enumerate(keep):
        x, pos, quat, tsa = snaps[i]
        ts[j] = tsa
        if render:
            rgb[j], depth[j] = env.render_snapshot(x, pos, quat)
    A = env.action_dim
    return ResetMotion(rgb=rgb, depth=depth, tool_states=ts,
                       actions=np.asarray(actions, np.float32).reshape(-1, A), frame_steps=keep.astype(np.int64),
                       n_steps=n, converged=bool(converged), final_error=float(err), diverged=diverged)
