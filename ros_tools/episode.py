"""One evaluation episode through ROS: sim_node + planner_node + policy_node in lockstep.

Used by ``python -m diffskill_ros.evaluate --through-ros`` (loaded by name, the core library
never imports ROS). The nodes run as processes on a freshly locked ROS_DOMAIN_ID with LOCALHOST
discovery; this process records every observation (colour, depth, ``/dough/points``) from the
``/sim/reset`` on, asks for a plan, starts the policy and waits for its 'finished' diagnostic.
The frames line up one to one with the in-process trace (one per step or tool reset).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ros_tools import domain_lock_fds

REPO = Path(__file__).resolve().parents[1]


def _ros_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


def node_commands(cfg, index: int) -> dict[str, list[str]]:
    """Command lines of the three nodes for configuration ``index`` of ``cfg`` (an EvalConfig)."""
    from msgs_adapters.params import dataclass_to_parameters

    models = str(cfg.models_dir())
    common = {"task": cfg.task, "models": models, "threads": cfg.threads, "sensor_qos": "reliable"}
    sim = {"task": cfg.task, "profile": cfg.profile, "split": cfg.split, "config_index": index, "seed": cfg.seed,
           "mode": "lockstep", "publish_points": True}
    planner = {**common, "plan_on_goal": False, **dataclass_to_parameters(cfg.planner, "planner.")}
    policy = {**common, "mode": "lockstep", "autostart": True, **dataclass_to_parameters(cfg.executor, "executor.")}
    out = {}
    for name, params in (("sim_node", sim), ("planner_node", planner), ("policy_node", policy)):
        cmd = [sys.executable, "-m", name, "--ros-args"]
        for k, v in params.items():
            cmd += ["-p", f"{k}:={_ros_value(v)}"]
        out[name] = cmd
    return out


class _Stack:
    def __init__(self, cmds: dict[str, list[str]], env: dict[str, str], logdir: Path) -> None:
        self.procs = {}
        for name, cmd in cmds.items():
            log = open(logdir / f"{name}.log", "wb")
            self.procs[name] = (subprocess.Popen(cmd, env=env, cwd=REPO, stdin=subprocess.DEVNULL, stdout=log,
                                                 stderr=subprocess.STDOUT, start_new_session=True,
                                                 pass_fds=domain_lock_fds()), log)

    def check(self) -> None:
        for name, (p, log) in self.procs.items():
            if p.poll() is not None:
                raise RuntimeError(f"{name} exited {p.returncode}:\n{Path(log.name).read_text()[-3000:]}")

    def stop(self) -> None:
        for p, _ in self.procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
        t_end = time.monotonic() + 10
        for p, log in self.procs.values():
            try:
                p.wait(max(0.1, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            p.wait()
            log.close()


def run_episode(cfg, index: int, timeout: float = 600.0, domain: int | None = None):
    """Run configuration ``index`` of ``cfg`` through ROS.

    Args:
        cfg: the ``EvalConfig``; index: configuration index.
        timeout: seconds allowed for each wait (node start-up, the execution).
        domain: ROS_DOMAIN_ID to use (already reserved by the caller, e.g. a test fixture);
            default: lock a free one in ``ros_tools.domain_range()``.

    Returns:
        (frames: list of ``planning.execute.Frame``, plan dict from ``/plan``, subgoals
        (rgb (H, h, w, 3), depth (H, h, w)), goal (rgb, depth), wall seconds).

    Raises:
        RuntimeError: a node died, a service failed or the episode timed out.
    """
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import Image, PointCloud2
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    import msgs_adapters as ma
    from diffskill_ros.planning.execute import Frame
    from ros_tools import default_ros_env, domain_range, lock_domain

    t0 = time.monotonic()
    sock = None
    if domain is None:
        domain, sock = lock_domain(*domain_range())
    env = default_ros_env()
    env.update(ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED="1",
               PYTHONPATH=os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p))
    logdir = Path(tempfile.mkdtemp(prefix="diffskill_ros_episode_"))
    stack = _Stack(node_commands(cfg, index), env, logdir)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node("_evaluate_episode", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    rel, latched = QoSProfile(depth=1000), QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    got: dict[str, list] = {"color": [], "depth": [], "points": [], "plan": [], "diag": []}
    subgoals: dict[tuple[int, str], Any] = {}
    goal: dict[str, Any] = {}

    def keep(key):
        return lambda m: got[key].append(m)
    node.create_subscription(Image, "camera/camera/color/image_raw", keep("color"), rel)
    node.create_subscription(Image, "camera/camera/aligned_depth_to_color/image_raw", keep("depth"), rel)
    node.create_subscription(PointCloud2, "dough/points", keep("points"), rel)
    node.create_subscription(String, "plan", keep("plan"), latched)
    node.create_subscription(DiagnosticArray, "/diagnostics", keep("diag"), QoSProfile(depth=100))
    node.create_subscription(Image, "goal/color/image_raw", lambda m: goal.__setitem__("color", m), latched)
    node.create_subscription(Image, "goal/aligned_depth_to_color/image_raw", lambda m: goal.__setitem__("depth", m), latched)
    for i in range(1, 4):
        for k in ("color", "depth"):
            node.create_subscription(Image, f"plan/subgoal_{i}/{k}/image_raw",
                                     lambda m, i=i, k=k: subgoals.__setitem__((i, k), m), latched)

    def spin_until(pred, what, limit=timeout):
        t_end = time.monotonic() + limit
        while time.monotonic() < t_end:
            v = pred()
            if v:
                return v
            stack.check()
            ex.spin_once(timeout_sec=0.02)
        raise RuntimeError(f"timed out waiting for {what() if callable(what) else what} (logs in {logdir})")

    def drain(seconds):
        """Run every callback that arrives within ``seconds`` (spin_once runs one at a time)."""
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.02)

    def call(name, limit=timeout):
        client = node.create_client(Trigger, name)
        spin_until(client.service_is_ready, f"service {name}", limit)
        fut = client.call_async(Trigger.Request())
        spin_until(fut.done, f"response of {name}", limit)
        node.destroy_client(client)
        return fut.result()

    def finished():
        for arr in got["diag"]:
            for st in arr.status:
                if st.name == "policy_node: execution":
                    state = {kv.key: kv.value for kv in st.values}.get("state")
                    if state in ("finished", "stopped"):
                        return st
        return None

    try:
        for s in ("planner/plan", "policy/start", "sim/step"):
            spin_until(node.create_client(Trigger, s).service_is_ready, f"service {s}")
        spin_until(lambda: node.count_subscribers("camera/camera/color/image_raw") >= 3, "camera subscribers")
        # Take every message already on its way: sim_node publishes an observation when it starts,
        # and part of it arriving after the clear would leave the message counts unequal for good.
        drain(0.5)
        for k in got:
            got[k].clear()
        r = call("sim/reset")
        if not r.success:
            raise RuntimeError(f"/sim/reset failed: {r.message}")
        spin_until(lambda: got["color"] and got["depth"] and got["points"] and len(goal) == 2, "the reset observation")
        while True:  # the planner may not hold the reset observation yet
            r = call("planner/plan")
            if r.success:
                break
            ex.spin_once(timeout_sec=0.2)
        spin_until(lambda: got["plan"], "/plan")
        plan = ma.string_to_plan(got["plan"][-1])
        H = len(plan["tool_ids"])
        spin_until(lambda: all((i, k) in subgoals for i in range(1, H + 1) for k in ("color", "depth")), "subgoal images")
        r = call("policy/start")
        if not r.success:
            raise RuntimeError(f"/policy/start failed: {r.message}")
        st = spin_until(finished, "the end of the execution")
        state = {kv.key: kv.value for kv in st.values}
        if state["state"] != "finished":
            raise RuntimeError(f"policy_node stopped: {st.message} (logs in {logdir})")
        drain(0.5)  # the last step's observation was sent before its step response
        spin_until(lambda: len(got["color"]) == len(got["depth"]) == len(got["points"]),
                   lambda: "the last observation (color, depth and point messages: "
                   f"{len(got['color'])}, {len(got['depth'])}, {len(got['points'])})", 30.0)
        n = min(len(got["color"]), len(got["depth"]), len(got["points"]))
        # Frame kinds from the stamps: a tool reset republishes the same stamp. Skill labels count
        # the resets (the settling steps after reset i are labelled i + 1, in process i).
        frames, prev, resets = [], None, 0
        for c, d, p in zip(got["color"][:n], got["depth"][:n], got["points"][:n]):
            stamp = ma.time_to_nanoseconds(c.header.stamp)
            if stamp != ma.time_to_nanoseconds(d.header.stamp) or stamp != ma.time_to_nanoseconds(p.header.stamp):
                raise RuntimeError("observation messages out of step")
            kind = "start" if prev is None else ("reset_tools" if stamp == prev else "act")
            frames.append(Frame(ma.image_to_numpy(c, "rgb8"), ma.depth_image_to_metres(d),
                                ma.world_to_sim_points(ma.pointcloud2_to_points(p)).astype(np.float32),
                                -1 if kind == "start" else min(resets, H - 1), kind))
            resets += kind == "reset_tools"
            prev = stamp
        sub = (np.stack([ma.image_to_numpy(subgoals[(i, "color")], "rgb8") for i in range(1, H + 1)]),
               np.stack([ma.depth_image_to_metres(subgoals[(i, "depth")]) for i in range(1, H + 1)]))
        goal_imgs = (ma.image_to_numpy(goal["color"], "rgb8"), ma.depth_image_to_metres(goal["depth"]))
        return frames, plan, sub, goal_imgs, time.monotonic() - t0
    finally:
        ex.shutdown()
        node.destroy_node()
        ctx.try_shutdown()
        stack.stop()
        if sock is not None:
            sock.close()

