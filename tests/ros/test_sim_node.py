"""sim_node in realtime mode as a real process: streams, commands, services, introspection, fuzzing."""

from __future__ import annotations

import math
import subprocess
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, TwistStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState, PointCloud2
from std_srvs.srv import Trigger

import msgs_adapters as ma
from ros_helpers import SIM_READY, SIM_START_TIMEOUT, Probe, Proc, python_cmd, sim_cmd

COLOR = "/camera/camera/color/image_raw"
DEPTH = "/camera/camera/aligned_depth_to_color/image_raw"
CONTRACT_TOPICS = [COLOR, DEPTH, "/camera/camera/color/camera_info", "/camera/camera/aligned_depth_to_color/camera_info",
                   "/tools/spatula/pose", "/tools/rolling_pin/pose", "/tools/spatula/delta_twist_cmds",
                   "/tools/rolling_pin/delta_twist_cmds", "/joint_states", "/dough/points", "/goal/color/image_raw",
                   "/goal/aligned_depth_to_color/image_raw", "/clock", "/diagnostics"]
W, H = 48, 40  # a non-default size checks the image-size parameters


@pytest.fixture(scope="module")
def sim(module_ros_domain, module_probe, tmp_path_factory):
    proc = Proc(sim_cmd(f"image_width:={W}", f"image_height:={H}", "command_timeout:=0.2", "diagnostics_period:=0.2"),
                tmp_path_factory.mktemp("sim") / "sim_node.log")
    try:
        proc.wait_for_output(SIM_READY, SIM_START_TIMEOUT)
        module_probe.wait_for_publishers(COLOR)
        yield proc
    finally:
        proc.stop()


def _latest_pose(msgs: list) -> np.ndarray:
    p = msgs[-1].pose.position
    return np.array([p.x, p.y, p.z])


def test_images_and_camera_info_share_stamps(sim, module_probe):
    probe = module_probe
    streams = {name: probe.collect(cls, topic) for name, cls, topic in [
        ("color", Image, COLOR), ("depth", Image, DEPTH),
        ("color_info", CameraInfo, "/camera/camera/color/camera_info"),
        ("depth_info", CameraInfo, "/camera/camera/aligned_depth_to_color/camera_info"),
        ("points", PointCloud2, "/dough/points"), ("joints", JointState, "/joint_states")]}
    clock = probe.collect(Clock, "/clock", qos="default")
    goal = probe.collect(Image, "/goal/color/image_raw", qos="latched")

    def common():
        stamps = [{ma.time_to_nanoseconds(m.header.stamp) for m in streams[k]} for k in ("color", "depth", "color_info", "depth_info")]
        return set.intersection(*stamps)
    probe.spin_until(lambda: len(common()) >= 5 and goal, 20.0, "5 complete frames and the latched goal")
    c, d, ci = streams["color"][-1], streams["depth"][-1], streams["color_info"][-1]
    assert (c.encoding, d.encoding) == ("rgb8", "32FC1")
    assert (c.width, c.height, d.width, d.height, ci.width, ci.height) == (W, H) * 3
    assert {m.header.frame_id for m in (c, d, ci, streams["depth_info"][-1])} == {"camera_color_optical_frame"}
    assert ma.image_to_numpy(c).shape == (H, W, 3)
    depth = ma.depth_image_to_metres(d)
    assert np.isfinite(depth).any() and (depth[np.isfinite(depth)] > 0).all()
    K, w, h = ma.camera_info_to_intrinsics(ci)
    assert (w, h) == (W, H) and K[0, 2] == pytest.approx(W / 2, abs=1.0)
    stamps = sorted(common())
    assert all((b - a) % 50_000_000 == 0 for a, b in zip(stamps, stamps[1:]))  # one period per step
    assert clock and max(ma.time_to_nanoseconds(m.clock) for m in clock) >= stamps[-1] - 50_000_000
    pts = ma.pointcloud2_to_points(streams["points"][-1])
    assert pts.shape[0] > 0 and np.isfinite(pts).all() and streams["points"][-1].header.frame_id == "world"
    assert list(streams["joints"][-1].name) == ["rolling_pin_spin"]
    assert (goal[0].width, goal[0].height, goal[0].encoding) == (W, H, "rgb8")


