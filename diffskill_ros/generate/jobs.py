"""One demonstration job = one (configuration, skill): optimise, replay, record, write atomically.

Worker processes keep one ``DoughEnv`` per (task, profile) in :data:`_ENVS` and reuse it for every
job they run (the Taichi solver and its compiled kernels live for the process).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import traceback
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from diffskill_ros.config import to_dict

#: Version of the demonstration generator; part of the manifest (bump when demos change meaning).
GENERATOR_VERSION = "trajopt-1"

_ENVS: dict = {}

#: Separator in a chain demo's file name: ``train_00003_rolling_pin-after-spatula.npz``.
AFTER_SEP = "-after-"
#: Joins the earlier skills of a policy chain that starts after several (``knife+gripper``).
AFTER_JOIN = "+"
#: Separator before a job's goal stage: ``train_00002_gripper-after-knife-to-one_moved.npz``.
GOAL_SEP = "-to-"

#: A chain start whose replay of the earlier demo ends farther than this (m, max over particles)
#: from that demo's recorded last frame is refused: the demo was made by other simulator code.
MAX_REPLAY_ERROR_M = 0.01


def goal_stage_of(filename: str) -> str | None:
    """The goal stage a demo file's name carries (``...-to-<stage>.npz``, ``Job.goal_stage``), or None."""
    stem = Path(filename).name.removesuffix(".npz")
    return stem.rsplit(GOAL_SEP, 1)[1] if GOAL_SEP in stem else None


@dataclass(frozen=True)
class Job:
    """One (configuration, skill) demonstration to make.

    Args:
        task: task name.
        split: configuration split.
        index: configuration index in the split.
        seed: global configuration seed.
        skill: skill name ('spatula', ..., or 'all').
        profile: simulator profile name.
        preset: optimiser preset ('fast' or 'reference').
        iterations: Adam iterations (None = the preset's).
        out: dataset directory.
        torch_threads: torch threads while the job runs (default 1 in every execution mode, so
            reductions, and hence the files, do not depend on where a job ran; None = leave as is).
        progress: show the optimiser's progress bar.
        horizon: action steps T (None = the task's, 50).
        after: a chain's second skill: start where ``after``'s demo of the same configuration (in
            ``out``) leaves the dough, replayed and followed by the executor's tool reset
            (:func:`chain_configuration`); None = from the configuration's own start. A policy
            chain may name several earlier skills joined by ``+`` ('knife+gripper'): the plan's
            first skills, run in that order.
        options: (field, value) pairs of this skill's optimiser settings among
            ``trajopt.config.OPTIONAL_DEFAULTS`` (e.g. (('action_hold', 5),)), sorted by field.
        after_policy: with ``after``: a models directory whose plan's first skill (``after``'s
            policy toward its planned subgoal) makes the chain start instead of ``after``'s demo
            (:mod:`diffskill_ros.generate.policy_chain`); None = a demo chain.
        after_policy_id: :func:`~diffskill_ros.generate.policy_chain.policy_id` of ``after_policy``
            and ``after_plan`` when the job was planned (in the file name).
        after_plan: (seeds, iterations) of that plan's search.
        goal_stage: the configuration's goal replaced by this later stage of its scene
            (``tasks.generators.make_configuration``; CutRearrange), e.g. a gripper chain after the
            knife toward 'one_moved'; the file name's skill part ends ``-to-<goal_stage>``.
    """

    task: str
    split: str
    index: int
    seed: int
    skill: str
    profile: str
    preset: str
    iterations: int | None
    out: str
    torch_threads: int | None = 1
    progress: bool = False
    horizon: int | None = None
    after: str | None = None
    options: tuple = ()
    after_policy: str | None = None
    after_policy_id: str | None = None
    after_plan: tuple = (1000, 500)
    goal_stage: str | None = None

    @property
    def filename(self) -> str:
        """The trajectory file name (``data.trajectory.trajectory_filename``; a chain job's skill
        part is ``<skill>-after-<after>``, a policy chain's ``<skill>-after-<after>-policy-<id>``;
        with ``goal_stage`` followed by ``-to-<goal_stage>``)."""
        from diffskill_ros.data.trajectory import trajectory_filename
        from diffskill_ros.generate.policy_chain import POLICY_TAG
        name = self.skill if self.after is None else f"{self.skill}{AFTER_SEP}{self.after}"
        if self.after_policy is not None:
            name += f"{POLICY_TAG}{self.after_policy_id}"
        if self.goal_stage is not None:
            name += f"{GOAL_SEP}{self.goal_stage}"
        return trajectory_filename(self.split, self.index, name)

    def configuration(self):
        """The job's (base) configuration: ``make_configuration`` with its goal stage."""
        from diffskill_ros.tasks import load_task
        from diffskill_ros.tasks.generators import make_configuration
        return make_configuration(load_task(self.task), self.split, self.index, self.seed, self.profile,
                                  goal_stage=self.goal_stage)

    @property
    def after_filename(self) -> str | None:
        """The file of the demo a chain job starts after (None for a plain job or a policy chain):
        ``after``'s plain demo of the same configuration (toward the configuration's own goal)."""
        from diffskill_ros.data.trajectory import trajectory_filename
        if self.after is None or self.after_policy is not None:
            return None
        return trajectory_filename(self.split, self.index, self.after)

    def optimizer_seed(self) -> int:
        """Deterministic per-job seed of the optimiser's subsample draws."""
        key = f"{self.task}/{self.split}/{self.index}/{self.skill}" + ("" if self.after is None else f"/after/{self.after}")
        if self.after_policy is not None:
            key += f"/policy/{self.after_policy_id}"
        return int(zlib.crc32(key.encode()) ^ (self.seed * 7919)) & 0x7FFFFFFF


