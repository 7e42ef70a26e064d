"""Trajectory format, manifest resume logic and dataset loading (synthetic data, CPU, fast)."""

import os
from pathlib import Path

import numpy as np
import pytest

from diffskill_ros.data import (
    CorruptTrajectoryError, DemoDataset, Manifest, ManifestMismatchError, Normalization, make_synthetic_dataset,
    make_synthetic_trajectory, read_trajectory, reconcile, record_trajectory, scan_dataset, split_by_trajectory,
    trajectory_filename, write_trajectory,
)

TOOLS = ("rolling_pin", "spatula")


def _traj(index=0, skill="spatula", T=6, size=16):
    return make_synthetic_trajectory(TOOLS, skill, index, T, seed=3, image_size=size)


@pytest.mark.parametrize("compress", [True, False])
def test_write_read_round_trip(tmp_path, compress):
    tr = _traj()
    p = tmp_path / trajectory_filename("train", 0, "spatula")
    sha = write_trajectory(p, tr, compress=compress)
    back = read_trajectory(p, expected_sha256=sha)
    for k, v in tr.arrays().items():
        np.testing.assert_array_equal(back.arrays()[k], v, err_msg=k)
        assert back.arrays()[k].dtype == v.dtype
    assert back.meta == tr.meta
    assert back.meta.single_tool_id == 1 and back.meta.action_dim == 10
    assert not list(tmp_path.glob(".*.tmp")), "temp file left behind"


def test_reset_motion_may_be_empty(tmp_path):
    tr = make_synthetic_trajectory(TOOLS, "rolling_pin", 1, 4, seed=0, image_size=16, reset_frames=0)
    p = tmp_path / "a.npz"
    write_trajectory(p, tr)
    assert read_trajectory(p).reset_rgb.shape == (0, 16, 16, 3)


def test_invalid_trajectory_is_not_written(tmp_path):
    tr = _traj()
    tr.depth = tr.depth[:-1]
    with pytest.raises(ValueError, match="depth"):
        write_trajectory(tmp_path / "x.npz", tr)
    assert not list(tmp_path.iterdir())


