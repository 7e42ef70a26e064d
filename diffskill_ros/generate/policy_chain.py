"""Chain starts made by a trained plan's first skill (``generate --after SKILL --after-policy MODELS``).

A demo chain (:func:`~diffskill_ros.generate.jobs.chain_configuration`) starts the next skill
where the earlier skill's *demo* left the dough. At evaluation the next skill starts where the
earlier skill's *policy* left it, toward a planned subgoal, and those states are not the demos'
(LiftSpread: the pin adds 0.056 NI after the spatula's policy, its demos add ~0.2 after the
spatula's demos; docs/RESULTS.md session 29). A policy chain closes that gap the DAgger way: the
chain start is what the models' own plan gives, exactly as ``evaluate --method diffskill`` runs it:

1. reset the env to the configuration and render the observation and the goal;
2. plan the sequence (earlier skill, skill, ..., skill) of the task's horizon with the models'
   planner settings (``planner.json``) and the job's budget of seeds and iterations;
3. execute the plan's first skill toward its decoded subgoal with the executor's settings
   (``planning.config.ExecutorConfig``: up to T policy steps, the tools reset, the zero steps).

Several earlier skills (``--after knife+gripper``) plan (knife, gripper, skill, ...) and execute
the first two, each toward its subgoal: the start of a plan's third skill (CutRearrange's second
gripper skill, whose demos otherwise start after a generated first move, docs/RESULTS.md session 38).

The dough at rest after that is the new start; goal and tool start poses stay the
configuration's. The file name carries an id of the models and planner budget
(``<split>_<index>_<skill>-after-<earlier>-policy-<id>.npz``), so datasets can gather the chain
demos of several rounds of models side by side.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

#: skill part of a policy chain demo's file name: ``<skill>-after-<earlier><POLICY_TAG><id>``.
POLICY_TAG = "-policy-"

_MODELS: dict[str, Any] = {}  # models directory -> loaded models, per worker process


def policy_id(models_dir: str | Path, n_seeds: int, iterations: int) -> str:
    """8 hex of the models' weights (checkpoint.json's SHA-256s of the VAE and skills), their
    ``planner.json`` and the planner budget: what fixes a policy chain's start.

    Raises:
        CheckpointError: ``models_dir`` has no readable checkpoint with VAE and skills weights.
    """
    from diffskill_ros.models.checkpoint import CheckpointError, read_checkpoint_info
    from diffskill_ros.planning.config import PLANNER_JSON

    d = Path(models_dir)
    weights = read_checkpoint_info(d).get("weights", {})
    missing = [p for p in ("vae", "skills") if p not in weights]
    if missing:
        raise CheckpointError(f"{d}: no {missing} weights; a policy chain needs trained skills")
    planner = json.loads((d / PLANNER_JSON).read_text()) if (d / PLANNER_JSON).is_file() else {}
    key = json.dumps({"weights": {p: weights[p] for p in ("vae", "skills")}, "planner": planner,
                      "budget": [int(n_seeds), int(iterations)]}, sort_keys=True)
    return hashlib.sha256(key.encode()).hexdigest()[:8]


def split_chain_name(skill_part: str) -> tuple[str, str | None, str | None]:
    """``'rolling_pin-after-spatula-policy-1a2b3c4d'`` -> ('rolling_pin', 'spatula', '1a2b3c4d');
    a demo chain's ``'rolling_pin-after-spatula'`` -> (..., 'spatula', None); a plain skill ->
    (skill, None, None). A goal stage's ``-to-<stage>`` suffix is dropped."""
    from diffskill_ros.generate.jobs import AFTER_SEP, GOAL_SEP
    skill_part = skill_part.split(GOAL_SEP, 1)[0]
    if AFTER_SEP not in skill_part:
        return skill_part, None, None
    skill, rest = skill_part.split(AFTER_SEP, 1)
    after, _, pid = rest.partition(POLICY_TAG)
    return skill, after, pid or None


def _models(models_dir: str):
    if models_dir not in _MODELS:
        from diffskill_ros.models.checkpoint import load_skill_models
        models = load_skill_models(models_dir, parts=("vae", "skills"))
        models.eval()
        _MODELS[models_dir] = models
    return _MODELS[models_dir]