def test_twist_moves_only_the_commanded_tool_and_times_out(sim, module_probe):
    probe = module_probe
    spatula = probe.collect(PoseStamped, "/tools/spatula/pose", keep=50)
    pin = probe.collect(PoseStamped, "/tools/rolling_pin/pose", keep=50)
    probe.spin_until(lambda: spatula and pin, 10.0, "tool poses")
    s0, p0 = _latest_pose(spatula), _latest_pose(pin)
    assert spatula[-1].header.frame_id == "world"
    pub = probe.publisher(TwistStamped, "/tools/spatula/delta_twist_cmds")
    cmd = TwistStamped()
    cmd.header.frame_id = "world"
    cmd.twist.linear.z = 0.1  # world up; 0.5 of the spatula's per-step scale at 20 Hz
    t_end, moved = time.monotonic() + 15.0, False
    while time.monotonic() < t_end and not moved:
        pub.publish(cmd)
        probe.spin_for(0.05)
        moved = _latest_pose(spatula)[2] - s0[2] > 0.02
    assert moved, f"spatula did not rise: {s0} -> {_latest_pose(spatula)}"
    np.testing.assert_array_equal(_latest_pose(pin), p0)  # the other tool did not move
    # Silence for longer than the timeout: the spatula stops.
    probe.spin_for(0.6)
    held = _latest_pose(spatula)
    probe.spin_for(0.5)
    np.testing.assert_array_equal(_latest_pose(spatula), held)
    resp = probe.call(Trigger, "/sim/reset_tools")
    assert resp.success
    probe.spin_until(lambda: np.allclose(_latest_pose(spatula), s0, atol=1e-9), 10.0, "spatula back at start")


def test_services(sim, module_probe):
    resp = module_probe.call(Trigger, "/sim/step")
    assert not resp.success and "realtime" in resp.message
    resp = module_probe.call(Trigger, "/sim/reset")
    assert resp.success and "episode LiftSpread train[0]" in resp.message


def test_introspection_lists_and_echoes_the_sim(sim):
    run = lambda *a: subprocess.run(python_cmd("-m", *a), capture_output=True, text=True, timeout=60)
    # `topic list` has no daemon: it answers once discovery has been quiet for a moment, which on a
    # loaded 2-core CI machine can be before every endpoint arrived; a fresh call then sees them all
    for _ in range(3):
        out = run("diffskill_ros.topic", "list")
        missing = set(CONTRACT_TOPICS) - set(out.stdout.splitlines())
        if not missing:
            break
    assert not missing, out.stdout
    out = run("diffskill_ros.topic", "echo", "/camera/camera/color/camera_info", "--once", "--timeout", "45")
    assert "distortion_model: plumb_bob" in out.stdout and f"width: {W}" in out.stdout, out.stdout + out.stderr
    # latched; the echo's own timeout (below run's) keeps its stderr for the message if it fails
    out = run("diffskill_ros.topic", "echo", "/goal/color/image_raw", "--once", "--no-arr", "--timeout", "45")
    assert "encoding: rgb8" in out.stdout, out.stdout + out.stderr
    # A fresh process discovers each participant's endpoints separately: ask again (within a
    # deadline) until the graph it sees holds the sim's publisher.
    deadline = time.monotonic() + 60.0
    while True:
        out = run("diffskill_ros.topic", "--spin-time", "5", "info", COLOR)
        if "Publisher count: 1" in out.stdout or time.monotonic() > deadline:
            break
    assert "Publisher count: 1" in out.stdout, out.stdout + out.stderr
    out = run("diffskill_ros.node", "list")
    assert "/sim_node" in out.stdout.splitlines()


