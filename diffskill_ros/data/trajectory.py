"""On-disk demonstration format: one ``.npz`` per trajectory = (configuration, skill).

Written by the demonstration generator (``diffskill_ros.generate``), read by training
(``diffskill_ros.train``). No pickle anywhere: every entry is a plain numpy array, the metadata is
UTF-8 JSON stored as a ``uint8`` array.

File layout (``np.savez_compressed``; T = action steps, R = reset-motion frames (may be 0),
H x W = image size (64 x 64), A = full action length, K = number of tools in ``meta.tool_names``):

=====================  ===============  =============================================================
key                    dtype, shape     meaning
=====================  ===============  =============================================================
``rgb``                uint8 (T+1,H,W,3)  observation before each action and after the last one
``depth``              float32 (T+1,H,W)  metric depth along the optical axis, metres; NaN = no return
``actions``            float32 (T, A)   full action vector (all actuated tools), in [-1, 1]
``action_mask``        float32 (A,)     1 on the dims this skill drives, 0 elsewhere
``tool_states``        float32 (T+1,K,8)  per tool: pos (3, m), quat wxyz (4), gap-or-spin (1)
``rewards``            float32 (T,)     reward of step t = -Sinkhorn(state after action t, goal)
``emd``                float32 (T+1,)   Sinkhorn(state of observation t, goal), >= 0
``goal_rgb``           uint8 (H,W,3)    goal observation (goal particles, tools at start poses)
``goal_depth``         float32 (H,W)    goal depth, metres, NaN = no return
``reset_rgb``          uint8 (R,H,W,3)  tool reset motion after the skill (observations)
``reset_depth``        float32 (R,H,W)  reset motion depth
``reset_tool_states``  float32 (R,K,8)  reset motion tool states
``particles``          float32 (T+1,N,3)  optional: dough particles of each observation, metres
``goal_particles``     float32 (M,3)    optional: the goal's dough particles, metres
``meta_json``          uint8 (n,)       UTF-8 JSON of :class:`TrajectoryMeta`
``checksum``           uint8 (64,)      hex SHA-256 of every other entry (see :func:`content_digest`)
=====================  ===============  =============================================================

The two optional particle entries (written by the generator since session 7; older files lack them
and read back with ``None``) let training recompute the Sinkhorn distance of any observation to
any goal: the reward predictor's relabelled goals (``train.reward_bank``).

The gap-or-spin slot holds the finger gap (m) for grippers, the accumulated spin angle (rad) for
rolling pins and 0 otherwise.

**Tool numbering (one numbering throughout).** ``meta.action_tools`` lists the actuated tools in
action-vector order (``TaskConfig.actuated_tools``); a tool's *index* everywhere in learning and
planning is its position in that list. ``meta.tool_names`` lists the rows of ``tool_states``
(``TaskConfig.tools``: actuated tools first, static ones last, so actuated indices agree).

**Integrity.** :func:`write_trajectory` writes a temp file in the same directory, fsyncs it and
``os.replace``-s it into place, so a file is either absent or complete. The embedded ``checksum``
covers the content, so a file is self-validating even when the manifest update was lost (kill -9
between the two); the manifest additionally records the SHA-256 of the whole file. Readers raise
:class:`CorruptTrajectoryError` naming the file on any problem.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

#: Version of this file format; bump on incompatible changes.
FORMAT_VERSION = 1
#: Suffix of trajectory files.
TRAJ_SUFFIX = ".npz"
#: Length of the tool-state vector: pos 3, quat 4, gap/spin 1.
TOOL_STATE_DIM = 8

_ARRAY_KEYS = ("rgb", "depth", "actions", "action_mask", "tool_states", "rewards", "emd",
               "goal_rgb", "goal_depth", "reset_rgb", "reset_depth", "reset_tool_states")
#: Entries a file may lack (older generators); they read back as None.
_OPTIONAL_KEYS = ("particles", "goal_particles")


class CorruptTrajectoryError(ValueError):
    """A trajectory file is unreadable, truncated, inconsistent or fails its checksum."""

    def __init__(self, path: str | os.PathLike, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"corrupt trajectory file {self.path}: {reason}")


@dataclass(frozen=True)
class TrajectoryMeta:
    """Metadata of one demonstration.

    Args:
        task: task name ('LiftSpread', ...).
        skill: skill name ('spatula', 'rolling_pin', 'all', ...).
        skill_tools: names of the tools this skill actuates (one name for single-tool skills).
        action_tools: actuated tools in action-vector order; index = tool id everywhere.
        action_slices: tool name -> [start, stop) of its dims in the action vector.
        tool_names: names of the rows of ``tool_states`` (all tools, actuated first).
        split: configuration split ('train', 'eval', ...).
        config_index: index of the configuration within its split.
        seed: seed the configuration was generated with.
        generator_version: version string of the generator that wrote the file.
        sim_profile: simulator profile name ('cpu', 'paper', 'tiny', 'synthetic').
        config_hash: hash of the task config + profile the demo was made with.
        optimizer_loss: best loss the trajectory optimizer reached.
        normalized_improvement: final (EMD_0 - EMD_T) / EMD_0 of the replayed demo.
        wall_time_s: wall seconds spent making this demo.
        format_version: :data:`FORMAT_VERSION` of the writer.
        extra: free-form JSON-serialisable extras (optimizer iterations, lr, ...).
    """

    task: str
    skill: str
    skill_tools: tuple[str, ...]
    action_tools: tuple[str, ...]
    action_slices: Mapping[str, tuple[int, int]]
    tool_names: tuple[str, ...]
    split: str = "train"
    config_index: int = 0
    seed: int = 0
    generator_version: str = ""
    sim_profile: str = ""
    config_hash: str = ""
    optimizer_loss: float = float("nan")
    normalized_improvement: float = float("nan")
    wall_time_s: float = float("nan")
    format_version: int = FORMAT_VERSION
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        unknown = [t for t in self.skill_tools if t not in self.action_tools]
        if unknown:
            raise ValueError(f"skill {self.skill}: tools {unknown} not in action_tools {self.action_tools}")
        if set(self.action_slices) != set(self.action_tools):
            raise ValueError(f"action_slices keys {sorted(self.action_slices)} != action_tools {self.action_tools}")
        if tuple(self.tool_names[: len(self.action_tools)]) != tuple(self.action_tools):
            raise ValueError(f"tool_names {self.tool_names} must start with action_tools {self.action_tools}")

    @property
    def action_dim(self) -> int:
        """Length of the full action vector."""
        return max(int(s[1]) for s in self.action_slices.values()) if self.action_slices else 0

    @property
    def tool_ids(self) -> tuple[int, ...]:
        """Indices (into ``action_tools``) of the tools this skill actuates."""
        return tuple(self.action_tools.index(t) for t in self.skill_tools)

    @property
    def single_tool_id(self) -> int | None:
        """The tool id if this is a one-tool skill, else None (e.g. the 'all' skill)."""
        return self.tool_ids[0] if len(self.skill_tools) == 1 else None

    def to_json(self) -> str:
        """Canonical JSON (sorted keys)."""
        d = dataclasses.asdict(self)
        d["action_slices"] = {k: [int(v[0]), int(v[1])] for k, v in self.action_slices.items()}
        return json.dumps(d, sort_keys=True, allow_nan=True)

    @classmethod
    def from_json(cls, text: str) -> "TrajectoryMeta":
        """Inverse of :meth:`to_json`; unknown keys are rejected."""
        d = json.loads(text)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown metadata keys {sorted(unknown)}")
        for k in ("skill_tools", "action_tools", "tool_names"):
            d[k] = tuple(d[k])
        d["action_slices"] = {k: (int(v[0]), int(v[1])) for k, v in d["action_slices"].items()}
        return cls(**d)


@dataclass
class Trajectory:
    """One demonstration in memory (shapes in the module docstring)."""

    rgb: np.ndarray
    depth: np.ndarray
    actions: np.ndarray
    action_mask: np.ndarray
    tool_states: np.ndarray
    rewards: np.ndarray
    emd: np.ndarray
    goal_rgb: np.ndarray
    goal_depth: np.ndarray
    reset_rgb: np.ndarray
    reset_depth: np.ndarray
    reset_tool_states: np.ndarray
    meta: TrajectoryMeta
    particles: np.ndarray | None = None
    goal_particles: np.ndarray | None = None

    @property
    def horizon(self) -> int:
        """Number of action steps T."""
        return int(self.actions.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        """The array entries by key (the optional ones only when present)."""
        out = {k: getattr(self, k) for k in _ARRAY_KEYS}
        out.update({k: getattr(self, k) for k in _OPTIONAL_KEYS if getattr(self, k) is not None})
        return out

    def validate(self) -> None:
        """Check dtypes and mutually consistent shapes.

        Raises:
            ValueError: naming the first offending entry.
        """
        a = self.arrays()
        expect_dtype = {"rgb": np.uint8, "goal_rgb": np.uint8, "reset_rgb": np.uint8}
        for k, v in a.items():
            if not isinstance(v, np.ndarray):
                raise ValueError(f"{k}: expected a numpy array, got {type(v).__name__}")
            want = expect_dtype.get(k, np.float32)
            if v.dtype != want:
                raise ValueError(f"{k}: dtype {v.dtype}, expected {np.dtype(want)}")
        if a["actions"].ndim != 2:
            raise ValueError(f"actions: shape {a['actions'].shape}, expected (T, A)")
        T, A = a["actions"].shape
        if a["rgb"].ndim != 4 or a["rgb"].shape[0] != T + 1 or a["rgb"].shape[3] != 3:
            raise ValueError(f"rgb: shape {a['rgb'].shape}, expected ({T + 1}, H, W, 3)")
        H, W = a["rgb"].shape[1:3]
        K = len(self.meta.tool_names)
        R = a["reset_rgb"].shape[0] if a["reset_rgb"].ndim == 4 else -1
        shapes = {
            "depth": (T + 1, H, W), "action_mask": (A,), "tool_states": (T + 1, K, TOOL_STATE_DIM),
            "rewards": (T,), "emd": (T + 1,), "goal_rgb": (H, W, 3), "goal_depth": (H, W),
            "reset_rgb": (R, H, W, 3), "reset_depth": (R, H, W), "reset_tool_states": (R, K, TOOL_STATE_DIM),
        }
        for k, shape in shapes.items():
            if a[k].shape != shape:
                raise ValueError(f"{k}: shape {a[k].shape}, expected {shape}")
        if "particles" in a and (a["particles"].ndim != 3 or a["particles"].shape[0] != T + 1
                                 or a["particles"].shape[2] != 3):
            raise ValueError(f"particles: shape {a['particles'].shape}, expected ({T + 1}, N, 3)")
        if "goal_particles" in a and (a["goal_particles"].ndim != 2 or a["goal_particles"].shape[1] != 3):
            raise ValueError(f"goal_particles: shape {a['goal_particles'].shape}, expected (M, 3)")
        if A != self.meta.action_dim:
            raise ValueError(f"actions have {A} dims but meta.action_slices imply {self.meta.action_dim}")
        for k in ("actions", "action_mask", "tool_states", "rewards", "emd", "reset_tool_states", *_OPTIONAL_KEYS):
            if k in a and not np.all(np.isfinite(a[k])):
                raise ValueError(f"{k}: contains non-finite values")


def content_digest(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 (hex) over entries in sorted key order: key, dtype, shape, C-order bytes.

    Args:
        arrays: every entry except ``checksum`` (including ``meta_json``).
    """
    h = hashlib.sha256()
    for k in sorted(arrays):
        v = np.ascontiguousarray(arrays[k])
        h.update(k.encode())
        h.update(v.dtype.str.encode())
        h.update(repr(tuple(v.shape)).encode())
        h.update(v.tobytes())
    return h.hexdigest()


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 (hex) of a whole file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def trajectory_filename(split: str, config_index: int, skill: str) -> str:
    """Canonical file name of the demo of (split, configuration index, skill)."""
    return f"{split}_{config_index:05d}_{skill}{TRAJ_SUFFIX}"


