"""``geometry_msgs/TwistStamped`` (m/s, rad/s in ``world``) <-> a tool's normalized action.

Per action dimension: ``normalized = rate * control_period / scale`` (clipped to [-1, 1]),
where ``scale`` is the tool's per-step scale from its :class:`~diffskill_ros.config.ActionSpec`
(metres or radians per step at action 1) and ``rate`` is the twist component that dimension
drives, expressed in the simulator frame (see :mod:`msgs_adapters.frames`). Dimensions are
matched by *name*, so layouts with zero-scale padding dimensions work too. Per motion model:

- ``rigid``: x, y, z = linear velocity, rx, ry, rz = angular velocity, about the simulator's
  axes (world axes of the sim frame).
- ``gripper``: as rigid, but rx, ry, rz are in the tool's local frame (needs the tool's
  orientation), as in diffskill_ros.sim.kinematics (translation stays in sim axes); ``gap``
  comes from ``/tools/gripper/gap_velocity_cmds`` (m/s, positive opens), and because a positive
  simulator gap action *closes*, ``gap = -velocity * period / scale``.
- ``rolling``: ``spin`` = angular velocity about the pin axis a (local z), ``yaw`` = angular
  velocity about the vertical u (sim +y) *with the simulator's sign*: a positive yaw action
  turns the pin by -yaw about +u (diffskill_ros.sim.kinematics), so ``yaw = -w.u``; ``dy`` =
  vertical velocity; ``slide`` = travel along the rolling direction d minus the
  rolling-without-slip part, ``v.d - spin * radius``, with ``d = normalize(a x u)`` (the
  direction a pin spinning positively about a rolls in).

A zero-scale dimension maps to 0 (no motion). The inverse (:func:`action_to_twist`) is exact for
the dimensions with non-zero scale.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from msgs_adapters.errors import AdapterError, msg_class
from msgs_adapters.frames import R_WS, quat_to_matrix

_UP = np.array([0.0, 1.0, 0.0])  # simulator vertical


def rolling_axes(quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pin axis a, rolling direction d) of a rolling pin in the simulator frame.

    Args:
        quat: pin orientation (w, x, y, z) in the simulator frame; the pin axis is local z.

    Raises:
        AdapterError: the pin axis is (nearly) vertical, so it cannot roll.
    """
    a = quat_to_matrix(quat) @ np.array([0.0, 0.0, 1.0])
    d = np.cross(a, _UP)
    n = np.linalg.norm(d)
    if n < 1e-6:
        raise AdapterError("rolling pin axis is vertical; no rolling direction")
    return a, d / n


def _rates_sim(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    tw = getattr(msg, "twist", msg)
    v = np.array([tw.linear.x, tw.linear.y, tw.linear.z], dtype=np.float64)
    w = np.array([tw.angular.x, tw.angular.y, tw.angular.z], dtype=np.float64)
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(w))):
        raise AdapterError(f"twist has non-finite values: linear {v}, angular {w}")
    return R_WS.T @ v, R_WS.T @ w


def _need_quat(tool: Any, quat: Any) -> np.ndarray:
    if quat is None:
        raise AdapterError(f"tool {tool.name} ({tool.motion}) needs its current orientation")
    return np.asarray(quat, dtype=np.float64)


def _radius(tool: Any) -> float:
    return float(tool.size[1]) if tool.shape == "capsule" else float(tool.size[0])


def _check_period(period: float) -> float:
    period = float(period)
    if not np.isfinite(period) or period <= 0:
        raise AdapterError(f"control period must be positive, got {period}")
    return period


