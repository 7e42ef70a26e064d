"""ROS figures of the sim node for ``python -m diffskill_ros.bench ros``.

:func:`ros_benchmark` starts ``python -m sim_node`` as a real process (own ROS domain, LOCALHOST
discovery), first in realtime mode, then in lockstep mode, and measures from a client node:

- achieved publish rate of the colour stream in realtime mode (all topics on);
- command-to-motion latency: wall time from the first TwistStamped of a command stream to the
  first ``/tools/spatula/pose`` that shows the tool moved (includes waiting for the next tick);
- lockstep step round trip: ``/sim/step`` call to the new colour image (stamp advanced);
- lockstep control step: what policy_node does per step: publish the TwistStamped, wait for its
  acknowledgement (so the sim holds it before the step), call ``/sim/step``, get the new image.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from typing import Any

import numpy as np

from ros_tools import domain_lock_fds


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms, dtype=np.float64)
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "mean": round(float(a.mean()), 2), "p50": round(float(np.percentile(a, 50)), 2),
            "p95": round(float(np.percentile(a, 95)), 2), "max": round(float(a.max()), 2)}


class _Client:
    def __init__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("_diffskill_bench", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_until(self, pred, timeout: float) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if pred():
                return True
            self.executor.spin_once(timeout_sec=0.005)
        return bool(pred())

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


def _start_sim(env: dict, params: list[str]) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "sim_node", "--ros-args"]
    for p in params:
        cmd += ["-p", p]
    return subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True, pass_fds=domain_lock_fds())


def _stop(proc: subprocess.Popen) -> None:
    for sig, wait in ((signal.SIGINT, 10.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(wait)
        except subprocess.TimeoutExpired:
            continue
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # sweep the group
    except ProcessLookupError:
        pass
    proc.wait()


def ros_benchmark(duration: float = 5.0, profile: str = "tiny", image_size: int = 64, rate: float = 20.0,
                  steps: int = 30, moves: int = 5, start_timeout: float = 180.0) -> dict[str, Any]:
    """Measure the sim node over ROS; returns a JSON-ready dict.

    Args:
        duration: seconds of realtime streaming to count, s.
        profile: simulator profile of the node ('tiny' keeps it quick; 'cpu' is the default node).
        image_size: width = height of the images, pixels.
        rate: control rate in realtime mode, Hz.
        steps: lockstep /sim/step calls to time.
        moves: command-to-motion trials.
        start_timeout: budget for each node start (Taichi compiles kernels on a cold cache), s.

    Returns:
        ``{"realtime": {...}, "command_to_motion_ms": {...}, "lockstep_step_round_trip_ms": {...}, ...}``.

    Raises:
        RuntimeError: the node did not start within ``start_timeout``.
    """
    from geometry_msgs.msg import PoseStamped, TwistStamped
    from rclpy.qos import QoSProfile, qos_profile_sensor_data
    from sensor_msgs.msg import Image
    from std_srvs.srv import Trigger

    from ros_tools import default_ros_env, domain_range, lock_domain

    domain, lock = lock_domain(*domain_range())
    saved = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE")}
    env = default_ros_env()
    env["ROS_DOMAIN_ID"] = str(domain)
    os.environ.update({k: env[k] for k in saved})
    common = [f"profile:={profile}", f"image_width:={image_size}", f"image_height:={image_size}", f"control_rate:={float(rate)}"]
    result: dict[str, Any] = {"profile": profile, "image_size": image_size, "target_rate_hz": rate}
    client = _Client()
    try:
        node = client.node
        stamps: list[tuple[float, int]] = []
        node.create_subscription(Image, "/camera/camera/color/image_raw",
                                 lambda m: stamps.append((time.monotonic(), m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)),
                                 qos_profile_sensor_data)
        poses: list[tuple[float, float]] = []
        node.create_subscription(PoseStamped, "/tools/spatula/pose",
                                 lambda m: poses.append((time.monotonic(), m.pose.position.z)), QoSProfile(depth=10))
        # ---- realtime: rate and command-to-motion
        t0 = time.monotonic()
        sim = _start_sim(env, common + ["mode:=realtime"])
        try:
            if not client.spin_until(lambda: len(stamps) > 0 or sim.poll() is not None, start_timeout) or sim.poll() is not None:
                raise RuntimeError("sim_node (realtime) did not start")
            result["startup_s"] = round(time.monotonic() - t0, 2)
            client.spin_until(lambda: False, 1.0)  # let it settle
            stamps.clear()
            client.spin_until(lambda: False, duration)
            arr = [t for t, _ in stamps]
            gaps = np.diff(arr) * 1e3 if len(arr) > 2 else np.zeros(0)
            result["realtime"] = {"frames": len(arr), "achieved_hz": round((len(arr) - 1) / (arr[-1] - arr[0]), 2) if len(arr) > 2 else 0.0,
                                  "interval_ms": _stats(list(gaps))}
            pub = node.create_publisher(TwistStamped, "/tools/spatula/delta_twist_cmds", QoSProfile(depth=10))
            client.spin_until(lambda: pub.get_subscription_count() > 0, 10.0)
            cmd = TwistStamped()
            cmd.header.frame_id = "world"
            cmd.twist.linear.z = 0.1
            lat = []
            for _ in range(moves):
                client.spin_until(lambda: False, 0.4)  # older than the timeout: the tool is at rest
                z0 = poses[-1][1]
                t_cmd = time.monotonic()
                pub.publish(cmd)
                t_last = t_cmd
                def moved():
                    nonlocal t_last
                    if time.monotonic() - t_last > 0.5 / rate:  # keep streaming like a policy would
                        pub.publish(cmd)
                        t_last = time.monotonic()
                    return poses[-1][1] > z0 + 1e-6 and poses[-1][0] > t_cmd
                if client.spin_until(moved, 5.0):
                    first = next(t for t, z in poses if t > t_cmd and z > z0 + 1e-6)
                    lat.append((first - t_cmd) * 1e3)
            result["command_to_motion_ms"] = _stats(lat)
        finally:
            _stop(sim)
        # ---- lockstep: step round trip
        stamps.clear()
        sim = _start_sim(env, common + ["mode:=lockstep"])
        try:
            if not client.spin_until(lambda: len(stamps) > 0 or sim.poll() is not None, start_timeout) or sim.poll() is not None:
                raise RuntimeError("sim_node (lockstep) did not start")
            cli = node.create_client(Trigger, "/sim/step")
            cli.wait_for_service(timeout_sec=10.0)
            rtt = []
            for _ in range(steps):
                last = stamps[-1][1]
                t_call = time.monotonic()
                fut = cli.call_async(Trigger.Request())
                if client.spin_until(lambda: fut.done() and stamps[-1][1] > last, 10.0):
                    t_img = next(t for t, s in stamps if s > last and t >= t_call)
                    rtt.append((t_img - t_call) * 1e3)
            result["lockstep_step_round_trip_ms"] = _stats(rtt)
            from geometry_msgs.msg import TwistStamped
            from rclpy.duration import Duration
            twist = node.create_publisher(TwistStamped, "/tools/spatula/delta_twist_cmds", 10)
            client.spin_until(lambda: twist.get_subscription_count() > 0, 10.0)
            ctl, acks = [], []
            for _ in range(steps):
                last = stamps[-1][1]
                t_call = time.monotonic()
                twist.publish(TwistStamped())
                twist.wait_for_all_acked(Duration(seconds=5.0))
                acks.append((time.monotonic() - t_call) * 1e3)
                fut = cli.call_async(Trigger.Request())
                if client.spin_until(lambda: fut.done() and stamps[-1][1] > last, 10.0):
                    ctl.append((next(t for t, s in stamps if s > last and t >= t_call) - t_call) * 1e3)
            result["lockstep_control_step_ms"] = _stats(ctl)
            result["command_ack_ms"] = _stats(acks)
        finally:
            _stop(sim)
    finally:
        client.close()
        lock.close()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return result


def main(argv: list[str] | None = None) -> int:
    """``python -m ros_tools.bench [--json] [--profile P] [--duration S]``: print the figures."""
    import argparse
    import json

    p = argparse.ArgumentParser(prog="python -m ros_tools.bench")
    p.add_argument("--json", action="store_true")
    p.add_argument("--profile", default="tiny")
    p.add_argument("--duration", type=float, default=5.0)
    p.add_argument("--image-size", type=int, default=64)
    args = p.parse_args(argv)
    res = ros_benchmark(duration=args.duration, profile=args.profile, image_size=args.image_size)
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
