"""The stack launcher with dummy node processes: up, log forwarding, clean shutdown, no strays."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys

import pytest
import yaml

from ros_helpers import SIM_READY, SIM_START_TIMEOUT, TALKER, alive, group_members, python_cmd


def _stack(tmp_path, nodes) -> str:
    path = tmp_path / "stack.yaml"
    path.write_text(yaml.safe_dump({"env": {"DUMMY_STACK_VAR": "42"}, "nodes": nodes}))
    return str(path)


def _pids(text: str) -> dict[str, int]:
    return {m[0]: int(m[1]) for m in re.findall(r"\[INFO\] \[([\w-]+)\]: process started with pid \[(\d+)\]", text)}


def _assert_no_strays(pids: dict[str, int]) -> None:
    for name, pid in pids.items():
        assert not alive(pid), f"{name} (pid {pid}) still alive"
        assert group_members(pid) == [], f"{name}'s process group {pid} still has members"


def _talker(name: str, **params) -> dict:
    return {"name": name, "script": str(TALKER), "parameters": {"period": 0.1, **params},
            "ros_args": ["-r", f"__node:={name}"]}


def test_launch_up_and_sigint_down(ros_domain, spawn, probe, tmp_path):
    stack = _stack(tmp_path, [_talker("talker_a"), _talker("talker_b")])
    launcher = spawn(python_cmd("-m", "diffskill_ros.launch", stack), "launch")
    launcher.wait_for_output(r"\[talker_a\] .*talker up")
    launcher.wait_for_output(r"\[talker_b\] .*talker up")
    probe.wait_for_publishers("/chatter", n=2)  # both really joined the graph
    probe.spin_until(lambda: {"talker_a", "talker_b"} <= {n for n, _ in probe.node.get_node_names_and_namespaces()},
                     10.0, "both node names")
    pids = _pids(launcher.text())
    assert set(pids) == {"talker_a", "talker_b"}
    os.kill(launcher.pid, signal.SIGINT)  # what Ctrl-C delivers to the launcher
    assert launcher.popen.wait(timeout=20) == 0, launcher.text()
    text = launcher.text()
    assert "[talker_a] talker: interrupted, shutting down" in text  # children got SIGINT, logs forwarded
    assert "[INFO] [talker_b]: process has finished cleanly" in text
    _assert_no_strays(pids)


def test_launch_one_child_dies_stops_the_stack(ros_domain, spawn, tmp_path):
    stack = _stack(tmp_path, [_talker("steady"), _talker("doomed", fail_after=1.0)])
    launcher = spawn(python_cmd("-m", "diffskill_ros.launch", stack, "--sigint-timeout", "5"), "launch")
    assert launcher.popen.wait(timeout=30) == 3, launcher.text()
    text = launcher.text()
    assert re.search(r"\[ERROR\] \[doomed\]: process has died \[pid \d+, exit code 3", text), text
    assert "[steady] talker: interrupted, shutting down" in text
    _assert_no_strays(_pids(text))


def test_launch_stubborn_child_is_escalated(ros_domain, spawn, tmp_path):
    code = "import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); print('stubborn up', flush=True); time.sleep(60)"
    stack = _stack(tmp_path, [{"name": "stubborn", "cmd": [sys.executable, "-c", code]}])
    launcher = spawn(python_cmd("-m", "diffskill_ros.launch", stack, "--sigint-timeout", "0.5",
                                "--sigterm-timeout", "0.5"), "launch")
    launcher.wait_for_output(r"\[stubborn\] stubborn up")
    os.kill(launcher.pid, signal.SIGTERM)
    assert launcher.popen.wait(timeout=20) == 0
    assert "sending SIGTERM" in launcher.text()
    _assert_no_strays(_pids(launcher.text()))


def test_signal_handler_does_no_io(monkeypatch):
    """The handler may interrupt the main thread inside _say (holding its lock): printing there
    deadlocked the launcher when a SIGTERM raced its "process started" line."""
    import ros_tools.launch as launch

    def no_io(*_a, **_k):
        raise AssertionError("the signal handler printed")
    monkeypatch.setattr(launch, "_say", no_io)
    lau = launch.Launcher([], {})
    with launch._print_lock:  # as if the main thread were printing when the signal came
        lau._on_signal(signal.SIGTERM, None)
        lau._on_signal(signal.SIGINT, None)
    assert lau.stop.is_set() and lau.signals == 2 and lau.first_signal == signal.SIGTERM


def test_launch_env_passthrough_and_print(tmp_path):
    code = "import os; print('VAR', os.environ.get('DUMMY_STACK_VAR'), os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE'), 'LD' if os.environ.get('LD_LIBRARY_PATH') else 'noLD')"
    stack = _stack(tmp_path, [{"name": "envdump", "cmd": [sys.executable, "-c", code], "required": True}])
    env = {k: v for k, v in os.environ.items() if k != "ROS_AUTOMATIC_DISCOVERY_RANGE"}
    out = subprocess.run(python_cmd("-m", "diffskill_ros.launch", stack), capture_output=True, text=True,
                         timeout=30, env=env)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "[envdump] VAR 42 LOCALHOST LD" in out.stdout
    out = subprocess.run(python_cmd("-m", "diffskill_ros.launch", stack, "--print"), capture_output=True,
                         text=True, timeout=30)
    assert out.stdout.startswith("envdump: ")
    bad = tmp_path / "bad.yaml"
    bad.write_text("nodes: [{name: x, modle: y}]")
    out = subprocess.run(python_cmd("-m", "diffskill_ros.launch", str(bad)), capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "unknown keys" in out.stderr


@pytest.mark.parametrize("dummy", [None])
def test_default_stack_lists_existing_node_packages(dummy):
    out = subprocess.run(python_cmd("-m", "diffskill_ros.launch", "--print"), capture_output=True, text=True, timeout=30)
    names = [line.split(":")[0] for line in out.stdout.splitlines()]
    from ros_tools.launch import DEFAULT_NODES, _module_exists
    assert names == [m for m in DEFAULT_NODES if _module_exists(m)]


def test_launch_stack_with_sim_node_up_and_down(ros_domain, spawn, probe, tmp_path):
    from std_srvs.srv import Trigger

    params = tmp_path / "sim.yaml"
    params.write_text(yaml.safe_dump({"sim_node": {"ros__parameters": {"profile": "tiny", "mode": "lockstep"}}}))
    stack = _stack(tmp_path, [{"name": "sim_node", "module": "sim_node", "params_file": str(params)},
                              _talker("talker_a")])
    launcher = spawn(python_cmd("-m", "diffskill_ros.launch", stack), "launch")
    launcher.wait_for_output(r"\[sim_node\] .*" + SIM_READY, SIM_START_TIMEOUT)
    resp = probe.call(Trigger, "/sim/step")
    assert resp.success and resp.message == "step 1"  # params file honoured: lockstep mode
    pids = _pids(launcher.text())
    os.kill(launcher.pid, signal.SIGINT)
    assert launcher.popen.wait(timeout=30) == 0, launcher.text()
    assert "[INFO] [sim_node]: process has finished cleanly" in launcher.text()
    _assert_no_strays(pids)