def test_corrupted_files_are_detected(tmp_path):
    p = tmp_path / "a.npz"
    sha = write_trajectory(p, _traj(), compress=False)
    raw = bytearray(p.read_bytes())
    # Flip a byte in the middle of the rgb payload: the zip still opens, the checksum catches it.
    raw[len(raw) // 3] ^= 0xFF
    p.write_bytes(bytes(raw))
    with pytest.raises(CorruptTrajectoryError, match=str(p)):
        read_trajectory(p)
    with pytest.raises(CorruptTrajectoryError, match="manifest"):
        read_trajectory(p, expected_sha256=sha)
    p.write_bytes(bytes(raw[: len(raw) // 2]))  # truncated
    with pytest.raises(CorruptTrajectoryError, match="unreadable"):
        read_trajectory(p)


def test_manifest_open_checks_settings(tmp_path):
    kw = dict(task="T", generator_version="1", sim_profile="cpu", config_hash="abc")
    Manifest.open(tmp_path, **kw)
    assert Manifest.open(tmp_path, **kw).task == "T"
    with pytest.raises(ManifestMismatchError, match="config_hash") as e:
        Manifest.open(tmp_path, **{**kw, "config_hash": "other"})
    assert f"--reuse {tmp_path}" in str(e.value)  # the way out: a new dataset that copies valid demos


def test_resume_logic(tmp_path):
    Manifest.open(tmp_path, task="Synthetic", generator_version="g", sim_profile="s", config_hash="h")
    names = []
    for i in range(3):
        tr = _traj(i)
        n = trajectory_filename("train", i, "spatula")
        sha = write_trajectory(tmp_path / n, tr)
        if i < 2:  # the third file "lost" its manifest update (kill -9 after the rename)
            record_trajectory(tmp_path, n, sha, tr.meta, tr.horizon)
        names.append(n)
    m = Manifest.load(tmp_path)
    assert m.is_finished(tmp_path, names[0], verify=True)
    assert not m.is_finished(tmp_path, names[2])
    # Corrupt file 1, leave a temp file of a killed writer.
    raw = bytearray((tmp_path / names[1]).read_bytes())
    raw[100] ^= 0x55
    (tmp_path / names[1]).write_bytes(bytes(raw))
    (tmp_path / f".{names[0]}.xyz.tmp").write_bytes(b"partial")
    scan = scan_dataset(tmp_path)
    assert scan.valid == [names[0], names[2]] and scan.unlisted == [names[2]]
    assert list(scan.corrupt) == [names[1]] and scan.temp_files
    reconcile(tmp_path)
    m = Manifest.load(tmp_path)
    assert sorted(m.trajectories) == [names[0], names[2]]
    assert not (tmp_path / names[1]).exists() and not list(tmp_path.glob(".*.tmp"))
    assert not m.is_finished(tmp_path, names[1])


def test_split_by_trajectory_is_seeded_and_stratified():
    groups = np.repeat([0, 1], 20)
    tr, va = split_by_trajectory(groups, 0.1, seed=42)
    tr2, va2 = split_by_trajectory(groups, 0.1, seed=42)
    np.testing.assert_array_equal(va, va2)
    assert len(va) == 4 and set(groups[va]) == {0, 1} and not set(tr) & set(va)
    assert len(tr) + len(va) == 40


def test_dataset_load(tmp_path):
    make_synthetic_dataset(tmp_path, n_traj=5, T=4, tools=TOOLS, seed=0, image_size=16)
    ds = DemoDataset.load(tmp_path)
    assert ds.n_traj == 10 and ds.rgb.shape == (50, 16, 16, 3) and ds.actions.shape == (50, 10)
    assert ds.is_transition.sum() == 40 and ds.action_tools == TOOLS
    assert set(ds.tool_id) == {0, 1} and len(ds.val_idx) == 2
    assert len(ds.manifest_digest) == 64
    for i in range(ds.n_traj):  # demos use only their tool's dims
        lo, hi = ds.action_slices[TOOLS[ds.tool_id[i]]]
        a = ds.actions[ds.frames_of(np.array([i]), transitions_only=True)]
        assert np.all(a[:, :lo] == 0) and np.all(a[:, hi:] == 0)
    for i, name in enumerate(ds.files):  # after-reset observation: the last reset-motion frame
        tr = read_trajectory(tmp_path / name)
        assert len(tr.reset_rgb) > 0 and not np.array_equal(tr.reset_rgb[-1], tr.rgb[-1])
        np.testing.assert_array_equal(ds.after_rgb[i], tr.reset_rgb[-1])
        np.testing.assert_array_equal(ds.after_depth[i], tr.reset_depth[-1])


def test_after_reset_observation_falls_back_to_the_final_frame(tmp_path):
    tr = make_synthetic_trajectory(TOOLS, "rolling_pin", 1, 4, seed=0, image_size=16, reset_frames=0)
    tr2 = make_synthetic_trajectory(TOOLS, "spatula", 2, 4, seed=1, image_size=16, reset_frames=2)
    Manifest.open(tmp_path, task="Synthetic", generator_version="g", sim_profile="s", config_hash="h")
    for i, t in enumerate((tr, tr2)):
        n = trajectory_filename("train", i, t.meta.skill)
        record_trajectory(tmp_path, n, write_trajectory(tmp_path / n, t), t.meta, t.horizon)
    ds = DemoDataset.load(tmp_path, val_fraction=0.0)
    np.testing.assert_array_equal(ds.after_rgb[0], tr.rgb[-1])
    np.testing.assert_array_equal(ds.after_rgb[1], tr2.reset_rgb[-1])


def test_synthetic_dataset_is_deterministic(tmp_path):
    m1 = make_synthetic_dataset(tmp_path / "a", 2, T=3, tools=TOOLS, seed=7, image_size=16)
    m2 = make_synthetic_dataset(tmp_path / "b", 2, T=3, tools=TOOLS, seed=7, image_size=16)
    assert m1.digest() == m2.digest()


def test_normalization_maps_nan_to_far():
    depth = np.array([[0.5, np.nan], [1.0, 0.75]], np.float32)
    n = Normalization.fit(depth, np.array([-0.1, -0.3]))
    d = n.normalize_depth(depth)
    np.testing.assert_allclose(d, [[0.0, 1.0], [1.0, 0.5]])
    x = n.rgbd_to_numpy(np.zeros((2, 2, 3), np.uint8), depth)
    assert x.shape == (4, 2, 2) and x.dtype == np.float32
    assert Normalization.from_dict(n.to_dict()) == n
    with pytest.raises(ValueError):
        Normalization(depth_near=1.0, depth_far=0.5)


def test_particles_are_optional_and_round_trip(tmp_path):
    from diffskill_ros.data.synthetic import make_synthetic_trajectory
    with_p = make_synthetic_trajectory(("rolling_pin", "spatula"), "spatula", 0, 4, 0, particles=True)
    assert with_p.particles.shape == (5, 64, 3) and with_p.goal_particles.shape == (64, 3)
    write_trajectory(tmp_path / "p.npz", with_p)
    back = read_trajectory(tmp_path / "p.npz")
    np.testing.assert_array_equal(back.particles, with_p.particles)
    np.testing.assert_array_equal(back.goal_particles, with_p.goal_particles)
    # Files written before particles were stored read back with None.
    old = make_synthetic_trajectory(("rolling_pin", "spatula"), "spatula", 0, 4, 0)
    write_trajectory(tmp_path / "old.npz", old)
    back = read_trajectory(tmp_path / "old.npz")
    assert back.particles is None and back.goal_particles is None
    bad = make_synthetic_trajectory(("rolling_pin", "spatula"), "spatula", 0, 4, 0, particles=True)
    bad.particles = bad.particles[:-1]  # one frame short
    with pytest.raises(ValueError, match="particles"):
        write_trajectory(tmp_path / "bad.npz", bad)
    bad.particles = np.full((5, 64, 3), np.nan, np.float32)
    with pytest.raises(ValueError, match="non-finite"):
        write_trajectory(tmp_path / "bad.npz", bad)
    assert not (tmp_path / "bad.npz").exists()


def test_dataset_keeps_one_skill_per_initial_stage(tmp_path):
    """skill_by_stage: from a listed initial stage only that skill's demos are kept (the original's
    CutRearrange rule); other stages keep every demo; typos are errors, not silent no-ops."""
    import dataclasses
    from diffskill_ros.data.trajectory import trajectory_filename, write_trajectory
    m = Manifest.open(tmp_path, task="Synthetic", generator_version="synthetic-1", sim_profile="synthetic",
                      config_hash="synthetic")
    stages = ["uncut->cut", "cut->one_moved", "uncut->cut", "one_moved->both_moved"]
    for i, stage in enumerate(stages):
        for tool in TOOLS:
            tr = make_synthetic_trajectory(TOOLS, tool, i, 3, seed=0, image_size=16)
            tr = dataclasses.replace(tr, meta=dataclasses.replace(tr.meta, extra={"stage": stage}))
            name = trajectory_filename("train", i, tool)
            m.add(name, write_trajectory(tmp_path / name, tr), (tmp_path / name).stat().st_size, tr.meta, tr.horizon)
    m.save(tmp_path)
    assert DemoDataset.load(tmp_path).n_traj == 8
    ds = DemoDataset.load(tmp_path, skill_by_stage={"uncut": TOOLS[0], "cut": TOOLS[1]})
    kept = sorted((mt.config_index, mt.skill) for mt in ds.metas)
    assert kept == [(0, TOOLS[0]), (1, TOOLS[1]), (2, TOOLS[0]), (3, TOOLS[0]), (3, TOOLS[1])]
    with pytest.raises(ValueError, match="no demo starts at"):
        DemoDataset.load(tmp_path, skill_by_stage={"uncutt": TOOLS[0]})
    with pytest.raises(ValueError, match="names skills"):
        DemoDataset.load(tmp_path, skill_by_stage={"uncut": "knife"})


def test_datasets_aggregate_in_order_and_read_a_shared_file_once(tmp_path):
    """Several directories load as one dataset (DAgger's aggregate): in the order given, names
    prefixed by their directory, a file an earlier directory holds (same SHA-256) read once, the
    digest of the manifests in order; a missing directory is a clear error."""
    import shutil
    a, b, c = tmp_path / "round1", tmp_path / "round2", tmp_path / "copy"
    make_synthetic_dataset(a, n_traj=3, T=4, tools=TOOLS, seed=0, image_size=16)
    make_synthetic_dataset(b, n_traj=2, T=5, tools=TOOLS, seed=1, image_size=16)
    shutil.copytree(a, c)
    da, db = DemoDataset.load(a), DemoDataset.load(b)
    ds = DemoDataset.load([a, b])
    assert ds.n_traj == da.n_traj + db.n_traj == 10
    assert ds.files == [f"round1/{n}" for n in da.files] + [f"round2/{n}" for n in db.files]
    np.testing.assert_array_equal(ds.rgb, np.concatenate([da.rgb, db.rgb]))
    np.testing.assert_array_equal(ds.actions, np.concatenate([da.actions, db.actions]))
    np.testing.assert_array_equal(ds.horizon, np.concatenate([da.horizon, db.horizon]))
    assert ds.manifest_digest not in (da.manifest_digest, db.manifest_digest)
    assert ds.manifest_digests == (da.manifest_digest, db.manifest_digest) and da.manifest_digests == (da.manifest_digest,)
    assert DemoDataset.load([b, a]).manifest_digest != ds.manifest_digest
    assert DemoDataset.load([a]).manifest_digest == da.manifest_digest and DemoDataset.load([a]).files == da.files
    again = DemoDataset.load([a, c, b])  # the copy adds nothing
    assert again.n_traj == 10 and again.files[:6] == ds.files[:6]
    assert DemoDataset.load([a, b], max_trajectories=7).n_traj == 7
    with pytest.raises(ValueError, match="no trajectories to load"):
        DemoDataset.load(a, max_trajectories=0)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        DemoDataset.load([a, tmp_path / "nowhere"])
    with pytest.raises(ValueError, match="no dataset directory"):
        DemoDataset.load([])
