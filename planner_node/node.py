"""PlannerNode: latest observation + goal -> /plan (JSON) and latched decoded subgoal images.

Plans on ``/planner/plan`` (std_srvs/Trigger) and, with ``plan_on_goal``, whenever a new goal
arrives (once an observation at least as new as the goal is in). Subscribes only to what a real
robot has: the camera's colour and aligned depth, and the goal images (transient-local). All
planning is :func:`diffskill_ros.planning.plan_with_models`; this node only adapts messages.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, qos_profile_sensor_data
from sensor_msgs.msg import Image
from std_msgs.msg import Header, String
from std_srvs.srv import Trigger

import msgs_adapters as ma
from diffskill_ros.planning import PlannerConfig, resolve_for_run
from diffskill_ros.planning.config import bundle_auto
from msgs_adapters.params import declare_dataclass

COLOR = "camera/camera/color/image_raw"
DEPTH = "camera/camera/aligned_depth_to_color/image_raw"
GOAL_COLOR = "goal/color/image_raw"
GOAL_DEPTH = "goal/aligned_depth_to_color/image_raw"


@dataclass(frozen=True)
class PlannerNodeConfig:
    """planner_node parameters (``planner.*`` are :class:`~diffskill_ros.planning.PlannerConfig`).

    Args:
        task: task name (its num_stages is the default horizon).
        models: training run directory ('' = the bundled ``models/<task>``).
        plan_on_goal: plan when a new goal arrives.
        threads: torch CPU threads (plans depend on it).
        sensor_qos: 'sensor_data' (best effort, the contract) or 'reliable' (lockstep runs).
        camera_frame: frame id of the subgoal images.
        planner: planner settings (objective, latent_prior and last_subgoal 'auto', rerank and
            reward_scale -1: the models' ``planner.json``, else the reference's product / standard /
            decoded / 0 / 10).
    """

    task: str = "LiftSpread"
    models: str = ""
    plan_on_goal: bool = True
    threads: int = 1
    sensor_qos: str = "sensor_data"
    camera_frame: str = "camera_color_optical_frame"
    planner: PlannerConfig = field(default_factory=bundle_auto)


class PlannerNode(Node):
    """See the module docstring."""

    def __init__(self) -> None:
        super().__init__("planner_node")
        cfg = self.config = declare_dataclass(self, PlannerNodeConfig)
        import dataclasses
        from pathlib import Path

        import torch

        from diffskill_ros.models import load_skill_models
        from diffskill_ros.tasks import load_task
        torch.set_num_threads(cfg.threads)
        task = load_task(cfg.task)
        run = cfg.models or str(Path(__file__).resolve().parents[1] / "models" / cfg.task)
        self.models = load_skill_models(run)
        self.planner_cfg = dataclasses.replace(resolve_for_run(cfg.planner, run),
                                               horizon=cfg.planner.horizon or task.num_stages)
        self.images: dict[str, tuple[int, object]] = {}  # topic -> (stamp ns, array)
        self.plans, self.planned_goal = 0, None
        sensor = qos_profile_sensor_data if cfg.sensor_qos == "sensor_data" else QoSProfile(depth=10)
        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        for topic, q in ((COLOR, sensor), (DEPTH, sensor), (GOAL_COLOR, latched), (GOAL_DEPTH, latched)):
            self.create_subscription(Image, topic, lambda m, t=topic: self.image_callback(t, m), q)
        self.plan_pub = self.create_publisher(String, "plan", latched)
        H = self.planner_cfg.horizon
        self.subgoal_pubs = [(self.create_publisher(Image, f"plan/subgoal_{i}/color/image_raw", latched),
                              self.create_publisher(Image, f"plan/subgoal_{i}/depth/image_raw", latched))
                             for i in range(1, H + 1)]
        self.create_service(Trigger, "planner/plan", self.plan_callback)
        self.get_logger().info(f"planner_node ready: {cfg.task}, {self.models.config.n_tools} tools, H {H}, "
                               f"{self.planner_cfg.n_seeds} seeds x {self.planner_cfg.iterations} iterations, "
                               f"objective {self.planner_cfg.objective}, latent prior {self.planner_cfg.latent_prior}, "
                               f"rerank {self.planner_cfg.rerank}")

    def image_callback(self, topic: str, msg: Image) -> None:
        """Keep the latest image per topic; maybe plan for a new goal."""
        arr = ma.depth_image_to_metres(msg) if "depth" in topic else ma.image_to_numpy(msg, "rgb8")
        self.images[topic] = (ma.time_to_nanoseconds(msg.header.stamp), arr)
        if self.config.plan_on_goal:
            goal = self._pair(GOAL_COLOR, GOAL_DEPTH)
            obs = self._pair(COLOR, DEPTH)
            if goal and obs and goal[0] != self.planned_goal and obs[0] >= goal[0]:
                self._plan()

    def _pair(self, color: str, depth: str):
        if color in self.images and depth in self.images and self.images[color][0] == self.images[depth][0]:
            return self.images[color][0], self.images[color][1], self.images[depth][1]
        return None

    def plan_callback(self, request, response):
        """/planner/plan: plan from the latest observation and goal."""
        try:
            response.message, response.success = self._plan(), True
        except RuntimeError as exc:
            response.message, response.success = str(exc), False
        return response

    def _plan(self) -> str:
        from diffskill_ros.planning import plan_goal_images, plan_with_models
        from diffskill_ros.planning.monitor import score_settings
        obs, goal = self._pair(COLOR, DEPTH), self._pair(GOAL_COLOR, GOAL_DEPTH)
        if obs is None or goal is None:
            raise RuntimeError("no observation and goal image pair received yet")
        m = self.models
        res = plan_with_models(m, m.observation(obs[1], obs[2])[None], m.observation(goal[1], goal[2])[None],
                               self.planner_cfg)
        rgb, depth = plan_goal_images(m, res.latents, (goal[1], goal[2]), self.planner_cfg)
        self.plans += 1
        self.planned_goal = goal[0]
        stamp = self.get_clock().now().to_msg()
        header = Header(stamp=stamp, frame_id=self.config.camera_frame)
        for i, (pc, pd) in enumerate(self.subgoal_pubs):
            pc.publish(ma.numpy_to_image(rgb[i], "rgb8", header, msg_cls=Image))
            pd.publish(ma.numpy_to_image(depth[i], "32FC1", header, msg_cls=Image))
        plan = {"plan_id": self.plans, "stamp_ns": ma.time_to_nanoseconds(stamp), "obs_stamp_ns": obs[0],
                "goal_stamp_ns": goal[0], "horizon": len(res.tools), "planning_time": res.planning_time_s,
                "score_settings": score_settings(self.planner_cfg), **res.summary(m.config.action_tools)}
        self.plan_pub.publish(ma.plan_to_string(plan, msg_cls=String))
        text = (f"plan {self.plans}: {' -> '.join(plan['skills'])} score {res.score:.3f}, "
                f"{res.time_per_sequence_s:.2f} s per sequence")
        self.get_logger().info(text)
        return text


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C; returns the exit status (2 on invalid parameters or models)."""
    from ros_tools.spin import run_node
    return run_node("planner_node", PlannerNode, args, config_cls=PlannerNodeConfig,
                    description="Plans the tool sequence and latent subgoals from the camera and goal images "
                                "(on /planner/plan or a new goal) and publishes /plan and the decoded subgoal "
                                "images.")
