"""Demonstration dataset generation: ``python -m diffskill_ros.generate`` (see ``--help``).

For each (configuration, skill) the trajectory optimiser (:mod:`diffskill_ros.trajopt`) finds an
open-loop action sequence; the best one is replayed with ``env.step`` recording 64x64 RGB-D at
every step, the actions, tool states, per-step reward (-Sinkhorn to the goal), the goal
observation and the tool reset motion, and written as one ``.npz`` per trajectory in the format
of :mod:`diffskill_ros.data.trajectory` (atomic temp-file + rename, embedded checksum) plus
``manifest.json`` (task, generator version, profile, config hash; :mod:`diffskill_ros.data.manifest`).

Resume: at start the directory is reconciled (corrupt/partial files and temp leftovers deleted,
valid files the manifest lost re-added), finished trajectories are skipped. A kill at any point
loses only the jobs in flight.

Execution: a local process pool (``--workers``; 0 = in this process), or a Ray cluster
(``--ray-address``), where each (configuration, skill) is an independent task. Both run the same
:func:`~diffskill_ros.generate.jobs.run_job`; results are deterministic per job (seeded), so both
produce the same files up to the recorded wall times.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Callable, Mapping, Sequence

from diffskill_ros.generate.jobs import (AFTER_JOIN, GENERATOR_VERSION, Job, config_hash, get_env, make_demo,
                                        run_job, skill_option_pairs)

__all__ = ["GENERATOR_VERSION", "Job", "config_hash", "get_env", "make_demo", "run_job", "plan_jobs", "generate",
           "default_skills"]


def default_skills(task_name: str) -> list[str]:
    """The task's single-tool skills (every skill except 'all')."""
    from diffskill_ros.tasks import load_task
    return [s.name for s in load_task(task_name).skills if s.name != "all"]


def plan_jobs(task: str, configs: int, skills: Sequence[str], out: str, profile: str = "cpu", preset: str = "fast",
              iterations: int | None = None, split: str = "train", seed: int = 0, start: int = 0,
              torch_threads: int | None = 1, progress: bool = False, horizon: int | None = None,
              skill_iterations: Mapping[str, int] | None = None,
              indices: Sequence[int] | None = None, after: str | None = None,
              skill_options: Mapping[str, Mapping[str, float]] | None = None,
              after_policy: str | None = None, after_policy_id: str | None = None,
              after_plan: tuple[int, int] = (1000, 500), goal_stage: str | None = None) -> list[Job]:
    """All jobs of a dataset, configuration-major (config 0 every skill, then config 1, ...).

    ``skill_iterations`` (skill -> Adam iterations) overrides ``iterations`` for those skills;
    ``skill_options`` (skill -> {field: value}) sets those skills' ``Job.options``.
    ``indices`` (the configurations, e.g. from ``tasks.generators.indices_with_stages``) replaces
    ``start .. start + configs - 1``. ``after``: every job is a chain job starting after that
    skill's demo (``Job.after``), or after its policy with ``after_policy`` (``Job.after_policy``).
    ``goal_stage``: every job's goal is that later stage of its scene (``Job.goal_stage``).
    """
    per = dict(skill_iterations or {})
    opts = {k: skill_option_pairs(v) for k, v in dict(skill_options or {}).items()}
    idx = list(range(start, start + configs)) if indices is None else [int(i) for i in indices]
    return [Job(task, split, i, seed, s, profile, preset, per.get(s, iterations), str(out), torch_threads, progress,
                horizon, after, opts.get(s, ()), after_policy, after_policy_id, tuple(after_plan), goal_stage)
            for i in idx for s in skills]


def _exit_with_parent(parent: int, period: float = 1.0) -> None:  # pragma: no cover - runs in workers
    """Exit this worker soon after ``parent`` dies (a SIGKILL/SIGTERM of the parent alone would
    leave it optimising for minutes; its demo is not lost work: files are written atomically and
    a rerun redoes it)."""
    import threading
    import time

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period)
        os._exit(3)
    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _spawn_init(threads: int | None) -> None:  # pragma: no cover - runs in workers
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C
    _exit_with_parent(os.getppid())
    if threads:
        import torch
        torch.set_num_threads(threads)


