"""sim_node parameters: one ROS parameter per field of :class:`SimNodeConfig`, declared and validated.

The dataclass holds the defaults and the checks; the node declares each field with a
descriptor (description, read-only flag, range), builds the config from the values given by
``--ros-args -p`` / ``--params-file``, and re-validates every runtime change in an on-set
callback (rejected changes return ``SetParametersResult(successful=False)`` with the reason).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from diffskill_ros.config import PROFILES
from diffskill_ros.tasks import TASK_NAMES
from msgs_adapters.params import field_docs

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class SimNodeConfig:
    """Everything sim_node can be told.

    Args:
        task: task name (one of ``diffskill_ros.tasks.TASK_NAMES``).
        profile: simulator resolution profile ('cpu', 'paper', 'tiny').
        split: configuration split for /sim/reset ('train', 'val', 'test').
        config_index: configuration index within the split.
        seed: generator seed of the configuration.
        mode: 'realtime' (one action step per control period, on a wall-clock timer) or
            'lockstep' (one step per /sim/step call or per complete set of tool commands).
        control_rate: action steps per second in realtime mode, Hz (the control period 1/rate
            is also the /clock advance per step in both modes).
        image_width: image width, pixels.
        image_height: image height, pixels.
        depth_encoding: '32FC1' (metres, NaN = no return) or '16UC1' (millimetres, 0 = none).
        world_frame: frame id of poses, points and accepted twists.
        camera_frame: optical frame id of images and CameraInfo.
        command_timeout: a tool whose last command is older than this stops (realtime), s.
        max_command_ratio: commands asking for more than this many times a tool's per-step
            scale are rejected as bogus (smaller excess is clipped to [-1, 1]).
        publish_points: publish ``dough/points`` every step.
        diagnostics_period: seconds between /diagnostics messages (wall time).
        task_overrides: YAML/JSON mapping overlaid on the task's config ('' = the task as
            shipped); on the command line quote it as a string, since ``-p`` parses YAML:
            ``-p 'task_overrides:="{physics: {material: {yield_stress: 400.0}}}"'``.
    """

    task: str = "LiftSpread"
    profile: str = "cpu"
    split: str = "train"
    config_index: int = 0
    seed: int = 0
    mode: str = "realtime"
    control_rate: float = 20.0
    image_width: int = 64
    image_height: int = 64
    depth_encoding: str = "32FC1"
    world_frame: str = "world"
    camera_frame: str = "camera_color_optical_frame"
    command_timeout: float = 0.1
    max_command_ratio: float = 10.0
    publish_points: bool = True
    diagnostics_period: float = 1.0
    task_overrides: str = ""

    def __post_init__(self) -> None:
        checks = [
            (self.task in TASK_NAMES, f"task must be one of {list(TASK_NAMES)}, got {self.task!r}"),
            (self.profile in PROFILES, f"profile must be one of {sorted(PROFILES)}, got {self.profile!r}"),
            (self.split in SPLITS, f"split must be one of {list(SPLITS)}, got {self.split!r}"),
            (self.config_index >= 0, f"config_index must be >= 0, got {self.config_index}"),
            (self.mode in ("realtime", "lockstep"), f"mode must be 'realtime' or 'lockstep', got {self.mode!r}"),
            (0.1 <= self.control_rate <= 1000.0, f"control_rate must be in [0.1, 1000] Hz, got {self.control_rate}"),
            (8 <= self.image_width <= 2048 and 8 <= self.image_height <= 2048,
             f"image size must be in [8, 2048], got {self.image_width}x{self.image_height}"),
            (self.depth_encoding in ("32FC1", "16UC1"), f"depth_encoding must be 32FC1 or 16UC1, got {self.depth_encoding!r}"),
            (bool(self.world_frame) and bool(self.camera_frame), "frame ids must not be empty"),
            (0.0 < self.command_timeout <= 60.0, f"command_timeout must be in (0, 60] s, got {self.command_timeout}"),
            (self.max_command_ratio >= 1.0, f"max_command_ratio must be >= 1, got {self.max_command_ratio}"),
            (0.05 <= self.diagnostics_period <= 60.0, f"diagnostics_period must be in [0.05, 60] s"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        self.overrides()  # a bad mapping fails here, before the simulator is built

    def overrides(self) -> dict:
        """``task_overrides`` parsed and checked against the task config.

        Raises:
            ValueError: not a YAML mapping, or the overlaid task config is invalid.
        """
        if not self.task_overrides.strip():
            return {}
        import yaml

        from diffskill_ros.tasks import load_task
        try:
            data = yaml.safe_load(self.task_overrides)
        except yaml.YAMLError as exc:
            raise ValueError(f"task_overrides is not YAML: {exc}") from exc
        if not isinstance(data, dict):
            raise ValueError(f"task_overrides must be a mapping, got {self.task_overrides!r}")
        try:
            load_task(self.task, data)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"task_overrides do not give a valid {self.task} config: {exc}") from exc
        return data

    @property
    def period(self) -> float:
        """Control period, seconds."""
        return 1.0 / self.control_rate


#: Fields fixed at start-up (they shape the simulator, the publishers or the timer).
READ_ONLY = ("task", "profile", "mode", "control_rate", "image_width", "image_height", "task_overrides")


def declare(node) -> SimNodeConfig:
    """Declare every field as a parameter on ``node`` and return the validated config.

    Raises:
        ValueError: a value given on the command line or in a params file is invalid.
    """
    from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult

    docs = field_docs(SimNodeConfig)
    for f in dataclasses.fields(SimNodeConfig):
        # Dynamically typed, so a wrong type (``-p control_rate:=fast``, a list for a string) is
        # a clear ValueError from build() rather than rclpy's exception; floats take integers.
        node.declare_parameter(f.name, f.default, ParameterDescriptor(
            description=docs.get(f.name, ""), read_only=f.name in READ_ONLY, dynamic_typing=True))
    config = from_node(node)

    def on_set(params):
        try:
            values = {p.name: p.value for p in params}
            bad = [n for n in values if n not in {f.name for f in dataclasses.fields(SimNodeConfig)}]
            if bad:
                return SetParametersResult(successful=False, reason=f"unknown parameters {bad}")
            build({**dataclasses.asdict(from_node(node)), **values})
        except (ValueError, TypeError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)
    node.add_on_set_parameters_callback(on_set)
    return config


def from_node(node) -> SimNodeConfig:
    """The config from the node's current parameter values (validated)."""
    return build({f.name: node.get_parameter(f.name).value for f in dataclasses.fields(SimNodeConfig)})


def build(values: dict) -> SimNodeConfig:
    """A config from raw parameter values, checking each value's type against the field's.

    Raises:
        ValueError: wrong type or invalid value.
    """
    out = {}
    for f in dataclasses.fields(SimNodeConfig):
        if f.name not in values:
            continue
        v, want = values[f.name], type(f.default)
        if want is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if type(v) is not want:
            raise ValueError(f"parameter {f.name} must be {want.__name__}, got {v!r}")
        out[f.name] = v
    return SimNodeConfig(**out)

