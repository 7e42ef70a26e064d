"""sim_node's publishers: one simulator frame -> every sensor/state topic of the contract.

QoS: sensor streams and state use the system default (reliable, keep last 10); the goal
images are transient-local (latched); ``/clock`` is reliable. Colour and depth of one render,
both CameraInfos, poses, joint states and points of one step share one stamp (sim time).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
from rclpy.qos import DurabilityPolicy, QoSProfile
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState, PointCloud2
from std_msgs.msg import Header
from diagnostic_msgs.msg import DiagnosticArray

import msgs_adapters as ma

COLOR = "camera/camera/color/image_raw"
DEPTH = "camera/camera/aligned_depth_to_color/image_raw"
COLOR_INFO = "camera/camera/color/camera_info"
DEPTH_INFO = "camera/camera/aligned_depth_to_color/camera_info"
GOAL_COLOR = "goal/color/image_raw"
GOAL_DEPTH = "goal/aligned_depth_to_color/image_raw"


class Publishers:
    """Creates the publishers on ``node`` and fills them from numpy frames.

    Args:
        node: the rclpy node.
        config: the SimNodeConfig (frames, depth encoding, point publishing).
        tools: names of the actuated tools (one pose topic each).
        joints: (joint name, tool name, 'gap' | 'spin') for /joint_states.
        K: (3, 3) camera intrinsics; width, height: image size.
    """

    def __init__(self, node: Any, config: Any, tools: list[str], joints: list[tuple[str, str, str]],
                 K: np.ndarray, width: int, height: int) -> None:
        q, latched = QoSProfile(depth=10), QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.config, self.joints, self.K, self.size = config, joints, K, (width, height)
        self.color = node.create_publisher(Image, COLOR, q)
        self.depth = node.create_publisher(Image, DEPTH, q)
        self.color_info = node.create_publisher(CameraInfo, COLOR_INFO, q)
        self.depth_info = node.create_publisher(CameraInfo, DEPTH_INFO, q)
        self.poses = {t: node.create_publisher(PoseStamped, f"tools/{t}/pose", q) for t in tools}
        self.joint_states = node.create_publisher(JointState, "joint_states", q)
        self.points = node.create_publisher(PointCloud2, "dough/points", q)
        self.goal_color = node.create_publisher(Image, GOAL_COLOR, latched)
        self.goal_depth = node.create_publisher(Image, GOAL_DEPTH, latched)
        self.clock = node.create_publisher(Clock, "/clock", q)
        self.diagnostics = node.create_publisher(DiagnosticArray, "/diagnostics", q)

    def _images(self, stamp: Time, rgb: np.ndarray, depth: np.ndarray) -> tuple[Any, Any]:
        h = Header(stamp=stamp, frame_id=self.config.camera_frame)
        if self.config.depth_encoding == "16UC1":
            d = ma.numpy_to_image(ma.metres_to_depth_image(depth), "16UC1", h, msg_cls=Image)
        else:
            d = ma.numpy_to_image(np.ascontiguousarray(depth, np.float32), "32FC1", h, msg_cls=Image)
        return ma.numpy_to_image(np.ascontiguousarray(rgb, np.uint8), "rgb8", h, msg_cls=Image), d

    def observation(self, stamp: Time, rgb: np.ndarray, depth: np.ndarray, tool_states: dict,
                    particles: np.ndarray | None) -> None:
        """Publish one step: images + infos, tool poses, joint states, points (all at ``stamp``)."""
        color, depth_msg = self._images(stamp, rgb, depth)
        info = ma.intrinsics_to_camera_info(self.K, *self.size, color.header, msg_cls=CameraInfo)
        world = Header(stamp=stamp, frame_id=self.config.world_frame)
        for name, pub in self.poses.items():
            st = tool_states[name]
            pos, quat = ma.sim_to_world_pose(st.pos, st.quat)
            pub.publish(ma.pose_to_pose_stamped(pos, quat, world, msg_cls=PoseStamped))
        if self.joints:
            js = JointState(header=world, name=[j for j, _, _ in self.joints])
            js.position = [float(getattr(tool_states[t], attr)) for _, t, attr in self.joints]
            self.joint_states.publish(js)
        if particles is not None and self.config.publish_points:
            self.points.publish(ma.points_to_pointcloud2(ma.sim_to_world_points(particles), world,
                                                         msg_cls=PointCloud2))
        self.color_info.publish(info)
        self.depth_info.publish(info)
        self.color.publish(color)
        self.depth.publish(depth_msg)

    def goal(self, stamp: Time, rgb: np.ndarray, depth: np.ndarray) -> None:
        """Publish (latch) the goal observation."""
        color, depth_msg = self._images(stamp, rgb, depth)
        self.goal_color.publish(color)
        self.goal_depth.publish(depth_msg)
