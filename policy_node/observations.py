"""The policy's view of the robot: latest colour, depth and tool poses, matched by stamp.

A *complete* observation is colour + depth + every tool pose with one stamp. In lockstep the node
needs the observation that follows its last simulator call: :meth:`Observations.mark_all_seen`
at the call, then :meth:`Observations.fresh` returns only an observation made entirely of
messages received after it (after ``/sim/reset_tools`` the stamp repeats, so stamps alone do not
tell the frames apart; arrival counts do).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

import msgs_adapters as ma


class Observations:
    """Latest message per key ('color', 'depth', tool names), with arrival counters.

    Args:
        tools: names of the tools whose poses complete an observation.
    """

    def __init__(self, tools: list[str]) -> None:
        self.keys = ["color", "depth", *tools]
        self.latest_msgs: dict[str, tuple[int, int, Any]] = {}  # key -> (stamp ns, arrival count, value)
        self.count = 0
        self.mark = 0
        self.received_at = -np.inf

    def add(self, key: str, msg: Any) -> None:
        """Decode and keep a colour / depth Image or a tool PoseStamped."""
        if key == "color":
            value = ma.image_to_numpy(msg, "rgb8")
        elif key == "depth":
            value = ma.depth_image_to_metres(msg)
        else:
            value = ma.world_to_sim_pose(*ma.pose_stamped_to_pose(msg))
        self.count += 1
        self.latest_msgs[key] = (ma.time_to_nanoseconds(msg.header.stamp), self.count, value)
        if self._complete(0) is not None:
            self.received_at = time.monotonic()

    def _complete(self, after: int) -> dict[str, Any] | None:
        got = [self.latest_msgs.get(k) for k in self.keys]
        if any(g is None or g[1] <= after for g in got) or len({g[0] for g in got}) != 1:
            return None
        return {k: g[2] for k, g in zip(self.keys, got)} | {"stamp_ns": got[0][0]}

    def latest(self) -> dict[str, Any] | None:
        """The newest complete observation, or None."""
        return self._complete(0)

    def mark_all_seen(self) -> None:
        """Everything received so far is old for :meth:`fresh`."""
        self.mark = self.count

    def fresh(self) -> dict[str, Any] | None:
        """A complete observation received entirely after the last :meth:`mark_all_seen`, or None."""
        return self._complete(self.mark)

    def age(self) -> float:
        """Wall seconds since the newest complete observation arrived (inf before the first)."""
        return time.monotonic() - self.received_at

    def tool_quat(self, name: str) -> np.ndarray | None:
        """The tool's latest orientation (w, x, y, z) in the simulator frame, or None."""
        got = self.latest_msgs.get(name)
        return None if got is None else got[2][1]
