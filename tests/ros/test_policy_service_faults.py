"""policy_node when /sim/reset_tools loses its answer (realtime, real processes).

A lost service answer used to leave the node 'executing' forever with every tool stopped (a
flaky CI timeout, 2026-12-18). Now an overdue reset is called again (it is idempotent) and, once
the retries are spent, the execution stops with an ERROR diagnostic. The sim_node's reset
service is renamed and served through ``lossy_service.py``, which drops the requests it is told to.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistStamped
from sensor_msgs.msg import Image
from std_msgs.msg import String
from std_srvs.srv import Trigger

from ros_helpers import SIM_READY, SIM_START_TIMEOUT, Probe, Proc, python_cmd, sim_cmd

import msgs_adapters as ma

TOOLS = ("spatula", "rolling_pin")
LOSSY = Path(__file__).with_name("lossy_service.py")
SERVICE_TIMEOUT = 1.5  # s


def _node(module: str, **params) -> list[str]:
    cmd = python_cmd("-m", module, "--ros-args")
    for k, v in params.items():
        cmd += ["-p", f"{k}:={str(v).lower() if isinstance(v, bool) else v}"]
    return cmd


@pytest.fixture(scope="module")
def stack(module_ros_domain, tmp_path_factory):
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from test_evaluate import train_tiny_models

    root = tmp_path_factory.mktemp("policy_faults")
    models = train_tiny_models(root)
    sim = Proc(sim_cmd("task:=LiftSpread", "split:=test", "mode:=realtime") + ["-r", "sim/reset_tools:=sim/reset_tools_real"],
               root / "sim.log")
    policy = Proc(_node("policy_node", task="LiftSpread", models=models, threads=1, mode="realtime",
                        stale_timeout=2.0, service_timeout=SERVICE_TIMEOUT, service_retries=1, **{
                            "executor.max_steps": 4, "executor.zero_steps": 1, "executor.done_threshold": 1.0}),
                  root / "policy.log")
    sim.wait_for_output(SIM_READY, SIM_START_TIMEOUT)
    policy.wait_for_output("policy_node ready", 120.0)
    probe = Probe()
    twists = {t: probe.collect(TwistStamped, f"tools/{t}/delta_twist_cmds", "default") for t in TOOLS}
    states: list[tuple[float, int, str]] = []

    def on_diag(arr):
        for st in arr.status:
            if st.name == "policy_node: execution":
                states.append((time.monotonic(), st.level[0] if isinstance(st.level, bytes) else st.level, st.message))
    probe.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 100)
    s = {"probe": probe, "twists": twists, "states": states, "policy": policy, "root": root, "plan_id": 0,
         "plan_pub": probe.publisher(String, "plan", "latched")}
    s["subgoal_pubs"] = [(probe.publisher(Image, f"plan/subgoal_{i}/color/image_raw", "latched"),
                          probe.publisher(Image, f"plan/subgoal_{i}/depth/image_raw", "latched")) for i in (1, 2)]
    yield s
    probe.close()
    policy.stop()
    sim.stop()


def _lossy(s, name: str, **params) -> Proc:
    cmd = python_cmd(str(LOSSY), "--ros-args")
    for k, v in params.items():
        cmd += ["-p", f"{k}:={str(v).lower() if isinstance(v, bool) else v}"]
    p = Proc(cmd, s["root"] / f"{name}.log")
    p.wait_for_output("lossy_service up", 60.0)
    return p


def _execute(s) -> float:
    """Publish a new two-skill plan (spatula, rolling pin) with blank subgoals; /policy/start it."""
    s["plan_id"] += 1
    stamp = 1_000_000_000 * s["plan_id"]
    s["plan_pub"].publish(ma.plan_to_string({"plan_id": s["plan_id"], "stamp_ns": stamp, "tool_ids": [0, 1],
                                             "skills": list(TOOLS)}))
    for rgb, depth in s["subgoal_pubs"]:
        for pub, arr, enc in ((rgb, np.zeros((64, 64, 3), np.uint8), "rgb8"),
                              (depth, np.full((64, 64), 0.5, np.float32), "32FC1")):
            msg = ma.numpy_to_image(arr, enc, msg_cls=Image)
            msg.header.stamp = ma.nanoseconds_to_time(stamp)
            pub.publish(msg)
    t0 = time.monotonic()
    s["probe"].spin_until(lambda: "executing" in s["probe"].call(Trigger, "policy/start").message, 30.0,
                          "policy_node to execute the new plan")
    return t0


def _wait_state(s, prefix: str, since: float, timeout: float, fail_on: str | None = None) -> tuple[float, int, str]:
    def seen():
        for t, level, msg in s["states"]:
            if t >= since and fail_on and msg.startswith(fail_on):
                raise AssertionError(f"policy went {msg!r} while waiting for {prefix!r}:\n{s['policy'].text()[-3000:]}")
            if t >= since and msg.startswith(prefix):
                return t, level, msg
        return None
    return s["probe"].spin_until(seen, timeout, f"policy state {prefix!r}")


def test_a_lost_reset_answer_is_called_again_and_the_plan_finishes(stack):
    s = stack
    lossy = _lossy(s, "lossy_drop_first", drop="[1]")
    try:
        t0 = _execute(s)
        _wait_state(s, "finished", t0, 120.0, fail_on="stopped")
        out = lossy.text()
        assert "request 1: dropped" in out and "request 2: forwarded" in out, out
        assert "calling again (2 of 2)" in s["policy"].text()
        for tool in TOOLS:  # both skills ran: the second one only after the repeated reset
            assert any(any(abs(x) > 0 for x in (m.twist.linear.x, m.twist.linear.y, m.twist.linear.z,
                                                m.twist.angular.x, m.twist.angular.y, m.twist.angular.z))
                       for m in s["twists"][tool]), f"{tool} never moved"
    finally:
        lossy.stop()


def test_a_reset_that_never_answers_stops_every_tool_with_an_error(stack):
    s = stack
    lossy = _lossy(s, "lossy_drop_all", drop_all=True)
    try:
        t0 = _execute(s)
        t, level, msg = _wait_state(s, "stopped", t0, 60.0)
        assert "no answer from /sim/reset_tools" in msg and "call 2 of 2" in msg, msg
        assert level == 2, (level, msg)  # diagnostic_msgs ERROR
        assert t - t0 >= 2 * SERVICE_TIMEOUT  # both calls were waited for
        assert lossy.text().count("dropped") == 2, lossy.text()
        s["probe"].spin_for(0.5)
        for tool in TOOLS:
            m = s["twists"][tool][-1].twist
            assert not any(abs(x) > 0 for x in (m.linear.x, m.linear.y, m.linear.z,
                                                m.angular.x, m.angular.y, m.angular.z)), f"{tool} not stopped"
    finally:
        lossy.stop()


@pytest.mark.parametrize("bad", [{"service_timeout": 0.0}, {"service_retries": -1}, {"lockstep_timeout": -1.0}])
def test_watchdog_settings_are_validated(bad):
    from policy_node.node import PolicyNodeConfig

    with pytest.raises(ValueError, match="timeout"):
        PolicyNodeConfig(**bad)
