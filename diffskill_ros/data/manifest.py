"""Dataset manifest (``manifest.json``): what a dataset directory holds, and resume logic.

``manifest.json`` (written atomically) records the task, generator version, simulator profile and
config hash the dataset was made with, plus one entry per finished trajectory file with the
SHA-256 of the whole file. Several worker processes may record trajectories concurrently:
:func:`record_trajectory` holds an ``fcntl`` lock on ``manifest.lock`` while it reads, updates and
rewrites the manifest.

Resume contract for generators:
  1. ``Manifest.open(dir, task=..., generator_version=..., sim_profile=..., config_hash=...)``
     creates the manifest or checks that the existing one matches (else
     :class:`ManifestMismatchError`, so two incompatible datasets never mix).
  2. ``scan_dataset(dir)`` / ``reconcile(dir)`` classify files: valid, corrupt (checksum, truncated),
     temp leftovers of killed writers, and valid files the manifest lost (kill -9 between file
     rename and manifest update; their embedded checksum proves them complete).
  3. ``manifest.is_finished(dir, name)`` says whether a (configuration, skill) can be skipped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from diffskill_ros.data.trajectory import (
    FORMAT_VERSION, TRAJ_SUFFIX, CorruptTrajectoryError, TrajectoryMeta, atomic_write_bytes,
    file_sha256, read_trajectory,
)

MANIFEST_NAME = "manifest.json"
LOCK_NAME = "manifest.lock"


class ManifestMismatchError(ValueError):
    """An existing manifest was made with a different task, generator, profile or config."""


@dataclass(frozen=True)
class ManifestEntry:
    """One finished trajectory file.

    Args:
        sha256: hex SHA-256 of the whole file.
        nbytes: file size in bytes.
        skill: skill name.
        split: configuration split.
        config_index: configuration index in its split.
        horizon: number of action steps T.
        normalized_improvement: the demo's final normalized improvement.
    """

    sha256: str
    nbytes: int
    skill: str
    split: str
    config_index: int
    horizon: int
    normalized_improvement: float = float("nan")


@dataclass
class Manifest:
    """In-memory manifest; see the module docstring.

    Args:
        task: task name.
        generator_version: version string of the generator.
        sim_profile: simulator profile name.
        config_hash: hash of task config + profile.
        format_version: trajectory :data:`FORMAT_VERSION`.
        trajectories: file name (relative to the dataset dir) -> entry.
    """

    task: str
    generator_version: str
    sim_profile: str
    config_hash: str
    format_version: int = FORMAT_VERSION
    trajectories: dict[str, ManifestEntry] = field(default_factory=dict)

    # ---------------------------------------------------------------- I/O
    @staticmethod
    def path_in(directory: str | os.PathLike) -> Path:
        """Path of the manifest inside a dataset directory."""
        return Path(directory) / MANIFEST_NAME

    def to_json(self) -> str:
        """Canonical JSON (sorted keys, indented)."""
        d = dataclasses.asdict(self)
        return json.dumps(d, sort_keys=True, indent=1, allow_nan=True)

    @classmethod
    def from_json(cls, text: str) -> "Manifest":
        """Parse :meth:`to_json` output."""
        d = json.loads(text)
        d["trajectories"] = {k: ManifestEntry(**v) for k, v in d.get("trajectories", {}).items()}
        return cls(**d)

    @classmethod
    def load(cls, directory: str | os.PathLike) -> "Manifest":
        """Load ``directory/manifest.json``.

        Raises:
            FileNotFoundError: no manifest there.
            ValueError: the manifest is not valid JSON of this schema (names the file).
        """
        p = cls.path_in(directory)
        text = p.read_text()
        try:
            return cls.from_json(text)
        except (ValueError, TypeError) as e:
            raise ValueError(f"invalid manifest {p}: {e}") from e

    def save(self, directory: str | os.PathLike) -> None:
        """Write ``directory/manifest.json`` atomically."""
        data = self.to_json().encode()
        atomic_write_bytes(self.path_in(directory), lambda f: f.write(data))

    @classmethod
    def open(cls, directory: str | os.PathLike, *, task: str, generator_version: str, sim_profile: str,
             config_hash: str) -> "Manifest":
        """Create the manifest, or load it and check it matches.

        Raises:
            ManifestMismatchError: the directory holds a dataset made differently.
        """
        Path(directory).mkdir(parents=True, exist_ok=True)
        with manifest_lock(directory):
            if cls.path_in(directory).exists():
                m = cls.load(directory)
                want = dict(task=task, generator_version=generator_version, sim_profile=sim_profile,
                            config_hash=config_hash, format_version=FORMAT_VERSION)
                diff = {k: (getattr(m, k), v) for k, v in want.items() if getattr(m, k) != v}
                if diff:
                    raise ManifestMismatchError(
                        f"{cls.path_in(directory)} was made with different settings "
                        + ", ".join(f"{k}: existing {a!r} vs requested {b!r}" for k, (a, b) in diff.items())
                        + f"; use another --out directory (`generate --reuse {directory}` copies its demos"
                        " whose inputs are unchanged, e.g. after a change to another split's generator)")
                return m
            m = cls(task=task, generator_version=generator_version, sim_profile=sim_profile,
                    config_hash=config_hash)
            m.save(directory)
            return m

    # ---------------------------------------------------------------- content
    def add(self, filename: str, sha256: str, nbytes: int, meta: TrajectoryMeta, horizon: int) -> None:
        """Record a finished trajectory file (in memory; call :meth:`save`)."""
        self.trajectories[filename] = ManifestEntry(
            sha256=sha256, nbytes=int(nbytes), skill=meta.skill, split=meta.split,
            config_index=int(meta.config_index), horizon=int(horizon),
            normalized_improvement=float(meta.normalized_improvement))

    def is_finished(self, directory: str | os.PathLike, filename: str, verify: bool = False) -> bool:
        """Whether ``filename`` is recorded and present with the recorded size (and hash if ``verify``)."""
        e = self.trajectories.get(filename)
        p = Path(directory) / filename
        if e is None or not p.is_file() or p.stat().st_size != e.nbytes:
            return False
        return not verify or file_sha256(p) == e.sha256

    def digest(self) -> str:
        """SHA-256 (hex) of the canonical manifest JSON: identifies the dataset in checkpoints."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()