def trajopt_config(task, job: Job):
    """The :class:`~diffskill_ros.trajopt.TrajOptConfig` a job runs with."""
    from diffskill_ros.trajopt.config import preset
    kw = {"seed": job.optimizer_seed(), "progress": job.progress, **dict(job.options)}
    if job.iterations is not None:
        kw["iterations"] = int(job.iterations)
    return preset(job.preset, task, **kw)


def skill_option_pairs(options) -> tuple:
    """A mapping field -> value of optimiser settings as sorted (field, value) pairs, checked
    against ``trajopt.config.OPTIONAL_DEFAULTS`` and cast to the default's type; a field at its
    off value is dropped (it changes neither the demo nor any hash).

    Raises:
        ValueError: an unknown field, a value of the wrong kind, or one out of the field's range.
    """
    from diffskill_ros.trajopt.config import OPTIONAL_DEFAULTS, TrajOptConfig
    out = []
    for k, v in sorted(dict(options or {}).items()):
        if k not in OPTIONAL_DEFAULTS:
            raise ValueError(f"unknown optimiser option {k!r}; options: {sorted(OPTIONAL_DEFAULTS)}")
        kind = type(OPTIONAL_DEFAULTS[k])
        want = "an integer" if kind is int else "a number"
        try:
            x = float(v)
            val = kind(x)
        except (TypeError, ValueError):
            raise ValueError(f"optimiser option {k} wants {want}, got {v!r}") from None
        if val != x:
            raise ValueError(f"optimiser option {k} wants {want}, got {v!r}")
        out.append((k, val))
    TrajOptConfig(**dict(out))  # its own range checks (action_hold >= 1, smooth_weight >= 0)
    return tuple((k, v) for k, v in out if v != OPTIONAL_DEFAULTS[k])


def _hashed_task(task, skill: str | None = None, generator: bool = True) -> dict:
    """``to_dict(task)`` as the config hash sees it.

    ``loss.contact_terms`` keeps only the tools in ``skill``'s contact term when a skill is given
    (another tool's term cannot change that skill's demos), and the key is left out when empty, so
    datasets made before the field existed keep their hash. ``generator=False`` leaves out the
    generator's parameters (:func:`demo_inputs_hash` counts the configuration by content instead).
    """
    d = to_dict(task)
    if not generator:
        d.pop("generator", None)
    terms = d["loss"].pop("contact_terms", [])
    if skill is not None:
        contact = set(task.skill(skill).contact)
        terms = [t for t in terms if t["tool"] in contact]
    if terms:
        d["loss"]["contact_terms"] = terms
    return d


