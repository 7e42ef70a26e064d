"""Lockstep sim_node: two independent runs give bitwise-identical images (both step paths)."""

from __future__ import annotations

import time

import numpy as np
from geometry_msgs.msg import TwistStamped
from sensor_msgs.msg import Image
from std_srvs.srv import Trigger

import msgs_adapters as ma
from ros_helpers import SIM_READY, SIM_START_TIMEOUT, sim_cmd

NS = ("/a", "/b")


def _twist(**kw) -> TwistStamped:
    t = TwistStamped()
    t.header.frame_id = "world"
    for k, v in kw.items():
        setattr(t.twist.linear if k.startswith("v") else t.twist.angular, k[1], v)
    return t


def test_lockstep_is_deterministic(ros_domain, spawn, probe):
    # Two sims side by side in one domain, moved apart by namespace; 16UC1 covers that encoding.
    sims = [spawn(sim_cmd("mode:=lockstep", "depth_encoding:=16UC1", ns=ns), f"sim{ns[1:]}") for ns in NS]
    for s in sims:
        s.wait_for_output(SIM_READY, SIM_START_TIMEOUT)
    color = {ns: probe.collect(Image, f"{ns}/camera/camera/color/image_raw", qos="default") for ns in NS}
    depth = {ns: probe.collect(Image, f"{ns}/camera/camera/aligned_depth_to_color/image_raw", qos="default") for ns in NS}
    for ns in NS:
        probe.wait_for_publishers(f"{ns}/camera/camera/color/image_raw")
    spatula = {ns: probe.publisher(TwistStamped, f"{ns}/tools/spatula/delta_twist_cmds") for ns in NS}
    pin = {ns: probe.publisher(TwistStamped, f"{ns}/tools/rolling_pin/delta_twist_cmds") for ns in NS}
    probe.spin_until(lambda: all(probe.node.count_subscribers(f"{ns}/tools/spatula/delta_twist_cmds") for ns in NS), 10, "subs")
    frames: dict[str, list] = {ns: [] for ns in NS}
    round_trips = []

    def latest(ns):
        return max((ma.time_to_nanoseconds(m.header.stamp) for m in color[ns]), default=-1)
    for step in range(8):
        before = {ns: latest(ns) for ns in NS}
        t0 = time.monotonic()
        for ns in NS:
            if step < 4:  # path 1: /sim/step (no commands: the dough settles under gravity)
                assert probe.call(Trigger, f"{ns}/sim/step").success
            else:         # path 2: a complete command set steps by itself
                spatula[ns].publish(_twist(vx=0.2, vz=0.1))
                pin[ns].publish(_twist(wy=-3.0))  # spin about the pin axis (world -y)
        probe.spin_until(lambda: all(latest(ns) > before[ns] for ns in NS), 30.0, f"step {step} images")
        round_trips.append(time.monotonic() - t0)
        for ns in NS:
            probe.spin_until(lambda: any(ma.time_to_nanoseconds(m.header.stamp) == latest(ns) for m in depth[ns]), 10.0, "depth")
            c = next(m for m in color[ns] if ma.time_to_nanoseconds(m.header.stamp) == latest(ns))
            d = next(m for m in depth[ns] if ma.time_to_nanoseconds(m.header.stamp) == latest(ns))
            frames[ns].append((latest(ns), bytes(c.data), bytes(d.data), d.encoding))
    a, b = frames["/a"], frames["/b"]
    assert [f[0] for f in a] == [1_000_000_000 + 50_000_000 * (i + 1) for i in range(8)]  # one period per step
    assert a == b, "lockstep runs differ"
    assert a[0][3] == "16UC1"
    assert a[0][1] != a[-1][1], "the images did not change over 8 steps"
    print(f"lockstep two-sim step round trip: median {1e3 * float(np.median(round_trips)):.1f} ms")