def atomic_write_bytes(path: str | os.PathLike, write_fn) -> None:
    """Write a file atomically: temp file in the same dir, fsync, ``os.replace``, fsync dir.

    Args:
        path: destination.
        write_fn: called with a binary file object to write the content.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write_fn(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; datasets are shared between users and workers
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:  # pragma: no cover - directories cannot be fsynced on some filesystems
        pass


def write_trajectory(path: str | os.PathLike, traj: Trajectory, compress: bool = True) -> str:
    """Validate and atomically write a trajectory.

    Args:
        path: destination ``.npz`` (use :func:`trajectory_filename` inside a dataset dir).
        traj: the demonstration.
        compress: ``np.savez_compressed`` (default) or plain ``np.savez``.

    Returns:
        SHA-256 (hex) of the written file, for the manifest.

    Raises:
        ValueError: when the trajectory is inconsistent (nothing is written).
    """
    traj.validate()
    entries = {k: np.ascontiguousarray(v) for k, v in traj.arrays().items()}
    entries["meta_json"] = np.frombuffer(traj.meta.to_json().encode("utf-8"), dtype=np.uint8).copy()
    digest = content_digest(entries)
    entries["checksum"] = np.frombuffer(digest.encode("ascii"), dtype=np.uint8).copy()
    saver = np.savez_compressed if compress else np.savez
    atomic_write_bytes(path, lambda f: saver(f, **entries))
    return file_sha256(path)


def read_trajectory(path: str | os.PathLike, expected_sha256: str | None = None) -> Trajectory:
    """Read and validate a trajectory file.

    Args:
        path: the ``.npz`` file.
        expected_sha256: if given (from the manifest), the whole-file SHA-256 must match.

    Raises:
        CorruptTrajectoryError: unreadable/truncated file, missing keys, wrong dtypes or shapes,
            bad metadata, content checksum or file checksum mismatch. The message names the file.
    """
    path = Path(path)
    if expected_sha256 is not None:
        try:
            actual = file_sha256(path)
        except OSError as e:
            raise CorruptTrajectoryError(path, f"cannot read: {e}") from e
        if actual != expected_sha256:
            raise CorruptTrajectoryError(path, f"file SHA-256 {actual[:12]}... != manifest {expected_sha256[:12]}...")
    try:
        with np.load(path, allow_pickle=False) as z:
            entries = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        raise CorruptTrajectoryError(path, f"unreadable npz ({type(e).__name__}: {e})") from e
    missing = [k for k in (*_ARRAY_KEYS, "meta_json", "checksum") if k not in entries]
    if missing:
        raise CorruptTrajectoryError(path, f"missing entries {missing}")
    stored = bytes(entries.pop("checksum")).decode("ascii", errors="replace")
    if content_digest(entries) != stored:
        raise CorruptTrajectoryError(path, "content checksum mismatch")
    try:
        meta = TrajectoryMeta.from_json(bytes(entries.pop("meta_json")).decode("utf-8"))
    except (ValueError, TypeError, KeyError) as e:
        raise CorruptTrajectoryError(path, f"bad metadata: {e}") from e
    if meta.format_version != FORMAT_VERSION:
        raise CorruptTrajectoryError(path, f"format version {meta.format_version}, reader expects {FORMAT_VERSION}")
    unknown = sorted(set(entries) - set(_ARRAY_KEYS) - set(_OPTIONAL_KEYS))
    if unknown:
        raise CorruptTrajectoryError(path, f"unknown entries {unknown}")
    traj = Trajectory(meta=meta, **{k: entries[k] for k in _ARRAY_KEYS},
                      **{k: entries.get(k) for k in _OPTIONAL_KEYS})
    try:
        traj.validate()
    except ValueError as e:
        raise CorruptTrajectoryError(path, str(e)) from e
    return traj


def read_meta(path: str | os.PathLike) -> TrajectoryMeta:
    """Read only the metadata of a trajectory file (no checksum validation).

    Raises:
        CorruptTrajectoryError: when the file or its metadata cannot be read.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            return TrajectoryMeta.from_json(bytes(z["meta_json"]).decode("utf-8"))
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError, TypeError) as e:
        raise CorruptTrajectoryError(path, f"unreadable metadata ({type(e).__name__}: {e})") from e