def twist_to_action(msg: Any, tool: Any, period: float, quat: np.ndarray | None = None, *,
                    clip: bool = True) -> np.ndarray:
    """Normalized action (tool.action.dim,) of one tool from a Twist or TwistStamped in world.

    Args:
        msg: ``geometry_msgs/TwistStamped`` (or ``Twist``); the frame id is the caller's check.
        tool: the tool's ``ToolSpec`` (motion model, action names and scales, size).
        period: control period in seconds (one action step).
        quat: the tool's current orientation (w, x, y, z) in the simulator frame; needed for
            'rolling' and 'gripper'.
        clip: clip to [-1, 1] (set False to see how oversized a command is).

    Returns:
        float64 array; the gripper's 'gap' entry is 0 (see :func:`gap_velocity_to_action`).

    Raises:
        AdapterError: non-finite twist, static tool, missing orientation, bad period.
    """
    period = _check_period(period)
    v, w = _rates_sim(msg)
    if tool.motion == "rigid":
        rates = dict(zip(("x", "y", "z", "rx", "ry", "rz"), (*v, *w)))
    elif tool.motion == "gripper":
        R = quat_to_matrix(_need_quat(tool, quat))
        rates = dict(zip(("x", "y", "z", "rx", "ry", "rz"), (*v, *(R.T @ w))))
    elif tool.motion == "rolling":
        a, d = rolling_axes(_need_quat(tool, quat))
        spin = float(w @ a)
        rates = {"spin": spin, "yaw": -float(w @ _UP), "dy": float(v @ _UP),
                 "slide": float(v @ d) - spin * _radius(tool)}
    else:
        raise AdapterError(f"tool {tool.name} is {tool.motion}; it takes no commands")
    out = np.zeros(tool.action.dim)
    for i, (name, scale) in enumerate(zip(tool.action.names, tool.action.scale)):
        if scale != 0.0 and name in rates:
            out[i] = rates[name] * period / scale
    return np.clip(out, -1.0, 1.0) if clip else out


def action_to_twist(action: np.ndarray, tool: Any, period: float, quat: np.ndarray | None = None,
                    header: Any = None, *, msg_cls: Any = None) -> Any:
    """TwistStamped in world (m/s, rad/s) that :func:`twist_to_action` maps back to ``action``.

    Args:
        action: normalized action (tool.action.dim,); a 'gap' entry is ignored.
        tool, period, quat: as in :func:`twist_to_action`.
        header: header to copy in (frame id should be ``world``), or None.
        msg_cls: the TwistStamped class (default ``geometry_msgs.msg.TwistStamped``).

    Raises:
        AdapterError: wrong action length, non-finite values, static tool, missing orientation.
    """
    period = _check_period(period)
    a_in = np.asarray(action, dtype=np.float64).reshape(-1)
    if a_in.size != tool.action.dim or not np.all(np.isfinite(a_in)):
        raise AdapterError(f"tool {tool.name} needs a finite action of length {tool.action.dim}, got {a_in}")
    r = {n: a * s / period for n, s, a in zip(tool.action.names, tool.action.scale, a_in)}
    g = r.get
    if tool.motion in ("rigid", "gripper"):
        v = np.array([g("x", 0.0), g("y", 0.0), g("z", 0.0)])
        w = np.array([g("rx", 0.0), g("ry", 0.0), g("rz", 0.0)])
        if tool.motion == "gripper":
            R = quat_to_matrix(_need_quat(tool, quat))
            w = R @ w
    elif tool.motion == "rolling":
        ax, d = rolling_axes(_need_quat(tool, quat))
        spin = g("spin", 0.0)
        w = spin * ax - g("yaw", 0.0) * _UP
        v = (g("slide", 0.0) + spin * _radius(tool)) * d + g("dy", 0.0) * _UP
    else:
        raise AdapterError(f"tool {tool.name} is {tool.motion}; it takes no commands")
    v, w = R_WS @ v, R_WS @ w
    msg = msg_class(msg_cls, "geometry_msgs.msg", "TwistStamped")()
    if header is not None:
        msg.header = header
    msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z = (float(x) for x in v)
    msg.twist.angular.x, msg.twist.angular.y, msg.twist.angular.z = (float(x) for x in w)
    return msg


def _gap_scale(tool: Any) -> float:
    names = tuple(tool.action.names)
    if "gap" not in names:
        raise AdapterError(f"tool {tool.name} has no 'gap' action dimension")
    return float(tool.action.scale[names.index("gap")])


def gap_velocity_to_action(velocity: float, tool: Any, period: float, *, clip: bool = True) -> float:
    """Normalized simulator gap action from a finger-gap velocity (m/s, positive opens).

    The simulator's positive gap action closes, hence the sign flip.

    Raises:
        AdapterError: non-finite velocity, or the tool has no 'gap' dimension.
    """
    period = _check_period(period)
    velocity = float(velocity)
    if not np.isfinite(velocity):
        raise AdapterError(f"gap velocity is not finite: {velocity}")
    scale = _gap_scale(tool)
    a = 0.0 if scale == 0.0 else -velocity * period / scale
    return float(np.clip(a, -1.0, 1.0)) if clip else a


def action_to_gap_velocity(action: float, tool: Any, period: float) -> float:
    """Finger-gap velocity (m/s, positive opens) of a normalized simulator gap action."""
    return -float(action) * _gap_scale(tool) / _check_period(period)