def policy_chain_configuration(env, job, conf) -> tuple[Any, dict[str, Any]]:
    """The configuration a policy chain job starts from (module docstring).

    Args:
        env: the worker's env (it is reset and stepped).
        job: a :class:`~diffskill_ros.generate.jobs.Job` with ``after`` and ``after_policy`` set.
        conf: the job's base configuration.

    Returns:
        (configuration, info): the chain start (stage ``'after_<earlier>-><goal kind>'``) and
        {'after_policy', 'after_policy_id', 'after_plan', 'after_ni' (the first skill's NI at the
        chain start), 'after_plan_score', 'after_policy_steps'}.

    Raises:
        ValueError: the models have no policy for the earlier skill's or this skill's tool, or
            they are not the ones ``job.after_policy_id`` names (retrained since the jobs were planned).
    """
    import dataclasses

    import torch

    from diffskill_ros.losses import ShapeMetric
    from diffskill_ros.planning.config import ExecutorConfig, bundle_auto, resolve_for_run
    from diffskill_ros.planning.execute import SkillExecutor, execute_plan, models_policy
    from diffskill_ros.planning.search import plan_goal_images, plan_with_models
    from diffskill_ros.tasks.generators import STAGE_SEP

    task = env.task
    n_seeds, iterations = job.after_plan
    pid = policy_id(job.after_policy, n_seeds, iterations)
    if pid != job.after_policy_id:
        raise ValueError(f"{job.after_policy}: its models are {pid}, not the {job.after_policy_id} this job was "
                         f"planned with (retrained meanwhile?); run generate again")
    models = _models(str(job.after_policy))
    names = tuple(models.config.action_tools)

    def tool_id(skill: str) -> int:
        tools = task.skill(skill).tools
        if len(tools) != 1 or tools[0] not in names:
            raise ValueError(f"{job.after_policy}: no policy for skill {skill!r} (tools {list(tools)}; "
                             f"the models have {list(names)})")
        return names.index(tools[0])

    from diffskill_ros.generate.jobs import AFTER_JOIN
    earlier = job.after.split(AFTER_JOIN)
    H = task.num_stages
    if len(earlier) >= H:
        raise ValueError(f"after={job.after!r}: {len(earlier)} earlier skills leave no step of {task.name}'s "
                         f"{H}-skill plan to {job.skill}")
    n = len(earlier)
    seq = tuple(tool_id(k) for k in earlier) + (tool_id(job.skill),) * (H - n)
    cfg = resolve_for_run(dataclasses.replace(bundle_auto(), horizon=H, n_seeds=int(n_seeds),
                                              iterations=int(iterations)), job.after_policy)
    env.reset(conf)
    goal = env.goal_images()

    def observe(rgb, depth):
        return models.observation(rgb, depth)[None]

    with torch.no_grad():
        obs, goal_obs = observe(*env.render()), observe(*goal)
    res = plan_with_models(models, obs, goal_obs, cfg, [seq])
    rgb, depth = plan_goal_images(models, res.latents, goal, cfg)
    ex = SkillExecutor(models_policy(models), list(seq[:n]), [observe(rgb[i], depth[i]) for i in range(n)],
                       env.action_dim, ExecutorConfig())
    trace = execute_plan(env, ex, observe, record=False)
    x = np.array(env.particles(), np.float32)
    x.setflags(write=False)
    metric = ShapeMetric(task.loss)
    metric.reset(np.asarray(conf.init_particles), np.asarray(conf.goal_particles), rng=0)
    goal_kind = str(conf.stage).split(STAGE_SEP)[-1]
    chain = dataclasses.replace(conf, init_particles=x, stage=f"after_{job.after}{STAGE_SEP}{goal_kind}",
                                params={**dict(conf.params), "after_policy": pid})
    return chain, {"after_policy": str(job.after_policy), "after_policy_id": pid, "after_plan": [n_seeds, iterations],
                   "after_ni": float(metric.normalized_improvement(x)), "after_plan_score": float(res.score),
                   "after_policy_steps": int(sum(trace.skill_steps[:n]))}
