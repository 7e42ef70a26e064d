"""Pure conversions between numpy / diffskill_ros values and standard ROS 2 messages.

In the style of cv_bridge: functions named ``<from>_to_<to>``, one error type
(:class:`AdapterError`, a ``TypeError``), explicit checks of layout fields. No function needs a
running ROS graph; message classes are passed in (``msg_cls=...``) or imported lazily on first
use, so tests can use the real message classes without ``rclpy.init``. This package never imports
torch or Taichi.
"""

from msgs_adapters.errors import AdapterError
from msgs_adapters.frames import (
    R_WS,
    Q_WS,
    quat_multiply,
    quat_to_matrix,
    matrix_to_quat,
    sim_to_world_points,
    world_to_sim_points,
    sim_to_world_quat,
    world_to_sim_quat,
    sim_to_world_pose,
    world_to_sim_pose,
)
from msgs_adapters.image import (
    ENCODINGS,
    image_to_numpy,
    numpy_to_image,
    depth_image_to_metres,
    metres_to_depth_image,
)
from msgs_adapters.camera import intrinsics_to_camera_info, camera_info_to_intrinsics
from msgs_adapters.pointcloud import points_to_pointcloud2, pointcloud2_to_points
from msgs_adapters.twist import (
    twist_to_action,
    action_to_twist,
    gap_velocity_to_action,
    action_to_gap_velocity,
    rolling_axes,
)
from msgs_adapters.pose import pose_to_pose_stamped, pose_stamped_to_pose
from msgs_adapters.plan import plan_to_string, string_to_plan
from msgs_adapters.stamps import seconds_to_time, time_to_seconds, nanoseconds_to_time, time_to_nanoseconds
from msgs_adapters.diagnostics import diagnostic_status, diagnostic_array

__all__ = [
    "AdapterError", "R_WS", "Q_WS", "quat_multiply", "quat_to_matrix", "matrix_to_quat",
    "sim_to_world_points", "world_to_sim_points", "sim_to_world_quat", "world_to_sim_quat",
    "sim_to_world_pose", "world_to_sim_pose",
    "ENCODINGS", "image_to_numpy", "numpy_to_image", "depth_image_to_metres", "metres_to_depth_image",
    "intrinsics_to_camera_info", "camera_info_to_intrinsics",
    "points_to_pointcloud2", "pointcloud2_to_points",
    "twist_to_action", "action_to_twist", "gap_velocity_to_action", "action_to_gap_velocity",
    "rolling_axes", "pose_to_pose_stamped", "pose_stamped_to_pose", "plan_to_string", "string_to_plan",
    "seconds_to_time", "time_to_seconds", "nanoseconds_to_time", "time_to_nanoseconds",
    "diagnostic_status", "diagnostic_array",
]
