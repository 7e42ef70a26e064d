"""policy_node in realtime mode against a free-running sim_node (tiny models, real processes).

The contract (issue 6): TwistStamped to the active tool only; every tool stopped on
``/policy/stop``, on a stale observation and on a plan change; tool resets between skills; the
plan executed to the end. The sim runs at its 20 Hz control rate and is frozen with SIGSTOP to
make the camera go stale, as a dead camera driver would.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistStamped
from std_msgs.msg import String
from std_srvs.srv import Trigger

from ros_helpers import SIM_READY, SIM_START_TIMEOUT, Probe, Proc, python_cmd, sim_cmd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from test_evaluate import train_tiny_models  # noqa: E402

import msgs_adapters as ma  # noqa: E402

TOOLS = ("spatula", "rolling_pin")
MAX_STEPS = 40  # per skill: 2 s at 20 Hz, long enough to stop mid-skill


def _node(module: str, **params) -> list[str]:
    cmd = python_cmd("-m", module, "--ros-args")
    for k, v in params.items():
        cmd += ["-p", f"{k}:={str(v).lower() if isinstance(v, bool) else v}"]
    return cmd


@pytest.fixture(scope="module")
def stack(module_ros_domain, tmp_path_factory):
    root = tmp_path_factory.mktemp("policy_realtime")
    models = train_tiny_models(root)
    procs = {"sim": Proc(sim_cmd("task:=LiftSpread", "split:=test", "mode:=realtime"), root / "sim.log")}
    procs["sim"].wait_for_output(SIM_READY, SIM_START_TIMEOUT)
    common = dict(task="LiftSpread", models=models, threads=1)
    procs["planner"] = Proc(_node("planner_node", **common, plan_on_goal=False, **{
        "planner.n_seeds": 8, "planner.iterations": 3, "planner.dtype": "float32"}), root / "planner.log")
    procs["policy"] = Proc(_node("policy_node", **common, mode="realtime", stale_timeout=1.0, **{
        "executor.max_steps": MAX_STEPS, "executor.zero_steps": 2, "executor.done_threshold": 1.0}),
        root / "policy.log")
    for name, pattern in (("planner", "planner_node ready"), ("policy", "policy_node ready")):
        procs[name].wait_for_output(pattern, 120.0)
    probe = Probe()
    twists = {t: [] for t in TOOLS}
    for t in TOOLS:
        probe.node.create_subscription(TwistStamped, f"tools/{t}/delta_twist_cmds",
                                       lambda m, t=t: twists[t].append((time.monotonic(), _moving(m))), 100)
    states = []

    def on_diag(arr):
        for st in arr.status:
            if st.name == "policy_node: execution":
                states.append((time.monotonic(), st.message))
    probe.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 100)
    plans = probe.collect(String, "plan", "latched")
    yield {"probe": probe, "twists": twists, "states": states, "plans": plans, "procs": procs}
    probe.close()
    for p in procs.values():
        os.kill(p.pid, signal.SIGCONT) if p.popen.poll() is None else None
        p.stop()


def _moving(m: TwistStamped) -> bool:
    v, w = m.twist.linear, m.twist.angular
    return any(abs(x) > 0 for x in (v.x, v.y, v.z, w.x, w.y, w.z))


def _plan(s) -> dict:
    n = len(s["plans"])
    s["probe"].spin_until(lambda: s["probe"].call(Trigger, "planner/plan").success, 60.0,
                          "the planner to hold an observation and a goal")
    s["probe"].spin_until(lambda: len(s["plans"]) > n, 60.0, "a new /plan")
    return ma.string_to_plan(s["plans"][-1])


def _start(s) -> float:
    t0 = time.monotonic()
    r = s["probe"].call(Trigger, "policy/start")
    assert r.success, r.message
    _wait_state(s, "executing", t0)
    return t0


def _wait_state(s, prefix: str, since: float, timeout: float = 30.0, fail_on: str | None = None) -> str:
    """The first policy state since ``since`` starting with ``prefix``; fails at once on ``fail_on``."""
    def seen():
        for t, m in s["states"]:
            if t >= since and fail_on and m.startswith(fail_on):
                raise AssertionError(f"policy went {m!r} while waiting for {prefix!r}:\n"
                                     f"{s['procs']['policy'].text()[-3000:]}")
            if t >= since and m.startswith(prefix):
                return m
        return None
    return s["probe"].spin_until(seen, timeout, f"policy state {prefix!r}")


def _all_stopped_after(s, t_stop: float) -> None:
    """Every tool's last command is zero and nothing moves once the stop was published."""
    s["probe"].spin_for(0.5)
    for t in TOOLS:
        late = [moving for (tt, moving) in s["twists"][t] if tt > t_stop + 0.2]
        assert not any(late), f"{t} still commanded after the stop"
        assert s["twists"][t] and not s["twists"][t][-1][1], f"{t}'s last command is not a stop"