@contextlib.contextmanager
def manifest_lock(directory: str | os.PathLike) -> Iterator[None]:
    """Exclusive inter-process lock on ``directory/manifest.lock``."""
    Path(directory).mkdir(parents=True, exist_ok=True)
    with open(Path(directory) / LOCK_NAME, "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def record_trajectory(directory: str | os.PathLike, filename: str, sha256: str, meta: TrajectoryMeta,
                      horizon: int) -> None:
    """Add one finished file to ``directory/manifest.json`` under the lock (safe across processes)."""
    p = Path(directory) / filename
    with manifest_lock(directory):
        m = Manifest.load(directory)
        m.add(filename, sha256, p.stat().st_size, meta, horizon)
        m.save(directory)


@dataclass
class DatasetScan:
    """Result of :func:`scan_dataset`.

    Args:
        valid: files that load and validate (and match the manifest, when listed).
        corrupt: file -> reason, for files that fail.
        unlisted: valid files the manifest does not list (lost manifest update).
        missing: files the manifest lists but that are absent.
        temp_files: leftover temp files of interrupted writers.
    """

    valid: list[str] = field(default_factory=list)
    corrupt: dict[str, str] = field(default_factory=dict)
    unlisted: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    temp_files: list[str] = field(default_factory=list)


def scan_dataset(directory: str | os.PathLike, manifest: Manifest | None = None) -> DatasetScan:
    """Classify every trajectory file of a dataset directory (reads and checksums each file).

    Args:
        directory: the dataset directory.
        manifest: defaults to ``directory/manifest.json`` if present.
    """
    d = Path(directory)
    if manifest is None and Manifest.path_in(d).exists():
        manifest = Manifest.load(d)
    listed = manifest.trajectories if manifest else {}
    out = DatasetScan()
    for p in sorted(d.iterdir()):
        if p.name.startswith(".") and p.name.endswith(".tmp"):
            out.temp_files.append(p.name)
            continue
        if not p.name.endswith(TRAJ_SUFFIX) or not p.is_file():
            continue
        entry = listed.get(p.name)
        try:
            read_trajectory(p, expected_sha256=entry.sha256 if entry else None)
        except CorruptTrajectoryError as e:
            out.corrupt[p.name] = e.reason
            continue
        out.valid.append(p.name)
        if entry is None:
            out.unlisted.append(p.name)
    out.missing = sorted(n for n in listed if not (d / n).is_file())
    return out


def reconcile(directory: str | os.PathLike, delete_corrupt: bool = True) -> DatasetScan:
    """Bring the manifest in line with the files, for resuming a generation run.

    Valid unlisted files are added, missing or corrupt ones are dropped from the manifest, corrupt
    files (if ``delete_corrupt``) and temp leftovers are deleted so they get regenerated.

    Returns:
        The scan taken before the repair.
    """
    d = Path(directory)
    with manifest_lock(d):
        m = Manifest.load(d)
        scan = scan_dataset(d, m)
        for name in scan.unlisted:
            traj = read_trajectory(d / name)
            p = d / name
            m.add(name, file_sha256(p), p.stat().st_size, traj.meta, traj.horizon)
        for name in [*scan.missing, *scan.corrupt]:
            m.trajectories.pop(name, None)
        m.save(d)
        for name in scan.temp_files:
            (d / name).unlink(missing_ok=True)
        if delete_corrupt:
            for name in scan.corrupt:
                (d / name).unlink(missing_ok=True)
    return scan
