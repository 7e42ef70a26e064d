"""SimNode: serves DoughEnv on the topics and services of the contract (shared/ros_interfaces.md A)."""

from __future__ import annotations

import collections
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistStamped
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64, Header
from std_srvs.srv import Trigger

import msgs_adapters as ma
from diffskill_ros.tasks import load_task
from sim_node import params
from sim_node.commands import CommandBuffer
from sim_node.publish import Publishers

START_NS = 1_000_000_000  # sim time starts at 1 s: ROS sim-time clocks read 0 as "no time yet"


class SimNode(Node):
    """The simulator as a ROS 2 node (realtime or lockstep); see the package docstring."""

    def __init__(self) -> None:
        super().__init__("sim_node")
        cfg = self.config = params.declare(self)
        # The simulator (torch + Taichi) is imported only after the parameters validated, so a
        # bad parameter fails in a second.
        from diffskill_ros.sim.backend import init_taichi
        from diffskill_ros.sim.env import DoughEnv, SimulationDiverged
        from diffskill_ros.tasks.generators import make_configuration
        self._diverged, self._make_configuration = SimulationDiverged, make_configuration
        from diffskill_ros.tasks import merge_overrides
        self.task = load_task(cfg.task, merge_overrides(cfg.overrides(),
                                               {"camera": {"width": cfg.image_width, "height": cfg.image_height}}))
        init_taichi()
        self.env = DoughEnv(self.task, cfg.profile)
        tools = [t.name for t in self.task.actuated_tools]
        self.commands = CommandBuffer(self.task, cfg.period, cfg.command_timeout, cfg.max_command_ratio,
                                      cfg.world_frame, lambda name: self.env.tool_states()[name].quat)
        joints = [(f"{t.name}_{a}", t.name, a) for t in self.task.actuated_tools
                  for a, m in (("gap", "gripper"), ("spin", "rolling")) if t.motion == m]
        cam = self.env.camera
        self.out = Publishers(self, cfg, tools, joints, cam.K, cfg.image_width, cfg.image_height)
        self.sim_ns, self.period_ns = START_NS, round(1e9 / cfg.control_rate)
        self.steps, self.divergences, self.overruns = 0, 0, 0
        self._step_walls: collections.deque = collections.deque(maxlen=200)
        self._reported = (0, 0)  # (rejections, divergences) at the last diagnostics
        self.get_logger().info(f"compiling {cfg.task}/{cfg.profile} (first start takes a while)")
        self._reset_episode(warm_up=True)
        q = QoSProfile(depth=100)  # reliable; deep enough that a burst of bad commands is all counted
        for t in tools:
            self.create_subscription(TwistStamped, f"tools/{t}/delta_twist_cmds",
                                     lambda msg, t=t: self.twist_callback(t, msg), q)
        for t in self.commands.grippers:
            self.create_subscription(Float64, f"tools/{t}/gap_velocity_cmds",
                                     lambda msg, t=t: self.gap_callback(t, msg), q)
        self.create_service(Trigger, "sim/reset", self.reset_callback)
        self.create_service(Trigger, "sim/reset_tools", self.reset_tools_callback)
        self.create_service(Trigger, "sim/step", self.step_callback)
        if cfg.mode == "realtime":
            self.create_timer(cfg.period, self.timer_callback)
        self.create_timer(cfg.diagnostics_period, self.diagnostics_callback)
        self.add_post_set_parameters_callback(self._on_params_set)
        self.get_logger().info(f"sim_node ready: {cfg.task}/{cfg.profile} {cfg.split}[{cfg.config_index}] "
                               f"seed {cfg.seed}, {cfg.mode} at {cfg.control_rate:g} Hz, {len(tools)} tools")

    # ------------------------------------------------------------------ episode and stepping

    def _stamp(self):
        return ma.nanoseconds_to_time(self.sim_ns)

    def _reset_episode(self, warm_up: bool = False) -> str:
        cfg = self.config
        conf = self._make_configuration(self.task, cfg.split, cfg.config_index, cfg.seed, profile=cfg.profile)
        self.env.reset(conf)
        if warm_up:  # compile the step and render kernels before anything is published
            try:
                self.env.step(np.zeros(self.env.action_dim))
            except self._diverged as exc:  # compiled all the same; every step will reset the episode
                self.get_logger().warn(f"this configuration diverges at rest: {exc}")
            self.env.render()
            self.env.reset(conf)
        self.commands.clear()
        self.out.goal(self._stamp(), *self.env.goal_images())
        self._publish()
        return f"episode {cfg.task} {cfg.split}[{cfg.config_index}] seed {cfg.seed}: {conf.stage}"

    def _publish(self) -> None:
        self.out.clock.publish(Clock(clock=self._stamp()))
        rgb, depth = self.env.render()
        tools, x = self.env.tool_states(), self.env.particles()
        if not (np.isfinite(x).all() and all(np.isfinite(s.pos).all() and np.isfinite(s.quat).all()
                                              for s in tools.values())):
            raise self._diverged(f"non-finite state after step {self.env.step_count}")
        self.out.observation(self._stamp(), rgb, depth, tools, x)

    def _advance(self) -> bool:
        """One action step from the current commands, then publish; False after a divergence reset."""
        action = self.commands.action(time.monotonic() if self.config.mode == "realtime" else None)
        try:
            self.env.step(action)
            self.sim_ns += self.period_ns
            self.steps += 1
            self._publish()
        except self._diverged as exc:
            self.divergences += 1
            self.get_logger().error(f"{exc}; resetting the episode")
            self._reset_episode()
            return False
        now = time.monotonic()
        if self._step_walls and now - self._step_walls[-1] > 1.5 * self.config.period and self.config.mode == "realtime":
            self.overruns += 1
        self._step_walls.append(now)
        return True

    # ------------------------------------------------------------------ callbacks

    def timer_callback(self) -> None:
        """Realtime mode: one step per control period."""
        self._advance()

    def twist_callback(self, tool: str, msg: TwistStamped) -> None:
        """A tool's velocity command (world frame, m/s and rad/s)."""
        self._take(self.commands.on_twist(tool, msg, time.monotonic()))

    def gap_callback(self, tool: str, msg: Float64) -> None:
        """A gripper's finger-gap velocity (m/s, positive opens)."""
        self._take(self.commands.on_gap(tool, msg.data, time.monotonic()))

    def _take(self, rejection: str | None) -> None:
        if rejection is not None:
            self.get_logger().warning(rejection, throttle_duration_sec=1.0)
        elif self.config.mode == "lockstep" and self.commands.complete():
            self._advance()

    def step_callback(self, request, response):
        """/sim/step: one action step (lockstep mode only)."""
        if self.config.mode != "lockstep":
            response.success, response.message = False, "sim_node is in realtime mode; /sim/step needs mode lockstep"
        else:
            response.success = self._advance()
            response.message = f"step {self.env.step_count}" if response.success else "diverged; episode reset"
        return response

    def reset_callback(self, request, response):
        """/sim/reset: new episode from the current split, config_index and seed parameters."""
        try:
            response.message, response.success = self._reset_episode(), True
        except (ValueError, RuntimeError) as exc:
            response.message, response.success = f"reset failed: {exc}", False
        return response

    def reset_tools_callback(self, request, response):
        """/sim/reset_tools: every tool back to its start pose."""
        self.env.reset_tools()
        self.commands.clear()
        self._publish()
        response.success, response.message = True, "tools reset"
        return response

    def _on_params_set(self, _params) -> None:
        self.config = params.from_node(self)
        c = self.commands
        c.timeout, c.max_ratio, c.world_frame = self.config.command_timeout, self.config.max_command_ratio, self.config.world_frame

    def diagnostics_callback(self) -> None:
        """Publish /diagnostics: rates, resets, accepted and rejected commands."""
        walls = list(self._step_walls)
        rate = (len(walls) - 1) / (walls[-1] - walls[0]) if len(walls) > 2 and walls[-1] > walls[0] else 0.0
        if walls and time.monotonic() - walls[-1] > 2.0:
            rate = 0.0
        rejected = sum(self.commands.rejected.values())
        new_rej, new_div = rejected - self._reported[0], self.divergences - self._reported[1]
        self._reported = (rejected, self.divergences)
        cfg = self.config
        low = cfg.mode == "realtime" and rate < 0.9 * cfg.control_rate
        sim = ma.diagnostic_status(
            "sim_node: simulation", "ERROR" if new_div else ("WARN" if low else "OK"),
            "diverged; episode reset" if new_div else ("below control rate" if low else "running"),
            {"mode": cfg.mode, "steps": self.steps, "episode_step": self.env.step_count,
             "achieved_rate": float(rate), "target_rate": float(cfg.control_rate), "overruns": self.overruns,
             "divergence_resets": self.divergences, "particles": self.env.n_particles,
             "configuration": f"{cfg.split}[{cfg.config_index}] seed {cfg.seed}"}, "diffskill_sim")
        values = {f"accepted_{k}": v for k, v in sorted(self.commands.accepted.items())}
        values.update({f"rejected_{k}": v for k, v in sorted(self.commands.rejected.items())})
        values.update(rejected_total=rejected, stale_stops=self.commands.stale_stops)
        cmd = ma.diagnostic_status("sim_node: commands", "WARN" if new_rej else "OK",
                                   f"{new_rej} commands rejected" if new_rej else "ok", values, "diffskill_sim")
        stamp = Header(stamp=self._stamp())
        self.out.diagnostics.publish(ma.diagnostic_array([sim, cmd], stamp, msg_cls=DiagnosticArray))


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C; returns the exit status (2 on invalid parameters)."""
    from ros_tools.spin import run_node
    from sim_node.params import SimNodeConfig
    return run_node("sim_node", SimNode, args, errors=(ValueError,), config_cls=SimNodeConfig,
                    description="The dough simulator as a ROS 2 node: publishes RGB-D images with camera_info, "
                                "tool poses, joint states and the goal images; moves the tools on TwistStamped "
                                "commands (realtime) or one step per /sim/step (lockstep).")