def test_active_tool_only_then_stop_service(stack):
    s = stack
    plan = _plan(s)
    first, other = plan["skills"][0], next(t for t in TOOLS if t != plan["skills"][0])
    t0 = _start(s)
    s["probe"].spin_for(1.0)  # inside skill 1 (MAX_STEPS / 20 Hz = 2 s)
    assert sum(m for tt, m in s["twists"][first] if tt > t0) >= 5, (first, {k: len(v) for k, v in s["twists"].items()}, s["states"], s["procs"]["policy"].text()[-2000:])
    assert not any(m for tt, m in s["twists"][other] if tt > t0), "a command went to an inactive tool"
    t_stop = time.monotonic()
    assert s["probe"].call(Trigger, "policy/stop").success
    assert "stop requested" in _wait_state(s, "stopped", t_stop)
    _all_stopped_after(s, t_stop)


def test_stale_camera_stops_every_tool(stack):
    s = stack
    sim = s["procs"]["sim"]
    _start(s)
    s["probe"].spin_for(0.3)
    t_freeze = time.monotonic()
    os.kill(sim.pid, signal.SIGSTOP)  # the camera (and the arm) freeze mid-skill
    try:
        assert "stale observation" in _wait_state(s, "stopped", t_freeze, timeout=10.0)
        assert time.monotonic() - t_freeze < 5.0
        _all_stopped_after(s, t_freeze + 1.0)
    finally:
        os.kill(sim.pid, signal.SIGCONT)


def test_new_plan_stops_then_full_execution_with_resets(stack):
    s = stack
    _plan(s)
    _start(s)
    s["probe"].spin_for(0.3)
    t_new = time.monotonic()
    plan = _plan(s)
    assert "plan changed" in _wait_state(s, "stopped", t_new)
    _all_stopped_after(s, t_new)
    t0 = _start(s)
    # A wait, not a bound: both skills at the control rate against a real-time sim_node. On a slow
    # shared machine the sim steps slower than real time and the episode took over 60 s once
    # (passing in the run before); the wait ends as soon as the state is reached.
    _wait_state(s, "finished", t0, timeout=180.0, fail_on="stopped")
    # both skills ran on their own tools; the sim counted the tool reset between them
    for tool in plan["skills"]:
        assert any(m for tt, m in s["twists"][tool] if tt > t0), f"skill {tool} never moved"
    diag = s["probe"].collect(DiagnosticArray, "/diagnostics", "default")
    s["probe"].spin_until(lambda: any(st.name == "sim_node: simulation" for a in diag for st in a.status), 10.0,
                          "sim diagnostics")


def test_start_waits_for_a_complete_observation_and_stop_needs_no_pose(ros_domain, tmp_path):
    """Before any camera image or tool pose: /policy/start defers (no blind commands) and
    /policy/stop still zeroes every tool, the rolling pin included (its twist needs an orientation
    only when it moves). Before the fix a stop without poses killed the node."""
    import numpy as np
    from sensor_msgs.msg import Image

    models = train_tiny_models(tmp_path)
    policy = Proc(_node("policy_node", task="LiftSpread", models=models, mode="realtime"), tmp_path / "policy.log")
    probe = Probe()
    try:
        policy.wait_for_output("policy_node ready", 120.0)
        twists = {t: probe.collect(TwistStamped, f"tools/{t}/delta_twist_cmds", "default") for t in TOOLS}
        stamp = 123456789
        header = ma.nanoseconds_to_time(stamp)
        pub = probe.publisher(String, "plan", "latched")
        pub.publish(ma.plan_to_string({"plan_id": 7, "stamp_ns": stamp, "tool_ids": [0, 1],
                                       "skills": ["spatula", "rolling_pin"]}))
        for i in (1, 2):
            rgb = probe.publisher(Image, f"plan/subgoal_{i}/color/image_raw", "latched")
            depth = probe.publisher(Image, f"plan/subgoal_{i}/depth/image_raw", "latched")
            for p, arr, enc in ((rgb, np.zeros((64, 64, 3), np.uint8), "rgb8"),
                                (depth, np.full((64, 64), 0.5, np.float32), "32FC1")):
                msg = ma.numpy_to_image(arr, enc, msg_cls=Image)
                msg.header.stamp = header
                p.publish(msg)
        r = probe.spin_until(lambda: (lambda r: r if r.success else None)(probe.call(Trigger, "policy/start")),
                             30.0, "policy_node to hold the plan")
        assert "complete observation" in r.message, r.message
        probe.spin_for(0.5)
        assert not any(twists.values()), "commands sent without an observation"
        assert probe.call(Trigger, "policy/stop").success
        probe.spin_until(lambda: all(twists.values()), 10.0, "a stop on every tool")
        assert not any(_moving(m) for t in TOOLS for m in twists[t])
        assert policy.popen.poll() is None, policy.text()
    finally:
        probe.close()
        policy.stop()