def config_hash(task_name: str, profile: str, preset: str, iterations: int | None, horizon: int | None = None,
                skill_iterations=None, skill: str | None = None, generator: bool = True,
                options=(), skill_options=None) -> str:
    """SHA-256 (16 hex) of the task config, the profile, the horizon and the optimiser settings (seed excluded).

    ``skill_iterations`` (skill -> iterations) and ``skill_options`` (skill -> {field: value},
    :data:`~diffskill_ros.trajopt.config.OPTIONAL_DEFAULTS` fields) enter the hash only when
    non-empty, so datasets made without them keep their hash (and stay resumable); so does an
    optional optimiser field at its off value (``trajopt.config.hashed_settings``). ``options``:
    one skill's optional settings, applied to the optimiser settings hashed (a job's hash).
    ``skill``: the hash of the settings that one skill's demos depend on (:func:`_hashed_task`);
    None = the whole dataset's. ``generator=False``: without the task's generator parameters.
    """
    from diffskill_ros.config import PROFILES
    from diffskill_ros.tasks import load_task
    from diffskill_ros.trajopt.config import hashed_settings
    from diffskill_ros.trajopt.config import preset as make_preset
    task = load_task(task_name)
    kw = dict(options)
    if iterations is not None:
        kw["iterations"] = int(iterations)
    cfg = make_preset(preset, task, **kw)
    d = {"task": _hashed_task(task, skill, generator), "profile": to_dict(PROFILES[profile]), "horizon": horizon or task.horizon,
         "trajopt": hashed_settings(cfg)}
    if skill_iterations:
        d["skill_iterations"] = {k: int(v) for k, v in sorted(dict(skill_iterations).items())}
    per = {k: dict(pairs) for k, v in sorted(dict(skill_options or {}).items()) if (pairs := skill_option_pairs(v))}
    if per:
        d["skill_options"] = per
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def job_settings_hash(job: Job) -> str:
    """The config hash of a dataset made with this job's settings for every skill, counting only
    the contact terms of its own skill (``config_hash(skill=...)``); recorded in every demo."""
    return config_hash(job.task, job.profile, job.preset, job.iterations, job.horizon, skill=job.skill,
                       options=job.options)


def demo_inputs_hash(job: Job, conf=None) -> str:
    """Hash (16 hex) of everything a job's demo depends on, with its configuration by content.

    That is the skill's settings without the generator's parameters
    (``config_hash(skill=..., generator=False)``), the optimiser's seed and the configuration's
    ``Configuration.content_sha256``. Demos with equal hashes are the same demo (up to the host CPU's
    code generation), whatever generator parameters drew their configuration: a generator change
    that leaves a configuration's arrays alone (LiftSpread version 2 widened only the board inits)
    keeps its demos reusable. Recorded in every demo as ``extra['demo_inputs_hash']``.

    A chain job (``job.after``) counts its configuration as the base configuration plus the
    ``demo_inputs_hash`` of the demo it starts after in ``job.out`` (which fixes the chain start, up
    to the host CPU's code generation); a policy chain plus its ``after_policy_id``.

    Args:
        conf: the job's (base) configuration if already made (else it is generated, a few ms).
    """
    if conf is None:
        conf = job.configuration()
    settings = config_hash(job.task, job.profile, job.preset, job.iterations, job.horizon, skill=job.skill,
                           generator=False, options=job.options)
    parts = [settings, job.optimizer_seed(), conf.content_sha256()]
    if job.after_policy is not None:
        parts += ["after-policy", job.after, str(job.after_policy_id)]
    elif job.after is not None:
        from diffskill_ros.data.trajectory import read_meta
        prev = read_meta(Path(job.out) / job.after_filename)
        parts += ["after", job.after, str(prev.extra.get("demo_inputs_hash", ""))]
    key = json.dumps(parts)
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def get_env(task_name: str, profile: str):
    """This process's env for (task, profile), built on first use."""
    key = (task_name, profile)
    if key not in _ENVS:
        from diffskill_ros.sim.env import DoughEnv
        from diffskill_ros.tasks import load_task
        _ENVS[key] = DoughEnv(load_task(task_name), profile)
    return _ENVS[key]


