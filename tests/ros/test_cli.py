"""The ros2-like introspection CLI against a throwaway talker process."""

from __future__ import annotations

import subprocess

import pytest

from ros_helpers import TALKER, python_cmd


def _run(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run(python_cmd("-m", *args), capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def talker(ros_domain, spawn, probe):
    p = spawn(python_cmd(str(TALKER)), "talker")
    p.wait_for_output("talker up")
    probe.wait_for_publishers("/chatter")
    return p


def test_topic_list_info_echo_hz_node_list(talker):
    out = _run("diffskill_ros.topic", "list", "-t")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert "/chatter [std_msgs/msg/String]" in lines and "/image [sensor_msgs/msg/Image]" in lines

    out = _run("diffskill_ros.topic", "info", "/chatter")
    assert out.stdout.splitlines() == ["Type: std_msgs/msg/String", "Publisher count: 1", "Subscription count: 0"]
    out = _run("diffskill_ros.topic", "info", "/chatter", "-v")
    assert "Node name: talker" in out.stdout and "Reliability: RELIABLE" in out.stdout

    out = _run("diffskill_ros.topic", "echo", "/image", "--once")
    assert out.returncode == 0, out.stderr
    assert "encoding: rgb8" in out.stdout and "frame_id: camera_color_optical_frame" in out.stdout
    assert out.stdout.rstrip().endswith("---")
    out = _run("diffskill_ros.topic", "echo", "/image", "--once", "--no-arr")
    assert "data: '<sequence type: sequence<uint8>, length: 36>'" in out.stdout
    out = _run("diffskill_ros.topic", "echo", "/latched", "--once")  # transient local replays
    assert "data: latched hello" in out.stdout

    out = _run("diffskill_ros.topic", "hz", "/chatter", "--duration", "2.5")
    rates = [float(x) for x in __import__("re").findall(r"average rate: ([\d.]+)", out.stdout)]
    assert rates and 12.0 < rates[-1] < 25.0, out.stdout

    out = _run("diffskill_ros.node", "list")
    assert out.stdout.splitlines() == ["/talker"], out.stdout  # hidden CLI nodes not shown
    out = _run("diffskill_ros.node", "info", "/talker")
    assert "    /chatter: std_msgs/msg/String" in out.stdout


def test_unknown_topic_fails_cleanly(ros_domain):
    out = _run("diffskill_ros.topic", "--spin-time", "0.5", "info", "/nope")
    assert out.returncode == 1 and "Unknown topic" in out.stderr
    out = _run("diffskill_ros.topic", "echo", "/nope", "--timeout", "0.5")
    assert out.returncode == 1


@pytest.mark.parametrize("node", ["sim_node", "planner_node", "policy_node"])
def test_node_help_lists_every_parameter_and_starts_nothing(ros_domain, node):
    import importlib

    from msgs_adapters.params import dataclass_to_parameters

    cls = {"sim_node": ("sim_node.params", "SimNodeConfig"), "planner_node": ("planner_node.node", "PlannerNodeConfig"),
           "policy_node": ("policy_node.node", "PolicyNodeConfig")}[node]
    config = getattr(importlib.import_module(cls[0]), cls[1])
    out = _run(node, "--help")
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith(f"usage: python -m {node}")
    for name in dataclass_to_parameters(config):
        assert f"  {name} (default " in out.stdout, name
    assert "ready" not in out.stdout + out.stderr and "Taichi" not in out.stdout + out.stderr
