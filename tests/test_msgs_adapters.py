"""Round trips numpy <-> message through msgs_adapters with the real message classes, no graph."""

from __future__ import annotations

import dataclasses
import math
import sys

import numpy as np
import pytest

sensor_msgs = pytest.importorskip("sensor_msgs.msg", reason="needs the 'ros' extra (message wheels)")
from geometry_msgs.msg import PoseStamped, TwistStamped  # noqa: E402
from std_msgs.msg import Header, String  # noqa: E402

import msgs_adapters as ma  # noqa: E402
from diffskill_ros.config import ActionSpec, ToolSpec  # noqa: E402
from diffskill_ros.tasks import load_task  # noqa: E402

Image, CameraInfo, PointCloud2, PointField = (sensor_msgs.Image, sensor_msgs.CameraInfo,
                                              sensor_msgs.PointCloud2, sensor_msgs.PointField)
RNG = np.random.default_rng(0)


def _array(encoding: str, shape: tuple[int, int]) -> np.ndarray:
    dtype, ch = ma.ENCODINGS[encoding]
    full = shape + ((ch,) if ch > 1 else ())
    if dtype == np.float32:
        a = RNG.uniform(0.1, 3.0, full).astype(np.float32)
        a.flat[0] = np.nan
        return a
    return RNG.integers(0, np.iinfo(dtype).max, full, endpoint=True).astype(dtype)


