"""Demonstration data: the on-disk trajectory format, the dataset manifest, loading and splitting.

See :mod:`diffskill_ros.data.trajectory` for the file format.
"""

from diffskill_ros.data.dataset import DemoDataset, split_by_trajectory
from diffskill_ros.data.manifest import (
    DatasetScan, Manifest, ManifestEntry, ManifestMismatchError, manifest_lock, reconcile, record_trajectory,
    scan_dataset,
)
from diffskill_ros.data.normalize import Normalization
from diffskill_ros.data.synthetic import make_synthetic_dataset, make_synthetic_trajectory
from diffskill_ros.data.trajectory import (
    FORMAT_VERSION, TOOL_STATE_DIM, CorruptTrajectoryError, Trajectory, TrajectoryMeta, file_sha256, read_meta,
    read_trajectory, trajectory_filename, write_trajectory,
)

__all__ = [
    "FORMAT_VERSION", "TOOL_STATE_DIM", "CorruptTrajectoryError", "DatasetScan", "DemoDataset", "Manifest",
    "ManifestEntry", "ManifestMismatchError", "Normalization", "Trajectory", "TrajectoryMeta", "file_sha256",
    "make_synthetic_dataset", "make_synthetic_trajectory", "manifest_lock", "read_meta", "read_trajectory",
    "reconcile", "record_trajectory", "scan_dataset", "split_by_trajectory", "trajectory_filename",
    "write_trajectory",
]
