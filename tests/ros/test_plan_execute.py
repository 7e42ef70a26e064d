"""Tiny models end to end through sim_node + planner_node + policy_node in lockstep == in process."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from ros_helpers import SIM_START_TIMEOUT  # noqa: E402
from test_evaluate import tiny_config, train_tiny_models  # noqa: E402

from diffskill_ros.evaluation.episode import EpisodeRunner, score_frames  # noqa: E402


def test_ros_lockstep_matches_in_process(ros_domain, tmp_path):
    from ros_tools.episode import run_episode

    from diffskill_ros.models import load_skill_models
    from diffskill_ros.sim.env import DoughEnv
    from diffskill_ros.tasks import load_task
    from diffskill_ros.tasks.generators import make_configuration

    torch.set_num_threads(1)
    models_dir = train_tiny_models(tmp_path)
    cfg = tiny_config(models_dir, tmp_path / "eval")
    task = load_task(cfg.task)
    conf = make_configuration(task, cfg.split, 0, cfg.seed, profile=cfg.profile)
    local = EpisodeRunner(cfg, task, DoughEnv(task, cfg.profile), load_skill_models(models_dir)).run(conf)

    # Each wait (node start-up, execution) may last as long as a sim_node's cold compile.
    frames, plan, subgoals, goal, _ = run_episode(cfg, 0, timeout=max(240.0, SIM_START_TIMEOUT), domain=ros_domain)
    ni, final = score_frames(task, conf, frames, cfg)

    assert plan["skills"] == local.plan["skills"] and plan["plan_id"] == 1
    np.testing.assert_allclose(plan["latents"], local.plan["latents"], rtol=0, atol=1e-6)
    assert np.array_equal(subgoals[0], local.subgoals[0]) and np.allclose(subgoals[1], local.subgoals[1], atol=1e-6)
    assert np.array_equal(goal[0], local.goal[0])
    assert len(frames) == len(local.frames), [f.kind for f in frames]
    assert [f.kind == "reset_tools" for f in frames] == [f.kind == "reset_tools" for f in local.frames]
    assert np.array_equal(frames[0].rgb, local.frames[0].rgb)
    np.testing.assert_allclose(frames[-1].particles, local.frames[-1].particles, rtol=0, atol=1e-6)
    assert abs(final - local.final_ni) < 1e-6, (final, local.final_ni)

    # The plan monitor (a ratio this small always prefers stopping) ends the plan before its second
    # skill in both paths: policy_node scores it from the goal images and the plan's score settings.
    stop_cfg = dataclasses.replace(cfg, executor=dataclasses.replace(cfg.executor, stop_ratio=1e-12))
    local_stop = EpisodeRunner(stop_cfg, task, DoughEnv(task, cfg.profile), load_skill_models(models_dir)).run(conf)
    assert local_stop.extra["stopped_before_skill"] == 1 and len(local_stop.frames) < len(local.frames)
    frames, plan, _, _, _ = run_episode(stop_cfg, 0, timeout=max(240.0, SIM_START_TIMEOUT), domain=ros_domain)
    assert plan["score_settings"] == {"feasibility_floor": 0.01, "reward_scale": 10.0}
    assert len(frames) == len(local_stop.frames), [f.kind for f in frames]
    np.testing.assert_allclose(frames[-1].particles, local_stop.frames[-1].particles, rtol=0, atol=1e-6)