@pytest.mark.parametrize("encoding", sorted(ma.ENCODINGS))
@pytest.mark.parametrize("shape", [(1, 1), (5, 7), (64, 64)])
def test_image_round_trip(encoding, shape):
    arr = _array(encoding, shape)
    header = Header(frame_id="camera_color_optical_frame")
    header.stamp.sec = 3
    msg = ma.numpy_to_image(arr, encoding, header, msg_cls=Image)
    assert isinstance(msg, Image) and msg.encoding == encoding
    assert (msg.height, msg.width) == shape and msg.step == msg.width * arr.itemsize * (arr.size // (shape[0] * shape[1]))
    assert msg.header.frame_id == "camera_color_optical_frame" and msg.header.stamp.sec == 3
    back = ma.image_to_numpy(msg)
    assert back.dtype == arr.dtype and back.shape == arr.shape
    np.testing.assert_array_equal(back, arr)  # NaNs compare equal here
    back[...] = 0  # a writable copy, not a view of the message
    assert ma.image_to_numpy(msg).tobytes() == arr.tobytes()


def test_image_lazy_class_and_mono_channel_axis():
    msg = ma.numpy_to_image(np.zeros((2, 3, 1), np.uint8), "mono8")
    assert isinstance(msg, Image) and ma.image_to_numpy(msg).shape == (2, 3)


@pytest.mark.parametrize("encoding", ["rgb8", "32FC1", "16UC1"])
def test_image_honours_step_padding(encoding):
    arr = _array(encoding, (4, 5))
    packed = ma.numpy_to_image(arr, encoding)
    pad = 6
    rows = np.frombuffer(bytes(packed.data), np.uint8).reshape(4, packed.step)
    padded = np.hstack([rows, np.full((4, pad), 0xAB, np.uint8)])
    msg = Image(height=4, width=5, encoding=encoding, is_bigendian=packed.is_bigendian,
                step=packed.step + pad, data=padded.tobytes())
    np.testing.assert_array_equal(ma.image_to_numpy(msg), arr)


@pytest.mark.parametrize("encoding,dtype", [("32FC1", ">f4"), ("16UC1", ">u2")])
def test_image_honours_big_endian(encoding, dtype):
    arr = _array(encoding, (3, 4))
    msg = Image(height=3, width=4, encoding=encoding, is_bigendian=1, step=4 * np.dtype(dtype).itemsize,
                data=arr.astype(dtype).tobytes())
    out = ma.image_to_numpy(msg)
    assert out.dtype.isnative
    np.testing.assert_array_equal(out, arr)


def test_image_errors_are_clear_type_errors():
    assert issubclass(ma.AdapterError, TypeError)
    with pytest.raises(ma.AdapterError, match="needs dtype float32"):
        ma.numpy_to_image(np.zeros((2, 2), np.float64), "32FC1")
    with pytest.raises(ma.AdapterError, match="needs shape"):
        ma.numpy_to_image(np.zeros((2, 2), np.uint8), "rgb8")
    with pytest.raises(ma.AdapterError, match="unsupported encoding"):
        ma.numpy_to_image(np.zeros((2, 2), np.uint8), "yuv422")
    with pytest.raises(ma.AdapterError, match="step"):
        ma.image_to_numpy(Image(height=2, width=2, encoding="rgb8", step=5, data=bytes(12)))
    with pytest.raises(ma.AdapterError, match="data has 11 bytes"):
        ma.image_to_numpy(Image(height=2, width=2, encoding="rgb8", step=6, data=bytes(11)))
    with pytest.raises(ma.AdapterError, match="unsupported encoding"):
        ma.image_to_numpy(Image(height=1, width=1, encoding="", step=1, data=bytes(1)))
    with pytest.raises(ma.AdapterError, match="cannot convert"):
        ma.image_to_numpy(ma.numpy_to_image(np.zeros((1, 1), np.uint8), "mono8"), "32FC1")


def test_colour_and_depth_conversions():
    rgb = _array("rgb8", (3, 3))
    msg = ma.numpy_to_image(rgb, "rgb8")
    np.testing.assert_array_equal(ma.image_to_numpy(msg, "bgr8"), rgb[:, :, ::-1])
    assert ma.image_to_numpy(msg, "mono8").shape == (3, 3)
    m = np.array([[0.0, 0.2504, np.nan], [np.inf, -1.0, 70.0]], np.float32)
    mm = ma.metres_to_depth_image(m)
    np.testing.assert_array_equal(mm, [[0, 250, 0], [0, 0, 65535]])
    back = ma.depth_image_to_metres(ma.numpy_to_image(mm, "16UC1"))
    assert back.dtype == np.float32 and np.isnan(back[0, 0]) and back[0, 1] == pytest.approx(0.25)
    with pytest.raises(ma.AdapterError, match="depth image"):
        ma.depth_image_to_metres(msg)


def test_camera_info_round_trip():
    K = np.array([[55.4, 0.0, 31.5], [0.0, 55.4, 31.5], [0.0, 0.0, 1.0]])
    info = ma.intrinsics_to_camera_info(K, 64, 48, Header(frame_id="cam"), msg_cls=CameraInfo)
    assert info.distortion_model == "plumb_bob" and list(info.d) == [0.0] * 5
    assert info.header.frame_id == "cam" and (info.width, info.height) == (64, 48)
    np.testing.assert_array_equal(np.reshape(info.p, (3, 4))[:, :3], K)
    K2, w, h = ma.camera_info_to_intrinsics(info)
    np.testing.assert_array_equal(K2, K)
    assert (w, h) == (64, 48)
    with pytest.raises(ma.AdapterError):
        ma.camera_info_to_intrinsics(CameraInfo())
    with pytest.raises(ma.AdapterError):
        ma.intrinsics_to_camera_info(np.eye(2), 1, 1)


def test_pointcloud_round_trip_and_layouts():
    pts = RNG.normal(size=(100, 3)).astype(np.float32)
    msg = ma.points_to_pointcloud2(pts, Header(frame_id="world"))
    assert msg.point_step == 12 and msg.row_step == 1200 and msg.is_dense and msg.width == 100
    np.testing.assert_array_equal(ma.pointcloud2_to_points(msg), pts)
    assert ma.pointcloud2_to_points(ma.points_to_pointcloud2(np.zeros((0, 3)))).shape == (0, 3)
    # Padded points (16 bytes, like PCL's xyz + pad), big endian, organised 2 x 50.
    rec = np.zeros(100, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("pad", ">f4")])
    rec["x"], rec["y"], rec["z"] = pts.T
    fields = [PointField(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
    other = PointCloud2(height=2, width=50, fields=fields, is_bigendian=True, point_step=16,
                        row_step=800, data=rec.tobytes())
    np.testing.assert_array_equal(ma.pointcloud2_to_points(other), pts)
    with pytest.raises(ma.AdapterError, match="no field"):
        ma.pointcloud2_to_points(msg, fields=("x", "rgb"))
    with pytest.raises(ma.AdapterError):
        ma.points_to_pointcloud2(np.zeros((3, 2)))


def test_frames_and_pose_round_trip():
    np.testing.assert_allclose(ma.sim_to_world_points([0.0, 1.0, 0.0]), [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(ma.quat_to_matrix(ma.Q_WS), ma.R_WS, atol=1e-12)
    q = RNG.normal(size=4)
    q /= np.linalg.norm(q)
    qw = ma.sim_to_world_quat(q)
    np.testing.assert_allclose(ma.quat_to_matrix(qw), ma.R_WS @ ma.quat_to_matrix(q), atol=1e-12)
    np.testing.assert_allclose(ma.world_to_sim_quat(qw), q, atol=1e-12)
    np.testing.assert_allclose(ma.quat_to_matrix(ma.matrix_to_quat(ma.quat_to_matrix(q))),
                               ma.quat_to_matrix(q), atol=1e-12)
    p = RNG.normal(size=3)
    np.testing.assert_allclose(ma.world_to_sim_points(ma.sim_to_world_points(p)), p)
    msg = ma.pose_to_pose_stamped(p, qw, Header(frame_id="world"), msg_cls=PoseStamped)
    assert msg.pose.orientation.w == pytest.approx(qw[0])
    p2, q2 = ma.pose_stamped_to_pose(msg)
    np.testing.assert_allclose(p2, p)
    np.testing.assert_allclose(q2, qw)
    with pytest.raises(ma.AdapterError):
        ma.pose_to_pose_stamped([0, 0, math.nan], [1, 0, 0, 0])


LIFT = load_task("LiftSpread")
GRIPPER = ToolSpec(name="gripper", shape="gripper", size=(0.02, 0.06, 0.02), motion="gripper",
                   action=ActionSpec(names=("x", "y", "z", "rx", "ry", "rz", "gap"),
                                     scale=(0.01, 0.01, 0.01, 0.05, 0.05, 0.05, 0.004)))


def _twist(v, w, frame="world") -> TwistStamped:
    t = TwistStamped()
    t.header.frame_id = frame
    t.twist.linear.x, t.twist.linear.y, t.twist.linear.z = map(float, v)
    t.twist.angular.x, t.twist.angular.y, t.twist.angular.z = map(float, w)
    return t


def test_rigid_twist_maps_world_z_to_sim_y_and_clips():
    spatula = LIFT.tool("spatula")  # x, y, z, rx, ry, rz; scales 0.01, 0.01, 0, 0, 0, 0.05
    a = ma.twist_to_action(_twist([0.0, 0.0, 0.1], [0, 0, 0]), spatula, 0.05)
    np.testing.assert_allclose(a, [0, 0.5, 0, 0, 0, 0], atol=1e-12)
    a = ma.twist_to_action(_twist([0.0, -0.1, 0.0], [0, 0, 0]), spatula, 0.05)  # world -y = sim +z, scale 0
    np.testing.assert_allclose(a, 0.0, atol=1e-12)
    big = _twist([10.0, 0, 0], [0, 0, 0])
    assert ma.twist_to_action(big, spatula, 0.05)[0] == 1.0
    assert ma.twist_to_action(big, spatula, 0.05, clip=False)[0] == pytest.approx(50.0)
    with pytest.raises(ma.AdapterError, match="non-finite"):
        ma.twist_to_action(_twist([math.nan, 0, 0], [0, 0, 0]), spatula, 0.05)
    with pytest.raises(ma.AdapterError, match="no commands"):
        ma.twist_to_action(big, LIFT.tool("board"), 0.05)


@pytest.mark.parametrize("tool_name", ["spatula", "rolling_pin", "gripper"])
def test_action_twist_round_trip(tool_name):
    tool = GRIPPER if tool_name == "gripper" else LIFT.tool(tool_name)
    q = np.array([math.cos(0.3), 0.0, math.sin(0.3), 0.0])  # yawed about sim y
    action = RNG.uniform(-1, 1, tool.action.dim) * (np.asarray(tool.action.scale) != 0)
    if "gap" in tool.action.names:
        action[tool.action.names.index("gap")] = 0.0
    msg = ma.action_to_twist(action, tool, 0.05, q, Header(frame_id="world"))
    assert isinstance(msg, TwistStamped) and msg.header.frame_id == "world"
    np.testing.assert_allclose(ma.twist_to_action(msg, tool, 0.05, q), action, atol=1e-12)


def test_rolling_pin_pure_rolling_has_no_slide():
    pin = LIFT.tool("rolling_pin")  # spin, yaw, dy, slide; radius 0.03
    q = np.array([1.0, 0.0, 0.0, 0.0])
    axis, d = ma.rolling_axes(q)
    omega = 2.0  # rad/s about the pin axis
    v_world = ma.sim_to_world_points(omega * 0.03 * d)
    w_world = ma.sim_to_world_points(omega * axis)
    a = ma.twist_to_action(_twist(v_world, w_world), pin, 0.05, q)
    np.testing.assert_allclose(a, [omega * 0.05 / 0.7, 0, 0, 0], atol=1e-12)
    a = ma.twist_to_action(_twist([0, 0, 0.05], [0, 0, 0.05]), pin, 0.05, q)  # up, and turning about world z
    np.testing.assert_allclose(a, [0, -0.5, 0.5, 0], atol=1e-12)  # positive sim yaw turns about -up
    with pytest.raises(ma.AdapterError, match="orientation"):
        ma.twist_to_action(_twist([0, 0, 0], [0, 0, 0]), pin, 0.05)


def test_gripper_gap_sign_and_local_frame():
    assert ma.gap_velocity_to_action(0.04, GRIPPER, 0.05) == pytest.approx(-0.5)  # opening -> negative
    assert ma.gap_velocity_to_action(-1.0, GRIPPER, 0.05) == 1.0
    assert ma.action_to_gap_velocity(-0.5, GRIPPER, 0.05) == pytest.approx(0.04)
    with pytest.raises(ma.AdapterError):
        ma.gap_velocity_to_action(math.inf, GRIPPER, 0.05)
    with pytest.raises(ma.AdapterError, match="no 'gap'"):
        ma.gap_velocity_to_action(0.0, LIFT.tool("spatula"), 0.05)
    q90 = np.array([math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0])  # local x = sim -z = world +y
    a = ma.twist_to_action(_twist([0, 0.1, 0], [0, 1.0, 0]), GRIPPER, 0.05, q90)
    np.testing.assert_allclose(a[:3], [0, 0, -0.5], atol=1e-12)  # translation in sim axes
    np.testing.assert_allclose(a[3:6], [1.0, 0, 0], atol=1e-12)  # rotation in local axes


def test_plan_round_trip():
    plan = {"plan_id": 7, "skills": ["spatula", "rolling_pin"], "feasibility": np.array([0.9, 0.8]),
            "predicted_reward": np.float32(0.5), "planning_time": 1.25}
    msg = ma.plan_to_string(plan, msg_cls=String, required=("plan_id", "skills"))
    assert isinstance(msg, String)
    back = ma.string_to_plan(msg, required=("skills",))
    assert back["skills"] == ["spatula", "rolling_pin"] and back["feasibility"] == [0.9, 0.8]
    assert back["predicted_reward"] == 0.5
    with pytest.raises(ma.AdapterError, match="JSON"):
        ma.plan_to_string({"x": float("nan")})
    with pytest.raises(ma.AdapterError, match="lacks"):
        ma.plan_to_string({}, required=("skills",))
    with pytest.raises(ma.AdapterError, match="valid JSON"):
        ma.string_to_plan(String(data="{oops"))
    with pytest.raises(ma.AdapterError, match="object"):
        ma.string_to_plan(String(data="[1]"))


def test_stamps_and_diagnostics():
    t = ma.seconds_to_time(1.25)
    assert (t.sec, t.nanosec) == (1, 250_000_000) and ma.time_to_nanoseconds(t) == 1_250_000_000
    assert ma.time_to_seconds(ma.nanoseconds_to_time(5)) == pytest.approx(5e-9)
    st = ma.diagnostic_status("sim_node: commands", "WARN", "rejected", {"rejected": 3, "rate": 19.5})
    assert st.level == b"\x01" and [(kv.key, kv.value) for kv in st.values] == [("rejected", "3"), ("rate", "19.5")]
    arr = ma.diagnostic_array([st])
    assert len(arr.status) == 1


def test_no_ros_graph_needed():
    assert "rclpy" not in sys.modules or not __import__("rclpy").ok()


def _rotvec(q: np.ndarray) -> np.ndarray:
    q = q if q[0] >= 0 else -q
    angle = 2.0 * math.atan2(np.linalg.norm(q[1:]), q[0])
    n = np.linalg.norm(q[1:])
    return np.zeros(3) if n < 1e-15 else q[1:] / n * angle


@pytest.mark.parametrize("tool_name,action", [
    ("spatula", [0.3, -0.5, 0.0, 0.0, 0.0, 0.7]),
    ("rolling_pin", [0.4, 0.0, -0.3, 0.2]),      # spin + dy + slide
    ("rolling_pin", [0.0, 0.6, 0.5, -0.4]),      # yaw + dy + slide
    ("gripper", [0.2, -0.1, 0.3, 0.4, -0.2, 0.3, 0.0]),
])
def test_twist_matches_simulator_kinematics(tool_name, action):
    """The twist that the simulator's own kinematics produce for an action maps back to it."""
    torch = pytest.importorskip("torch")
    kin = pytest.importorskip("diffskill_ros.sim.kinematics")
    tool = GRIPPER if tool_name == "gripper" else LIFT.tool(tool_name)
    period = 0.05
    q0 = np.array([math.cos(0.2), 0.0, math.sin(0.2), 0.0])
    p0 = np.array([0.45, 0.3, 0.5])
    t = lambda x: torch.tensor(x, dtype=torch.float64)
    pos, quat, _ = kin.tool_substep_poses(tool, t(p0), t(q0), t([0.05]), t(action), 4)
    p1, q1 = pos[-1].numpy(), quat[-1].numpy()
    v_sim = (p1 - p0) / period
    dq = ma.quat_multiply(q1, q0 * np.array([1.0, -1.0, -1.0, -1.0]))
    w_sim = _rotvec(dq) / period
    msg = _twist(ma.sim_to_world_points(v_sim), ma.sim_to_world_points(w_sim))
    np.testing.assert_allclose(ma.twist_to_action(msg, tool, period, q0), action, atol=1e-9)


@dataclasses.dataclass(frozen=True)
class _Inner:
    """Inner settings.

    Args:
        lr: step size, a
            long description on two lines.
        steps: how many.
    """

    lr: float = 0.5
    steps: int = 3


@dataclasses.dataclass(frozen=True)
class _Outer:
    """Outer settings.

    Args:
        name: what it is called.
        inner: nested settings.
    """

    name: str = "x"
    undocumented: bool = True
    inner: _Inner = dataclasses.field(default_factory=_Inner)


def test_field_docs_and_parameters_help_cover_nested_fields():
    from msgs_adapters.params import dataclass_to_parameters, field_docs, parameters_help

    docs = field_docs(_Outer)
    assert docs == {"name": "what it is called.", "undocumented": "",
                    "inner.lr": "step size, a long description on two lines.", "inner.steps": "how many."}
    text = parameters_help(_Outer)
    for name, value in dataclass_to_parameters(_Outer).items():
        assert f"  {name} (default {value!r})" in text
    assert "long description on two lines." in text