def _run_local(jobs: list[Job], chash: str, workers: int, on_result: Callable[[dict], None]) -> None:
    if workers <= 0:
        for j in jobs:
            on_result(run_job(j, chash))
        return
    import concurrent.futures as cf
    import multiprocessing as mp
    threads = jobs[0].torch_threads if jobs else None
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                initializer=_spawn_init, initargs=(threads,)) as pool:
        futs = [pool.submit(run_job, j, chash) for j in jobs]
        try:
            for f in cf.as_completed(futs):
                on_result(f.result())
        except BaseException:
            for f in futs:
                f.cancel()
            raise


def _run_ray(jobs: list[Job], chash: str, address: str, on_result: Callable[[dict], None]) -> None:
    try:
        import ray
    except ImportError as e:  # pragma: no cover - depends on the install
        raise SystemExit("--ray-address needs ray (pip install 'ray==2.60.0')") from e
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {k: v for k, v in os.environ.items() if k.startswith("DIFFSKILL_")}})
    remote = ray.remote(num_cpus=1, max_retries=2)(run_job)
    pending = [remote.remote(j, chash) for j in jobs]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for r in done:
                on_result(ray.get(r))
    except BaseException:
        for r in pending:
            ray.cancel(r, force=True)
        raise


def generate(task: str, configs: int, out: str | os.PathLike, skills: Sequence[str] | None = None,
             workers: int | None = None, profile: str = "cpu", preset: str = "fast", iterations: int | None = None,
             split: str = "train", seed: int = 0, start: int = 0, ray_address: str | None = None,
             progress: bool = True, log: Callable[[str], None] | None = None, horizon: int | None = None,
             torch_threads: int | None = 1, skill_iterations: Mapping[str, int] | None = None,
             reuse: Sequence[str | os.PathLike] = (), stages: Sequence[str] | None = None,
             after: str | None = None, after_min_ni: float | None = None,
             skill_options: Mapping[str, Mapping[str, float]] | None = None,
             after_policy: str | os.PathLike | None = None, after_plan: tuple[int, int] = (1000, 500),
             goal_stage: str | None = None) -> dict:
    """Generate (or resume) a demonstration dataset.

    Args:
        task: task name.
        configs: number of configurations (indices ``start .. start + configs - 1`` of ``split``).
        out: dataset directory.
        skills: skills to demonstrate (default: every single-tool skill).
        workers: local worker processes (default ``os.cpu_count()``; 0 = in this process).
        profile: simulator profile ('cpu', 'tiny', 'paper').
        preset: optimiser preset ('fast' or 'reference').
        iterations: Adam iterations (default: the preset's).
        split, seed, start: which configurations.
        ray_address: run on this Ray cluster instead of the local pool.
        progress: progress bars (overall; per optimisation when running in this process).
        log: line logger (default: stderr).
        horizon: action steps per demo (default: the task's, 50).
        torch_threads: torch threads per job (default 1 everywhere: files do not depend on the mode).
        skill_iterations: skill -> Adam iterations for those skills (e.g. {'rolling_pin': 80}: at 30
            iterations half of LiftSpread's rolling-pin demos never touch the dough, RESULTS.md
            session 7); part of the dataset's config hash.
        reuse: dataset directories whose demos of the same jobs (same settings) are copied
            instead of recomputed (:mod:`diffskill_ros.generate.reuse`).
        stages: only configurations of these stages ('board_sphere->flat_box', or an init kind
            alone): ``configs`` then counts the matching ones from ``start`` on
            (``tasks.generators.indices_with_stages``). Demos of one skill on the stages it serves,
            e.g. LiftSpread's rolling pin from a sphere on the board to a flat goal.
        after: chain demos: each starts where this skill's demo of the same configuration, already
            in ``out``, leaves the dough after the executor's tool reset (``Job.after``; files
            ``<split>_<index>_<skill>-after-<after>.npz``, stage ``'after_<after>-><goal kind>'``).
            E.g. LiftSpread's rolling pin from wherever the spatula's demo put the dough.
        after_min_ni: with ``after``: skip the configurations whose earlier demo reached a
            normalized improvement below this (a failed first skill leaves the dough where no plan
            that succeeds goes on from; LiftSpread session 25: after a spatula demo below 0.5 the
            pin's demos reached -1.0 to 0.07). ``configs`` still counts them.
        after_policy: with ``after``: policy chains (DAgger-style). Each starts where a models
            directory's own plan leaves the dough after its first skill (or first skills, ``after``
            naming several joined by '+', e.g. 'knife+gripper'), ``after``'s policy toward
            its planned subgoal, as ``evaluate --method diffskill`` runs it
            (:mod:`diffskill_ros.generate.policy_chain`; files
            ``<split>_<index>_<skill>-after-<after>-policy-<id>.npz``). No earlier demo is needed.
        after_plan: with ``after_policy``: (seeds, iterations) of that plan's search.
        goal_stage: each configuration's goal replaced by this later stage of its scene
            (CutRearrange; ``Job.goal_stage``, files ``...-to-<goal_stage>.npz``): chains of a
            plan's later skills, e.g. the gripper after the knife's policy (``stages=['uncut']``,
            ``after='knife'``) toward 'one_moved', or a second gripper skill after the first
            (``stages=['cut']``, ``after='gripper'``) toward 'both_moved'.
        skill_options: skill -> {optimiser field: value} for those skills, among
            ``trajopt.config.OPTIONAL_DEFAULTS`` (e.g. {'rolling_pin': {'action_hold': 5}});
            part of the dataset's config hash when non-empty, and of those skills' demo hashes.

    Returns:
        {'out', 'total', 'skipped', 'reused', 'done', 'failed', 'errors', 'wall_s'}.
    """
    from tqdm import tqdm

    from diffskill_ros.data.manifest import Manifest, reconcile

    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    out = str(Path(out))
    skills = list(skills or default_skills(task))
    # Checked against the task's skills, not this run's: a run of some skills may fill a dataset
    # whose hash names another skill's iterations.
    known = default_skills(task)
    for name, per in (("skill_iterations", skill_iterations), ("skill_options", skill_options)):
        unknown = sorted(set(per or {}) - set(known))
        if unknown:
            raise ValueError(f"{name} names skills {unknown} that {task} does not have ({known})")
    if after is not None:
        earlier = after.split(AFTER_JOIN)
        if any(k not in known for k in earlier):
            raise ValueError(f"after={after!r} is not a skill of {task} ({known}), nor several joined by "
                             f"{AFTER_JOIN!r}")
        if len(earlier) > 1 and after_policy is None:
            raise ValueError(f"after={after!r} names several skills: only a policy chain (after_policy) runs "
                             f"a plan's first skills; a demo chain follows one earlier demo")
        if set(earlier) & set(skills) and goal_stage is None:
            # the same skill again toward the same goal would redo what the first one did
            raise ValueError(f"after={after!r} is also one of the skills to demonstrate; a chain's second "
                             f"skill must be another one (e.g. --tools {[k for k in known if k != after][0]}), "
                             f"or aim at a later stage (goal_stage, CutRearrange's second gripper skill)")
    pid = None
    if after_policy is not None:
        if after is None:
            raise ValueError("after_policy needs after (the skill whose policy runs first)")
        if after_min_ni is not None:
            raise ValueError("after_min_ni filters demo chains by their earlier demo; a policy chain has none")
        if len(after_plan) != 2 or min(int(v) for v in after_plan) < 1:
            raise ValueError(f"after_plan must be (seeds >= 1, iterations >= 1), got {after_plan}")
        from diffskill_ros.generate.policy_chain import policy_id
        after_policy = str(after_policy)
        pid = policy_id(after_policy, *after_plan)  # raises on a run without trained skills
        log(f"after: chain starts from {after_policy}'s plans (models {pid}, {after_plan[0]} seeds x "
            f"{after_plan[1]} iterations)")
    # Before the manifest: a bad --stages leaves no directory behind.
    indices = None
    if stages:
        from diffskill_ros.tasks import load_task
        from diffskill_ros.tasks.generators import indices_with_stages
        indices = indices_with_stages(load_task(task), split, stages, configs, start, seed, profile)
        log(f"stages {list(stages)}: configurations {indices[0]}..{indices[-1]} of {split} ({len(indices)})")
    if goal_stage is not None:
        # before the manifest: another task, an unknown stage or one not after the init fails here
        from diffskill_ros.tasks import load_task
        from diffskill_ros.tasks.generators import make_configuration
        if configs > 0:
            first = indices[0] if indices else start
            make_configuration(load_task(task), split, first, seed, profile, goal_stage=goal_stage)
        log(f"goal stage: every configuration's goal is its scene's {goal_stage!r}")
    chash = config_hash(task, profile, preset, iterations, horizon, skill_iterations, skill_options=skill_options)
    Manifest.open(out, task=task, generator_version=GENERATOR_VERSION, sim_profile=profile, config_hash=chash)
    scan = reconcile(out)
    if scan.corrupt or scan.temp_files or scan.unlisted:
        log(f"resume: {len(scan.corrupt)} corrupt file(s) removed, {len(scan.temp_files)} temp leftover(s) "
            f"removed, {len(scan.unlisted)} unlisted valid file(s) recorded")
    manifest = Manifest.load(out)
    if workers is None:
        workers = os.cpu_count() or 1
    in_process = ray_address is None and workers <= 0
    jobs_all = plan_jobs(task, configs, skills, out, profile, preset, iterations, split, seed, start,
                         torch_threads=torch_threads, progress=progress and in_process, horizon=horizon,
                         skill_iterations=skill_iterations, indices=indices, after=after,
                         skill_options=skill_options, after_policy=after_policy, after_policy_id=pid,
                         after_plan=tuple(int(v) for v in after_plan), goal_stage=goal_stage)
    if after is not None and after_policy is None:
        missing = sorted({j.after_filename for j in jobs_all if not manifest.is_finished(out, j.after_filename)})
        if missing:
            raise FileNotFoundError(f"{out}: {len(missing)} {after} demo(s) that chain jobs start after are missing "
                                    f"({', '.join(missing[:4])}{' ...' if len(missing) > 4 else ''}); make them "
                                    f"first: the same command with --tools {after} and without --after")
        if after_min_ni is not None:
            from diffskill_ros.data.trajectory import read_meta
            low = [j for j in jobs_all if not read_meta(Path(out) / j.after_filename).normalized_improvement >= after_min_ni]
            if low:
                jobs_all = [j for j in jobs_all if j not in low]
                log(f"after: {len(low)} configuration(s) skipped, their {after} demo below NI {after_min_ni:g} "
                    f"({', '.join(str(j.index) for j in low[:8])}{' ...' if len(low) > 8 else ''})")
    elif after_min_ni is not None:
        raise ValueError("after_min_ni needs after")
    todo = [j for j in jobs_all if not manifest.is_finished(out, j.filename)]
    skipped = len(jobs_all) - len(todo)
    if skipped:
        log(f"resume: {skipped} of {len(jobs_all)} trajectories already finished")
    reused = 0
    if reuse and todo:
        from diffskill_ros.generate.reuse import reuse_jobs
        n = len(todo)
        todo = reuse_jobs(todo, chash, out, list(reuse), log)
        reused = n - len(todo)
        log(f"reuse: {reused} of {n} trajectories copied from {', '.join(map(str, reuse))}")
    t0 = time.perf_counter()
    results: list[dict] = []
    bar = tqdm(total=len(todo), desc=f"generate {task}", disable=not progress or not todo, dynamic_ncols=True)

    def on_result(r: dict) -> None:
        results.append(r)
        if not r["ok"]:
            log(f"FAILED {r['file']}: {r['error']}")
        bar.set_postfix(ni=f"{r['normalized_improvement']:.3f}", s=f"{r['wall_time_s']:.0f}")
        bar.update(1)

    if ray_address:
        _run_ray(todo, chash, ray_address, on_result)
    else:
        _run_local(todo, chash, workers, on_result)
    bar.close()
    failed = [r for r in results if not r["ok"]]
    return {"out": out, "total": len(jobs_all), "skipped": skipped, "reused": reused,
            "done": len(results) - len(failed),
            "failed": len(failed), "errors": {r["file"]: r["error"] for r in failed},
            "wall_s": time.perf_counter() - t0}
