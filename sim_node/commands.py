"""Tool command intake for sim_node: validation, rejection counts, timeouts, the action vector.

Pure Python on top of msgs_adapters (no rclpy), so it is testable without a graph. A command is
rejected, never applied, when its frame id is not the world frame, it holds NaN/inf, or it asks
for more than ``max_ratio`` times the tool's per-step scale; otherwise it is converted with
:func:`msgs_adapters.twist_to_action` and clipped to [-1, 1].
"""

from __future__ import annotations

from collections import Counter
from typing import Any, Callable

import numpy as np

from msgs_adapters import AdapterError, gap_velocity_to_action, twist_to_action


class CommandBuffer:
    """Latest accepted command per tool, in normalized action units.

    Args:
        task: the TaskConfig (actuated tools and action slices).
        period: control period, s.
        timeout: a command older than this no longer moves its tool (realtime mode), s.
        max_ratio: rejection threshold on |normalized action| before clipping.
        world_frame: the only frame id accepted on twists.
        orientation: callable tool name -> current quaternion (w, x, y, z), simulator frame.
    """

    def __init__(self, task: Any, period: float, timeout: float, max_ratio: float, world_frame: str,
                 orientation: Callable[[str], np.ndarray]) -> None:
        self.task, self.period, self.timeout, self.max_ratio = task, period, timeout, max_ratio
        self.world_frame, self.orientation = world_frame, orientation
        self.slices = task.action_slices()
        self.tools = {t.name: t for t in task.actuated_tools}
        self.grippers = [t.name for t in task.actuated_tools if "gap" in t.action.names]
        self._twist: dict[str, tuple[np.ndarray, float]] = {}
        self._gap: dict[str, tuple[float, float]] = {}
        self.accepted: Counter = Counter()
        self.rejected: Counter = Counter()
        self.stale_stops = 0
        self._was_active: set[str] = set()

    def on_twist(self, tool: str, msg: Any, now: float) -> str | None:
        """Take a TwistStamped for ``tool`` received at ``now`` (s); return a rejection reason or None."""
        frame = msg.header.frame_id
        if frame != self.world_frame:
            return self._reject(tool, "frame_id", f"frame_id {frame!r} != {self.world_frame!r}")
        try:
            a = twist_to_action(msg, self.tools[tool], self.period, self.orientation(tool), clip=False)
        except AdapterError as exc:
            return self._reject(tool, "non_finite", str(exc))
        lin, ang = self._limits(tool)
        tw = msg.twist
        if max(abs(tw.linear.x), abs(tw.linear.y), abs(tw.linear.z)) > lin or \
                max(abs(tw.angular.x), abs(tw.angular.y), abs(tw.angular.z)) > ang:
            return self._reject(tool, "oversized", f"twist beyond {lin:.3g} m/s or {ang:.3g} rad/s")
        if np.max(np.abs(a), initial=0.0) > self.max_ratio:
            return self._reject(tool, "oversized", f"{np.max(np.abs(a)):.3g} x the per-step scale")
        self._twist[tool] = (np.clip(a, -1.0, 1.0), now)
        self.accepted[tool] += 1
        return None

    def on_gap(self, tool: str, velocity: float, now: float) -> str | None:
        """Take a finger-gap velocity (m/s, positive opens); return a rejection reason or None."""
        try:
            a = gap_velocity_to_action(velocity, self.tools[tool], self.period, clip=False)
        except AdapterError as exc:
            return self._reject(tool, "non_finite", str(exc))
        if abs(a) > self.max_ratio:
            return self._reject(tool, "oversized", f"{abs(a):.3g} x the per-step gap scale")
        self._gap[tool] = (float(np.clip(a, -1.0, 1.0)), now)
        self.accepted[tool + "/gap"] += 1
        return None

    def _limits(self, tool: str) -> tuple[float, float]:
        """Sanity bounds on raw twist components: max_ratio x the tool's fastest axis of each kind.

        They also catch absurd values on axes the tool cannot actuate (which map to 0).
        """
        spec = self.tools[tool]
        lin = [s for n, s in zip(spec.action.names, spec.action.scale) if n in ("x", "y", "z", "dy", "slide")]
        ang = [s for n, s in zip(spec.action.names, spec.action.scale) if n in ("rx", "ry", "rz", "spin", "yaw")]
        radius = spec.size[1] if spec.motion == "rolling" else 0.0
        spin = max([s for n, s in zip(spec.action.names, spec.action.scale) if n == "spin"], default=0.0)
        lin_max = max(lin, default=0.0) + spin * radius
        return (self.max_ratio * max(lin_max, 1e-3) / self.period, self.max_ratio * max(max(ang, default=0.0), 1e-3) / self.period)

    def _reject(self, tool: str, reason: str, detail: str) -> str:
        self.rejected[reason] += 1
        return f"rejected command for {tool}: {detail}"

    def complete(self) -> bool:
        """Whether every actuated tool (and every gripper's gap) has a pending command."""
        return all(t in self._twist for t in self.tools) and all(g in self._gap for g in self.grippers)

    def action(self, now: float | None) -> np.ndarray:
        """The full action vector (A,).

        Args:
            now: realtime mode: the current time, s; commands older than the timeout give 0 and
                are dropped. None (lockstep): every pending command is used once and consumed.
        """
        out = np.zeros(self.task.action_dim)
        active = set()
        for tool, (a, t) in list(self._twist.items()):
            if now is not None and now - t > self.timeout:
                del self._twist[tool]
                continue
            out[self.slices[tool]] = a
            active.add(tool)
        for tool, (g, t) in list(self._gap.items()):
            if now is not None and now - t > self.timeout:
                del self._gap[tool]
                continue
            names = self.tools[tool].action.names
            out[self.slices[tool].start + names.index("gap")] = g
            active.add(tool)
        self.stale_stops += len(self._was_active - active) if now is not None else 0
        self._was_active = active
        if now is None:
            self._twist.clear()
            self._gap.clear()
        return out

    def clear(self) -> None:
        """Forget all pending commands (tools stop)."""
        self._twist.clear()
        self._gap.clear()
        self._was_active = set()