def chain_configuration(env, job: Job, conf):
    """The configuration a chain job starts from: where ``job.after``'s demo leaves the dough.

    The earlier demo (``out/<after_filename>``) is replayed from its settled start, then the tools
    are teleported back to their start poses and the dough settles for the executor's zero steps,
    as ``planning.execute`` does between two skills of a plan. Its particles at rest are the new
    start (the solver's settle then runs from them, as from any configuration); the goal and the
    tools' start poses are the base configuration's.

    Args:
        env: the worker's env (it is reset and stepped).
        job: a job with ``after`` set.
        conf: the job's base configuration.

    Returns:
        (configuration, info): the chain start (stage ``'after_<skill>-><goal kind>'``) and
        {'after_file', 'after_replay_error_m', 'after_ni'}.

    Raises:
        FileNotFoundError: the earlier demo is not in ``job.out``.
        ValueError: it is another job's demo, or its replay ends more than
            :data:`MAX_REPLAY_ERROR_M` from its recording.
    """
    from dataclasses import replace

    from diffskill_ros.data.trajectory import read_trajectory
    from diffskill_ros.planning.config import ExecutorConfig
    from diffskill_ros.tasks.generators import STAGE_SEP
    from diffskill_ros.trajopt.optimizer import settle

    path = Path(job.out) / job.after_filename
    if not path.is_file():
        raise FileNotFoundError(f"{path}: the {job.after} demo this chain job starts after is missing; "
                                f"make it first (generate --tools {job.after})")
    prev = read_trajectory(path)
    m = prev.meta
    if (m.skill, m.split, m.config_index, m.seed) != (job.after, job.split, job.index, job.seed):
        raise ValueError(f"{path}: a demo of {m.skill} on {m.split}[{m.config_index}] seed {m.seed}, "
                         f"not {job.after} on {job.split}[{job.index}] seed {job.seed}")
    env.reset(conf)
    settle(env, int(m.extra.get("settle_steps", 0)))
    for a in prev.actions:
        env.step(a.astype(np.float64))
    err = float(np.abs(env.particles() - prev.particles[-1]).max())
    if not err <= MAX_REPLAY_ERROR_M:
        raise ValueError(f"{path}: its actions replayed here end {err:.4f} m from its recorded last frame "
                         f"(> {MAX_REPLAY_ERROR_M} m): it was made by other simulator code; remake it")
    env.reset_tools()
    settle(env, ExecutorConfig().zero_steps)
    x = np.array(env.particles(), np.float32)
    x.setflags(write=False)
    goal_kind = str(conf.stage).split(STAGE_SEP)[-1]
    chain = replace(conf, init_particles=x, stage=f"after_{job.after}{STAGE_SEP}{goal_kind}",
                    params={**dict(conf.params), "after": job.after_filename})
    return chain, {"after_file": job.after_filename, "after_replay_error_m": err,
                   "after_ni": float(m.normalized_improvement)}


