"""Take finished demonstrations from other datasets instead of recomputing them (``--reuse DIR``).

A job's demo depends only on its own settings: task, profile, horizon, optimiser preset and
*its* iteration count, configuration (split, index, seed) and skill; the generator is
deterministic per job. So when a dataset is remade with different settings for one skill (say
``--skill-iters rolling_pin=80``), the other skills' demos of an older dataset are the same
demos, and copying them saves their whole optimisation (~70 s each on LiftSpread ``cpu``).

A file is taken only when its source manifest lists it with a matching SHA-256, it reads back
valid, its metadata names the same (task, split, index, seed, skill, profile, generator
version, horizon), and it was made with the job's settings: its recorded config hash (the
source dataset's) or its recorded skill-level hash (``extra['skill_config_hash']``, since session
12) is either the destination dataset's hash or :func:`job_settings_hash`, the hash of the
settings this skill's demos depend on. Those leave out other tools' contact terms, so a demo of
the gripper survives a change of the knife's term. Since session 15 a demo also records
``extra['demo_inputs_hash']`` (:func:`~diffskill_ros.generate.jobs.demo_inputs_hash`: its settings
without the generator's parameters, plus its configuration's arrays by content); a demo whose
recorded value equals the job's is taken too, so a generator change keeps the demos of every
configuration it left alone. Anything else is recomputed. Copies are
atomic and byte-identical (the file keeps its original metadata, wall times included).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Sequence

from diffskill_ros.generate.jobs import GENERATOR_VERSION, Job, demo_inputs_hash, job_settings_hash  # noqa: F401


def find_reusable(job: Job, dataset_hash: str, manifests: Sequence[tuple[Path, object]],
                  log: Callable[[str], None] | None = None) -> tuple | None:
    """The first source file that is this job's demo, as (path, SHA-256, metadata, horizon), or None.

    Args:
        job: the job to satisfy.
        dataset_hash: the destination dataset's config hash.
        manifests: (directory, its loaded ``Manifest``) per source, in order.
        log: told why a candidate with the right name was refused.
    """
    from diffskill_ros.data.trajectory import CorruptTrajectoryError, read_trajectory
    from diffskill_ros.tasks import load_task

    want_hashes = {dataset_hash, job_settings_hash(job)}
    inputs_hash = None  # computed on the first candidate that needs it (it makes the configuration)
    horizon = job.horizon or load_task(job.task).horizon
    for d, m in manifests:
        entry = m.trajectories.get(job.filename)
        if entry is None or (m.task, m.sim_profile, m.generator_version) != (job.task, job.profile, GENERATOR_VERSION):
            continue
        try:
            tr = read_trajectory(d / job.filename, expected_sha256=entry.sha256)
        except (CorruptTrajectoryError, FileNotFoundError) as e:
            if log:
                log(f"reuse: {d / job.filename} refused: {e}")
            continue
        mt = tr.meta
        same_job = ((mt.task, mt.split, mt.config_index, mt.seed, mt.skill, mt.sim_profile, mt.generator_version)
                    == (job.task, job.split, job.index, job.seed, job.skill, job.profile, GENERATOR_VERSION))
        if not same_job or tr.horizon != horizon:
            if log:
                log(f"reuse: {d / job.filename} refused: it is another job's demo")
            continue
        if job.after is not None:
            # A chain demo depends on the demo it started after, which the settings do not fix.
            inputs_hash = inputs_hash or demo_inputs_hash(job)
            if mt.extra.get("demo_inputs_hash") != inputs_hash:
                if log:
                    log(f"reuse: {d / job.filename} refused: made with other settings, or after another "
                        f"{job.after} demo (demo inputs hash {mt.extra.get('demo_inputs_hash')} != {inputs_hash})")
                continue
            return d / job.filename, entry.sha256, mt, tr.horizon
        if mt.config_hash not in want_hashes and mt.extra.get("skill_config_hash") not in want_hashes:
            recorded = mt.extra.get("demo_inputs_hash")
            if recorded is not None:
                inputs_hash = inputs_hash or demo_inputs_hash(job)
                if recorded == inputs_hash:
                    return d / job.filename, entry.sha256, mt, tr.horizon
            if log:
                log(f"reuse: {d / job.filename} refused: made with other settings (config hash {mt.config_hash})")
            continue
        return d / job.filename, entry.sha256, mt, tr.horizon
    return None


def reuse_jobs(jobs: Sequence[Job], dataset_hash: str, out: str | os.PathLike, sources: Sequence[str | os.PathLike],
               log: Callable[[str], None] | None = None) -> list[Job]:
    """Copy every job's demo that a source holds into ``out`` (atomically, recorded in its manifest).

    Returns:
        The jobs still to compute.

    Raises:
        FileNotFoundError: a source is not a dataset directory.
    """
    import hashlib

    from diffskill_ros.data.manifest import Manifest, record_trajectory
    from diffskill_ros.data.trajectory import atomic_write_bytes

    manifests = []
    for src in sources:
        d = Path(src)
        if not Manifest.path_in(d).exists():
            raise FileNotFoundError(f"--reuse {d}: no {Manifest.path_in(d).name}; not a dataset directory")
        manifests.append((d, Manifest.load(d)))
    left = []
    for job in jobs:
        found = find_reusable(job, dataset_hash, manifests, log)
        if found is None:
            left.append(job)
            continue
        src, sha, meta, T = found
        data = src.read_bytes()
        if hashlib.sha256(data).hexdigest() != sha:  # changed since it was checked: compute instead
            left.append(job)
            continue
        dst = Path(out) / job.filename
        atomic_write_bytes(dst, lambda f: f.write(data))
        record_trajectory(out, job.filename, sha, meta, T)
    return left
