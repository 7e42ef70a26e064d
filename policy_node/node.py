"""PolicyNode (lifecycle): executes the latest plan with the per-tool skill policies.

Configure loads the task and models and creates the topics and services; activate allows
execution. ``/policy/start`` executes the latest ``/plan`` once its subgoal images are in;
``/policy/stop``, a stale observation (realtime) or a new plan stop every tool. The command
sequence is :class:`diffskill_ros.planning.SkillExecutor`'s, exactly as in process:

- realtime: a timer at ``control_rate`` sends one command per period (TwistStamped to the
  active tool only, plus its gap velocity for a gripper; ``/sim/reset_tools`` between skills);
- lockstep: after each command the node calls ``/sim/step`` (once the twist is acknowledged, so
  the simulator always applies it first) and acts again on the next observation, so runs are
  deterministic.

Inputs are only what a real robot has: colour + aligned depth images, tool poses, plan topics
and, with ``executor.stop_ratio`` > 0 (the plan monitor), the goal images the plan was made for.
Execution starts only once a complete observation (colour, depth and every tool pose with one
stamp) is in; a command that cannot be formed stops the execution with an ERROR diagnostic
instead of killing the node, and a stop (zero twist to every tool) never needs a pose.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.duration import Duration
from rclpy.lifecycle import Node as LifecycleNode
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, QoSProfile, qos_profile_sensor_data
from sensor_msgs.msg import Image
from std_msgs.msg import Float64, Header, String
from std_srvs.srv import Trigger

import msgs_adapters as ma
from diffskill_ros.planning import ExecutorConfig
from msgs_adapters.params import declare_dataclass
from policy_node.observations import Observations

COLOR = "camera/camera/color/image_raw"
DEPTH = "camera/camera/aligned_depth_to_color/image_raw"
#: the goal images (the planner's input too): the plan monitor scores stopping against them
GOAL = {"color": "goal/color/image_raw", "depth": "goal/aligned_depth_to_color/image_raw"}


@dataclass(frozen=True)
class PolicyNodeConfig:
    """policy_node parameters (``executor.*`` are :class:`~diffskill_ros.planning.ExecutorConfig`).

    Args:
        task: task name (tools, action scales).
        models: training run directory ('' = the bundled ``models/<task>``).
        mode: 'realtime' (timer at control_rate) or 'lockstep' (drives /sim/step).
        control_rate: commands per second, Hz (also sets the twist = action * scale * rate).
        stale_timeout: realtime: stop all tools when the newest observation is older, s (wall).
        lockstep_timeout: lockstep: give up when a step's observation takes longer, s.
        service_timeout: realtime: call ``/sim/reset_tools`` again when its answer takes longer, s
            (wall). Fast DDS can lose a service answer (a client whose response reader is not
            yet matched), and a real arm's reset can hang: without this the node would wait forever.
        service_retries: realtime: repeated reset calls before the execution stops with an ERROR
            (a tool reset is idempotent; lockstep's /sim/step is not, so it is never repeated).
        auto_execute: execute every new plan without /policy/start.
        autostart: configure and activate at start-up (no lifecycle manager needed).
        sensor_qos: 'sensor_data' (best effort, the contract) or 'reliable' (lockstep runs).
        world_frame: frame id of the twists.
        threads: torch CPU threads.
        max_skills: subgoal topics subscribed (/plan/subgoal_1..max_skills).
        executor: skill execution settings ('auto' ``repeat_last``, the default: the models'
            ``planner.json``, resolved at configure).
    """

    task: str = "LiftSpread"
    models: str = ""
    mode: str = "realtime"
    control_rate: float = 20.0
    stale_timeout: float = 0.5
    lockstep_timeout: float = 60.0
    service_timeout: float = 5.0
    service_retries: int = 1
    auto_execute: bool = False
    autostart: bool = True
    sensor_qos: str = "sensor_data"
    world_frame: str = "world"
    threads: int = 1
    max_skills: int = 3
    executor: ExecutorConfig = field(default_factory=lambda: ExecutorConfig().bundle_auto())

    def __post_init__(self) -> None:
        if self.mode not in ("realtime", "lockstep") or self.sensor_qos not in ("sensor_data", "reliable"):
            raise ValueError(f"mode must be realtime|lockstep and sensor_qos sensor_data|reliable, got {self}")
        if self.control_rate <= 0 or self.stale_timeout <= 0 or self.max_skills < 1:
            raise ValueError("need control_rate > 0, stale_timeout > 0, max_skills >= 1")
        if self.lockstep_timeout <= 0 or self.service_timeout <= 0 or self.service_retries < 0:
            raise ValueError("need lockstep_timeout > 0, service_timeout > 0, service_retries >= 0")


class PolicyNode(LifecycleNode):
    """See the module docstring."""

    def __init__(self) -> None:
        super().__init__("policy_node")
        self.config = declare_dataclass(self, PolicyNodeConfig)
        self.models = None
        self.active, self.state, self.reason = False, "unconfigured", ""
        self.plan, self.subgoals, self.skills, self.start_requested = None, {}, None, False
        self.goal: dict[str, tuple[int, np.ndarray]] = {}
        self.busy_since: float | None = None
        # The outstanding simulator call: (sequence number, client, attempt, future). Answers to
        # any other sequence number (a call given up, stopped or replaced) are ignored.
        self._pending: tuple | None = None
        self._seq = 0

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state) -> TransitionCallbackReturn:
        """Load task + models, create topics and services: SUCCESS -> inactive, FAILURE -> unconfigured."""
        cfg = self.config
        try:
            from pathlib import Path

            import torch

            from diffskill_ros.models import load_skill_models
            from diffskill_ros.tasks import load_task
            torch.set_num_threads(cfg.threads)
            self.task = load_task(cfg.task)
            models_dir = cfg.models or Path(__file__).resolve().parents[1] / "models" / cfg.task
            self.models = load_skill_models(models_dir)
            self.executor_cfg = cfg.executor.resolve_for_run(models_dir)
        except Exception as exc:  # noqa: BLE001 - any load error fails the transition with its reason
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        e = self.executor_cfg
        self.get_logger().info(f"executor: {e.max_steps} steps per skill, the last skill {1 + e.repeat_last} time(s)"
                               f"{f', plan monitor at ratio {e.stop_ratio:g}' if e.stop_ratio else ''}")
        self.tools = {t.name: t for t in self.task.actuated_tools}
        self.slices = self.task.action_slices()
        sensor = qos_profile_sensor_data if cfg.sensor_qos == "sensor_data" else QoSProfile(depth=10)
        latched, q = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL), QoSProfile(depth=10)
        self.obs = Observations(list(self.tools))
        subs = [self.create_subscription(Image, COLOR, lambda m: self._on_obs("color", m), sensor),
                self.create_subscription(Image, DEPTH, lambda m: self._on_obs("depth", m), sensor),
                self.create_subscription(String, "plan", self.plan_callback, latched)]
        subs += [self.create_subscription(PoseStamped, f"tools/{t}/pose", lambda m, t=t: self._on_obs(t, m), sensor)
                 for t in self.tools]
        for i in range(1, cfg.max_skills + 1):
            for kind in ("color", "depth"):
                subs.append(self.create_subscription(Image, f"plan/subgoal_{i}/{kind}/image_raw",
                                                     lambda m, i=i, k=kind: self.subgoal_callback(i, k, m), latched))
        for kind, topic in GOAL.items():
            subs.append(self.create_subscription(Image, topic, lambda m, k=kind: self.goal_callback(k, m), latched))
        self.twist_pubs = {t: self.create_publisher(TwistStamped, f"tools/{t}/delta_twist_cmds", q) for t in self.tools}
        self.gap_pubs = {t: self.create_publisher(Float64, f"tools/{t}/gap_velocity_cmds", q)
                         for t, s in self.tools.items() if "gap" in s.action.names}
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", q)
        self._services = [self.create_service(Trigger, "policy/start", self.start_callback),
                         self.create_service(Trigger, "policy/stop", self.stop_callback)]
        self.step_client = self.create_client(Trigger, "sim/step")
        self.reset_client = self.create_client(Trigger, "sim/reset_tools")
        self.timer = self.create_timer(1.0 / cfg.control_rate, self.timer_callback)
        self._subs = subs
        self._set_state("idle")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        """Allow execution."""
        self.active = True
        return super().on_activate(state)

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        """Stop all tools and pause."""
        self._abort("deactivated")
        self.active = False
        return super().on_deactivate(state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        """Free the models (topics stay until shutdown)."""
        self._abort("cleanup")
        self.models = None
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        """Stop all tools."""
        if self.models is not None:
            self._abort("shutdown")
        return TransitionCallbackReturn.SUCCESS

    # ------------------------------------------------------------------ inputs
    def _on_obs(self, key: str, msg) -> None:
        self.obs.add(key, msg)
        if self.skills is None and self.start_requested:
            self._maybe_start()  # a start that waited for the first complete observation
        elif self.config.mode == "lockstep":
            self._pump()

    def plan_callback(self, msg: String) -> None:
        """A new plan: stop any execution of the previous one."""
        try:
            plan = ma.string_to_plan(msg, required=("plan_id", "stamp_ns", "tool_ids", "skills"))
        except ma.AdapterError as exc:
            self.get_logger().error(f"ignoring /plan: {exc}")
            return
        if self.plan is not None and (plan["plan_id"], plan["stamp_ns"]) == (self.plan["plan_id"], self.plan["stamp_ns"]):
            return
        if self.skills is not None:
            self._abort("plan changed")
        self.plan, self.start_requested = plan, self.config.auto_execute
        self._maybe_start()

    def subgoal_callback(self, i: int, kind: str, msg: Image) -> None:
        """A decoded subgoal image (latched)."""
        self.subgoals[(i, kind)] = _stamped_image(kind, msg)
        self._maybe_start()

    def goal_callback(self, kind: str, msg: Image) -> None:
        """A goal image (latched): the plan monitor's reference."""
        self.goal[kind] = _stamped_image(kind, msg)
        self._maybe_start()

    def start_callback(self, request, response):
        """/policy/start: execute the latest plan (as soon as its subgoal images are in)."""
        if not self.active or self.plan is None:
            response.success = False
            response.message = "not active" if not self.active else "no plan received yet"
            return response
        self.start_requested = True
        started = self._maybe_start()
        response.success = True
        response.message = (f"executing plan {self.plan['plan_id']}" if started else
                            f"plan {self.plan['plan_id']} starts once its subgoal images"
                            f"{', its goal images (the plan monitor)' if self.executor_cfg.stop_ratio > 0 else ''}"
                            f" and a complete observation are in")
        return response

    def stop_callback(self, request, response):
        """/policy/stop: stop all tools."""
        self._abort("stop requested")
        self.start_requested = False
        response.success, response.message = True, "all tools stopped"
        return response

    # ------------------------------------------------------------------ execution
    def _maybe_start(self) -> bool:
        if not (self.active and self.start_requested and self.plan is not None and self.skills is None):
            return False
        from diffskill_ros.planning import SkillExecutor, models_monitor, models_policy
        from diffskill_ros.planning.monitor import scoring_config
        H, stamp = len(self.plan["tool_ids"]), self.plan["stamp_ns"]
        got = [self.subgoals.get((i, k)) for i in range(1, H + 1) for k in ("color", "depth")]
        if any(g is None or g[0] != stamp for g in got):
            return False
        if self.obs.latest() is None:  # never act blind: wait for colour + depth + every tool pose
            return False
        monitored = self.executor_cfg.stop_ratio > 0
        goal = [self.goal.get(k) for k in ("color", "depth")]
        if monitored and any(g is None or g[0] != self.plan.get("goal_stamp_ns") for g in goal):
            return False  # the monitor needs the goal the plan was made for
        m = self.models
        goals = [m.observation(got[2 * i][1], got[2 * i + 1][1])[None] for i in range(H)]
        tool_ids = [m.tool_id(name) for name in self.plan["skills"]]
        monitor = None
        if monitored:
            try:
                scoring = scoring_config(self.plan.get("score_settings"))
            except ValueError as exc:
                self._abort(f"cannot monitor plan {self.plan['plan_id']}: {exc}", level="ERROR")
                self.start_requested = False
                return False
            monitor = models_monitor(m, *self.executor_cfg.skills_of(tool_ids, goals),
                                     m.observation(goal[0][1], goal[1][1])[None], scoring)
        self.skills = SkillExecutor(models_policy(m), tool_ids, goals, self.task.action_dim, self.executor_cfg, monitor)
        self.start_requested, self.busy_since = False, None
        self._set_state("executing")
        self._pump()
        return True

    def timer_callback(self) -> None:
        """Realtime: one command per period. Both modes: the lockstep watchdog."""
        cfg = self.config
        if self.skills is None:
            return
        if cfg.mode == "lockstep":
            if self.busy_since is not None and time.monotonic() - self.busy_since > cfg.lockstep_timeout:
                self._abort(f"no observation {cfg.lockstep_timeout:g} s after a step", level="ERROR")
            return
        if self.busy_since is not None:
            if self._pending is not None and time.monotonic() - self.busy_since > cfg.service_timeout:
                self._retry_call()
            return
        if self.obs.age() > cfg.stale_timeout:
            self._abort("stale observation", level="WARN")
            return
        self._pump()

    def _pump(self) -> None:
        """Issue commands until one has to wait (lockstep) or one per call (realtime)."""
        while self.skills is not None and self.busy_since is None:
            obs = None
            if self.skills.needs_observation:
                latest = self.obs.fresh() if self.config.mode == "lockstep" else self.obs.latest()
                if latest is None:
                    return
                obs = self.models.observation(latest["color"], latest["depth"])[None]
            cmd = self.skills.next(obs)
            self._apply(cmd)
            if self.config.mode == "realtime":
                return

    def _apply(self, cmd) -> None:
        lockstep = self.config.mode == "lockstep"
        if cmd.kind == "finished":
            ex, self.skills = self.skills, None
            if not lockstep:
                self._stop_tools()
            why = ""
            if ex.stopped_before is not None:
                log = ex.monitor_log[-1]
                why = (f"plan monitor: stopping before skill {ex.stopped_before + 1} scores {log['stop']:.3g} > "
                       f"{self.executor_cfg.stop_ratio:g} x {log['continue']:.3g} for the rest")
            self._set_state("finished", why)
            return
        name = self.models.config.action_tools[cmd.tool]
        if cmd.kind == "reset_tools":
            if not lockstep:
                self._stop_tools()
            self._call(self.reset_client)
            return
        a = cmd.action[self.slices[name]]
        if cmd.kind == "act" or not lockstep:
            try:
                self._send(name, a)
            except ma.AdapterError as exc:  # e.g. no orientation yet for a rolling tool: stop, don't crash
                self._abort(f"cannot command {name}: {exc}", level="ERROR")
                return
        if lockstep:
            self._call(self.step_client)

    def _send(self, name: str, a: np.ndarray) -> None:
        spec = self.tools[name]
        quat = self.obs.tool_quat(name)
        header = Header(stamp=self.get_clock().now().to_msg(), frame_id=self.config.world_frame)
        period = 1.0 / self.config.control_rate
        pubs = [self.twist_pubs[name]]
        pubs[0].publish(ma.action_to_twist(a, spec, period, quat, header, msg_cls=TwistStamped))
        if name in self.gap_pubs:
            gap = a[list(spec.action.names).index("gap")]
            self.gap_pubs[name].publish(Float64(data=ma.action_to_gap_velocity(gap, spec, period)))
            pubs.append(self.gap_pubs[name])
        if self.config.mode == "lockstep":  # the sim must hold the command before /sim/step arrives
            for p in pubs:
                p.wait_for_all_acked(Duration(seconds=5.0))

    def _stop_tools(self) -> None:
        """A zero twist (and gap velocity) to every tool: needs no pose, so it works before any."""
        header = Header(stamp=self.get_clock().now().to_msg(), frame_id=self.config.world_frame)
        for name in self.tools:
            self.twist_pubs[name].publish(TwistStamped(header=header))
            if name in self.gap_pubs:
                self.gap_pubs[name].publish(Float64(data=0.0))

    def _call(self, client, attempt: int = 1) -> None:
        if not client.service_is_ready() and not client.wait_for_service(timeout_sec=5.0):
            self._abort(f"service {client.srv_name} not available", level="ERROR")
            return
        self.obs.mark_all_seen()
        self.busy_since = time.monotonic()
        self._seq += 1
        future = client.call_async(Trigger.Request())
        self._pending = (self._seq, client, attempt, future)
        future.add_done_callback(lambda f, seq=self._seq: self._on_response(seq, f))

    def _retry_call(self) -> None:
        """Realtime: the reset's answer is overdue; call again, or stop once the retries are spent."""
        _, client, attempt, _ = self._pending
        cfg = self.config
        waited = (f"no answer from {self.resolve_service_name(client.srv_name)} {cfg.service_timeout:g} s "
                  f"after call {attempt}")
        if attempt > cfg.service_retries:
            self._abort(f"{waited} of {attempt}", level="ERROR")
            return
        self._forget_pending()
        self.get_logger().warn(f"{waited}; calling again ({attempt + 1} of {cfg.service_retries + 1})")
        self._call(client, attempt + 1)

    def _forget_pending(self) -> None:
        """Drop the outstanding call: its answer, if one still comes, is ignored."""
        if self._pending is not None:
            _, client, _, future = self._pending
            client.remove_pending_request(future)
            self._pending = None

    def _on_response(self, seq: int, future) -> None:
        if self._pending is None or self._pending[0] != seq:
            return  # the answer to a call given up or abandoned (timed out, stopped, new plan)
        self._pending = None
        r = future.result()
        if r is None or not r.success:
            self._abort(f"simulator call failed: {getattr(r, 'message', 'no response')}", level="ERROR")
            return
        self.busy_since = None
        if self.config.mode == "lockstep":
            self._pump()

    def _abort(self, reason: str, level: str = "OK") -> None:
        if self.models is not None and self.config.mode == "realtime":
            self._stop_tools()
        was = self.skills is not None
        self._forget_pending()
        self.skills, self.busy_since = None, None
        if was or level != "OK":
            self._set_state("stopped", reason, level)

    def _set_state(self, state: str, reason: str = "", level: str = "OK") -> None:
        self.state, self.reason = state, reason
        ex = self.skills
        values = {"state": state, "reason": reason, "plan_id": (self.plan or {}).get("plan_id", -1),
                  "skill": ex.skill if ex else -1, "policy_ms": float(np.median(ex.inference_ms)) if ex and ex.inference_ms else 0.0}
        self.get_logger().info(f"{state}{': ' + reason if reason else ''}")
        status = ma.diagnostic_status("policy_node: execution", level, state + (f": {reason}" if reason else ""),
                                      values, "diffskill_policy")
        self.diag_pub.publish(ma.diagnostic_array([status], Header(stamp=self.get_clock().now().to_msg()),
                                                  msg_cls=DiagnosticArray))


def _stamped_image(kind: str, msg: Image) -> tuple[int, np.ndarray]:
    """(stamp ns, rgb uint8 (H, W, 3) or depth float32 (H, W) m) of a colour or depth image."""
    arr = ma.depth_image_to_metres(msg) if kind == "depth" else ma.image_to_numpy(msg, "rgb8")
    return ma.time_to_nanoseconds(msg.header.stamp), arr


def _make_policy_node() -> PolicyNode:
    node = PolicyNode()
    if node.config.autostart:
        if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            node.destroy_node()
            raise RuntimeError("configure failed (see the log)")
        node.trigger_activate()
    node.get_logger().info(f"policy_node ready: {node.config.task}, {node.config.mode}")
    return node


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C; returns the exit status (2 on invalid parameters or a failed configure)."""
    from ros_tools.spin import run_node
    return run_node("policy_node", _make_policy_node, args, config_cls=PolicyNodeConfig,
                    description="Lifecycle node that executes the latest /plan with the goal-conditioned skill "
                                "policies: TwistStamped to the active tool only, tool resets between skills, "
                                "every tool stopped on /policy/stop, a stale observation or a plan change.")