def _bad_twists():
    values = [math.nan, math.inf, -math.inf, 1e30, -1e9, 500.0]
    frames = ["world", "", "map", "camera_color_optical_frame", "wörld" * 50]
    i = 0
    while True:
        m = TwistStamped()
        v = values[i % len(values)]
        m.header.frame_id = frames[(i // len(values)) % len(frames)]
        if m.header.frame_id != "world":
            v = 0.01 if i % 2 else v  # wrong frame, otherwise fine
        setattr(m.twist.linear if i % 3 else m.twist.angular, "xyz"[i % 3], v)
        yield m
        i += 1


def test_fuzzing_commands_leaves_the_node_alive_and_publishing(sim, module_probe):
    probe = module_probe
    diags = probe.collect(DiagnosticArray, "/diagnostics", qos="default")
    pubs = [probe.publisher(TwistStamped, f"/tools/{t}/delta_twist_cmds", depth=100) for t in ("spatula", "rolling_pin")]
    gen, sent = _bad_twists(), 0

    def rejected():
        for arr in reversed(diags):
            for st in arr.status:
                if st.name == "sim_node: commands":
                    return int({kv.key: kv.value for kv in st.values}.get("rejected_total", 0))
        return 0
    probe.spin_until(lambda: diags, 10.0, "/diagnostics")
    base = rejected()
    # Batches of 50 (the command subscriptions keep 100), each sent once the node has counted the
    # previous one on /diagnostics, so every message is taken and rejection counts are exact.
    for _batch in range(24):
        for _ in range(50):
            pubs[sent % 2].publish(next(gen))
            sent += 1
        target = base + sent
        try:
            probe.spin_until(lambda: rejected() >= target, 20.0, f"{sent} rejections counted on /diagnostics")
        except AssertionError as exc:
            raise AssertionError(f"{exc}; got {rejected() - base}") from None
    assert rejected() - base == sent >= 1000
    assert sim.popen.poll() is None
    images = probe.collect(Image, COLOR)
    probe.spin_for(3.0)
    assert sim.popen.poll() is None, sim.text()
    assert len(images) >= 30, f"only {len(images)} images in 3 s after fuzzing"  # >= 10 Hz on a loaded machine
    assert "rejected command for" in sim.text()  # throttled warnings were logged
    assert sim.text().count("rejected command for") < 100  # ... and throttled


def test_invalid_parameters_are_refused(ros_domain):
    bad = ("mode:=bogus", "control_rate:=fast", "task:=NoSuchTask", "task_overrides:=[1, 2]",
           'task_overrides:="{physics: {material: {youngs_modulus: soft}}}"')
    procs = [subprocess.Popen(sim_cmd(b), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for b in bad]
    for b, p in zip(bad, procs):
        out, err = p.communicate(timeout=90)
        assert p.returncode == 2, (b, out, err)
        assert "sim_node:" in err


def test_divergence_resets_the_episode_and_keeps_publishing(ros_domain, tmp_path):
    """A stiff material (E = 1e7 Pa at the tiny profile's time step) blows up on the first step:
    the node logs it, answers the step with the reset, counts it on /diagnostics, republishes the
    initial observation and carries on."""
    sim = Proc(sim_cmd("mode:=lockstep", "diagnostics_period:=0.2",
                       'task_overrides:="{physics: {material: {youngs_modulus: 10000000.0}}}"'), tmp_path / "sim.log")
    probe = Probe()
    try:
        sim.wait_for_output(SIM_READY, SIM_START_TIMEOUT)
        images = probe.collect(Image, COLOR, "default")
        diags = probe.collect(DiagnosticArray, "/diagnostics", "default")
        for n in (1, 2):
            r = probe.call(Trigger, "sim/step")
            assert not r.success and "diverged" in r.message, r.message
            probe.spin_until(lambda: any(_diag_value(d, "divergence_resets") == str(n) for d in diags), 10.0,
                             f"divergence_resets {n}")
        probe.spin_until(lambda: images, 10.0, "the reset observation")
        assert ma.image_to_numpy(images[-1], "rgb8").shape[2] == 3
        assert "diverged at step 1" in sim.text() and sim.popen.poll() is None
    finally:
        probe.close()
        sim.stop()


def _diag_value(arr, key: str):
    for st in arr.status:
        if st.name == "sim_node: simulation":
            return {kv.key: kv.value for kv in st.values}.get(key)
    return None
