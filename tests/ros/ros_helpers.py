"""Helpers for ROS tests: isolated domains, real node subprocesses, an in-process probe node.

Every test (or module, for the shared sim) gets a ROS_DOMAIN_ID no concurrent run holds (locked
like launch_testing's domain_coordinator: by binding local TCP port 32768 + id; the range is
1-101, or ``DIFFSKILL_ROS_DOMAIN_RANGE=lo-hi``) and
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, so discovery traffic stays on this machine and
parallel runs do not see each other. Nodes run as separate processes in their own sessions;
teardown stops their whole process groups (SIGINT, then SIGKILL). Tests wait for matching or
for messages, never for a fixed time.
"""

from __future__ import annotations

import os
import random
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import pytest

try:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
except ImportError:  # pragma: no cover - without the 'ros' extra
    rclpy = None

REPO = Path(__file__).resolve().parents[2]
TALKER = Path(__file__).with_name("talker.py")


def _lock_domain() -> tuple[int, socket.socket]:
    from ros_tools import domain_range, lock_domain

    return lock_domain(*domain_range())


def _ros_env_vars(domain: int) -> dict[str, str]:
    from ros_tools import fastdds_profile

    return {"ROS_DOMAIN_ID": str(domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
            "FASTRTPS_DEFAULT_PROFILES_FILE": str(fastdds_profile()), "PYTHONUNBUFFERED": "1",
            "DIFFSKILL_THREADS": os.environ.get("DIFFSKILL_THREADS", "1"),
            "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)}


class Domain:
    """Sets the isolation variables in os.environ (children inherit the rest unchanged)."""

    def __init__(self) -> None:
        self.id, self._sock = _lock_domain()
        self._mp = pytest.MonkeyPatch()
        for k, v in _ros_env_vars(self.id).items():
            self._mp.setenv(k, v)

    def close(self) -> None:
        self._mp.undo()
        self._sock.close()


class Proc:
    """A node subprocess in its own session, output captured to a log file."""

    def __init__(self, cmd: list[str], log: Path, env: dict[str, str] | None = None) -> None:
        self.cmd, self.log = cmd, log
        self._fh = open(log, "wb")
        from ros_tools import domain_lock_fds
        # the node holds the test's domain lock too: an orphan (its test process killed) keeps the id
        # reserved, so no later test shares a domain with it
        self.popen = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=self._fh, stderr=subprocess.STDOUT,
                                      start_new_session=True, cwd=REPO, env=env or dict(os.environ),
                                      pass_fds=domain_lock_fds())
        self.pid = self.popen.pid

    def text(self) -> str:
        """Everything the process printed so far."""
        return self.log.read_text(errors="replace")

    def wait_for_output(self, pattern: str, timeout: float = 30.0) -> re.Match:
        """Wait until ``pattern`` (regex) appears in the output; fail if the process exits first."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            m = re.search(pattern, self.text())
            if m:
                return m
            if self.popen.poll() is not None:
                m = re.search(pattern, self.text())
                if m:
                    return m
                raise AssertionError(f"{self.cmd} exited {self.popen.returncode} before {pattern!r}:\n{self.text()}")
            time.sleep(0.05)
        raise AssertionError(f"no {pattern!r} within {timeout} s from {self.cmd}:\n{self.text()[-4000:]}")

    def stop(self, timeout: float = 10.0) -> int:
        """SIGINT the process group, SIGKILL after ``timeout``; return the exit status."""
        if self.popen.poll() is None:
            try:
                os.killpg(self.pid, signal.SIGINT)
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                pass
        kill_group(self.pid)
        rc = self.popen.wait()
        self._fh.close()
        return rc


def kill_group(pgid: int) -> None:
    """SIGKILL every process left in group ``pgid`` (no-op when it is empty)."""
    try:
        os.killpg(pgid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def alive(pid: int) -> bool:
    """Whether ``pid`` exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state != "Z"


def group_members(pgid: int) -> list[int]:
    """Live processes whose process group is ``pgid``."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except (FileNotFoundError, IndexError, ProcessLookupError):
                continue
            if int(fields[2]) == pgid and fields[0] != "Z":
                out.append(int(d.name))
    return out


class Probe:
    """An in-process rclpy node (own Context) for tests: subscribe, publish, call, wait."""

    def __init__(self, name: str = "_test_probe") -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)  # hidden: leading _
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def close(self) -> None:
        """Destroy the node and shut the context down."""
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()

    def spin_until(self, pred: Callable[[], Any], timeout: float, what: str = "condition") -> Any:
        """Spin until ``pred()`` is truthy (returned) or fail after ``timeout`` s."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            v = pred()
            if v:
                return v
            self.executor.spin_once(timeout_sec=0.02)
        v = pred()
        assert v, f"timed out after {timeout} s waiting for {what}"
        return v

    def spin_for(self, seconds: float) -> None:
        """Spin for a duration (to collect a stream, not to wait for discovery)."""
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.executor.spin_once(timeout_sec=0.01)

    @staticmethod
    def qos(kind: str) -> QoSProfile:
        """'sensor' (best effort), 'default' (reliable, depth 10) or 'latched' (transient local)."""
        if kind == "sensor":  # a fresh copy of qos_profile_sensor_data
            return QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
        if kind == "latched":
            return QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        return QoSProfile(depth=10)

    def collect(self, cls: Any, topic: str, qos: str = "sensor", keep: int = 100000) -> list:
        """Subscribe; received messages are appended to the returned list (last ``keep``)."""
        got: list = []

        def cb(msg):
            got.append(msg)
            del got[:-keep]
        self.node.create_subscription(cls, topic, cb, self.qos(qos))
        return got

    def publisher(self, cls: Any, topic: str, qos: str = "default", timeout: float = 20.0, depth: int = 10):
        """A publisher, returned once at least one subscriber has matched."""
        profile = self.qos(qos)
        profile.depth = depth
        pub = self.node.create_publisher(cls, topic, profile)
        self.spin_until(lambda: pub.get_subscription_count() > 0, timeout, f"a subscriber on {topic}")
        return pub

    def wait_for_publishers(self, topic: str, n: int = 1, timeout: float = 20.0) -> None:
        """Wait until ``topic`` has ``n`` publishers."""
        self.spin_until(lambda: self.node.count_publishers(topic) >= n, timeout, f"{n} publisher(s) on {topic}")

    def call(self, srv_type: Any, name: str, request: Any = None, timeout: float = 30.0) -> Any:
        """Call a service (waiting for it first) and return the response."""
        client = self.node.create_client(srv_type, name)
        assert client.wait_for_service(timeout_sec=timeout), f"service {name} not available"
        future = client.call_async(request if request is not None else srv_type.Request())
        self.spin_until(future.done, timeout, f"response of {name}")
        self.node.destroy_client(client)
        return future.result()


def python_cmd(*args: str) -> list[str]:
    """``[sys.executable, *args]``: the venv interpreter (its bootstrap re-exec keeps the env)."""
    return [sys.executable, *args]


def sim_cmd(*params: str, ns: str | None = None) -> list[str]:
    """Command line of a small, fast sim_node: tiny profile plus ``k:=v`` parameters."""
    cmd = python_cmd("-m", "sim_node", "--ros-args", "-p", "profile:=tiny")
    for p in params:
        cmd += ["-p", p]
    if ns:
        cmd += ["-r", f"__ns:={ns}"]
    return cmd


#: sim_node's log line once it publishes (after the kernels compiled).
SIM_READY = r"sim_node ready"
#: Start-up budget of a sim_node (Taichi compiles its kernels on the first start). Cold compiles
#: differ ~4x between machines of the CI's kind: a LiftSpread/tiny sim_node took 127 s to get
#: ready on one (2026-12-16, CI running beside it), ~30 s on another.
SIM_START_TIMEOUT = 300.0