def make_demo(job: Job, chash: str):
    """Optimise, replay and record one demonstration (nothing is written).

    Returns:
        ``data.trajectory.Trajectory``.
    """
    import torch

    from diffskill_ros.data.trajectory import Trajectory, TrajectoryMeta
    from diffskill_ros.losses import ShapeMetric
    from diffskill_ros.trajopt.optimizer import solve
    from diffskill_ros.trajopt.reset_motion import reset_motion

    t0 = time.perf_counter()
    env = get_env(job.task, job.profile)
    task = env.task
    conf = base = job.configuration()
    chain_info = {}
    if job.after_policy is not None:
        from diffskill_ros.generate.policy_chain import policy_chain_configuration
        conf, chain_info = policy_chain_configuration(env, job, base)
    elif job.after is not None:
        conf, chain_info = chain_configuration(env, job, base)
    cfg = trajopt_config(task, job)
    res = solve(env, conf, job.skill, cfg, horizon=job.horizon, desc=f"{job.split}[{job.index}]/{job.skill}")
    t_opt = time.perf_counter() - t0

    # Replay the best actions from the settled start, recording every step.
    metric = ShapeMetric(task.loss)
    metric.reset(env.particles(), np.array(conf.goal_particles), rng=cfg.seed)
    start_tools = env.tool_states()
    T = res.actions.shape[0]
    rgbs, depths, tstates, parts = [], [], [], []

    def record():
        rgb, depth = env.render()
        rgbs.append(rgb)
        depths.append(depth)
        tstates.append(env.tool_state_array())
        parts.append(env.particles())

    record()
    for t in range(T):
        env.step(res.actions[t].astype(np.float64))
        record()
    with torch.no_grad():
        emd = metric.distance_torch(torch.from_numpy(np.stack(parts))).numpy().astype(np.float32)
    ni = float((emd[0] - emd[-1]) / emd[0]) if emd[0] > 0 else float("nan")
    goal_rgb, goal_depth = env.goal_images()
    skill_tools = task.skill(job.skill).tools
    rm = reset_motion(env, list(skill_tools), start_tools)
    wall = time.perf_counter() - t0
    slices = task.action_slices()
    meta = TrajectoryMeta(
        task=task.name, skill=job.skill, skill_tools=tuple(skill_tools),
        action_tools=tuple(t.name for t in task.actuated_tools),
        action_slices={k: (int(s.start), int(s.stop)) for k, s in slices.items()},
        tool_names=tuple(t.name for t in task.tools), split=job.split, config_index=job.index, seed=job.seed,
        generator_version=GENERATOR_VERSION, sim_profile=job.profile, config_hash=chash,
        optimizer_loss=float(res.best_loss), normalized_improvement=ni, wall_time_s=float(wall),
        extra={"preset": job.preset, "iterations": int(res.iterations), "lr": cfg.lr, "schedule": cfg.schedule,
               "subsample": cfg.subsample, "step_stride": cfg.step_stride, "optimizer_seed": cfg.seed,
               "action_hold": int(cfg.action_hold), "smooth_weight": float(cfg.smooth_weight),
               "lift_restarts": int(cfg.lift_restarts), "side_restarts": int(cfg.side_restarts),
               "best_iteration": int(res.best_iteration), "restart": res.restart,
               "initial_loss": float(res.initial_loss), "optimizer_ni": float(res.normalized_improvement),
               "stage": conf.stage, "configuration_generator": conf.generator_version,
               "skill_config_hash": job_settings_hash(job), "demo_inputs_hash": demo_inputs_hash(job, base),
               "settle_steps": cfg.settle_steps, "reset_steps": int(rm.n_steps),
               "reset_converged": bool(rm.converged), "reset_diverged": bool(rm.diverged),
               "reset_frame_steps": rm.frame_steps.tolist(), **chain_info,
               "timings": {**{k: round(v, 3) for k, v in res.timings.items()}, "optimize_s": round(t_opt, 3),
                           "record_s": round(wall - t_opt, 3)}})
    return Trajectory(
        rgb=np.stack(rgbs).astype(np.uint8), depth=np.stack(depths).astype(np.float32),
        actions=res.actions.astype(np.float32), action_mask=res.mask.astype(np.float32),
        tool_states=np.stack(tstates).astype(np.float32), rewards=(-emd[1:]).astype(np.float32),
        emd=emd, goal_rgb=goal_rgb.astype(np.uint8), goal_depth=goal_depth.astype(np.float32),
        reset_rgb=rm.rgb, reset_depth=rm.depth, reset_tool_states=rm.tool_states, meta=meta,
        particles=np.stack(parts).astype(np.float32), goal_particles=np.asarray(conf.goal_particles, np.float32))


def run_job(job: Job, chash: str) -> dict:
    """Make, write (atomically) and record one demo; never raises (errors come back in the dict).

    Returns:
        {'file', 'ok', 'normalized_improvement', 'wall_time_s', 'error'}.
    """
    import torch  # here, not at import: ``generate --help`` should not load torch

    from diffskill_ros.data.manifest import record_trajectory
    from diffskill_ros.data.trajectory import write_trajectory

    old = torch.get_num_threads()
    if job.torch_threads:
        torch.set_num_threads(job.torch_threads)
    t0 = time.perf_counter()
    try:
        traj = make_demo(job, chash)
        path = Path(job.out) / job.filename
        sha = write_trajectory(path, traj)
        record_trajectory(job.out, job.filename, sha, traj.meta, traj.horizon)
        return {"file": job.filename, "ok": True, "normalized_improvement": traj.meta.normalized_improvement,
                "wall_time_s": time.perf_counter() - t0, "error": None, "pid": os.getpid()}
    except Exception as e:  # noqa: BLE001 - one bad job must not stop the dataset
        return {"file": job.filename, "ok": False, "normalized_improvement": float("nan"),
                "wall_time_s": time.perf_counter() - t0,
                "error": f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=4)}", "pid": os.getpid()}
    finally:
        torch.set_num_threads(old)
