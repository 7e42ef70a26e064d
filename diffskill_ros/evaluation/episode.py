"""One evaluation episode per method, in process (the ROS path lives in ``ros_tools.episode``)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from diffskill_ros.evaluation.config import EvalConfig
from diffskill_ros.losses import ShapeMetric, success
from diffskill_ros.planning import (ExecutorConfig, SkillExecutor, execute_plan, models_monitor, models_policy,
                                    plan_goal_images, plan_with_models)
from diffskill_ros.planning.execute import ExecutionTrace, Frame


@dataclass
class Episode:
    """Result of one episode.

    Args:
        index: configuration index; stage: its '<init>-><goal>' kind.
        method: the method.
        plan: plan summary (tool names, scores, per-sequence planning time, ...) or None.
        subgoals: (rgb (H, h, w, 3) uint8, depth (H, h, w) m) decoded subgoals, or None.
        goal: (rgb, depth) goal images; frames: recorded frames (index 0 = start).
        ni: frame index -> normalized improvement at that frame.
        final_ni: normalized improvement at the end; success: final_ni >= threshold.
        wall_s: episode wall time, seconds; extra: method-specific figures.
        goal_centroid: (3,) the goal particles' centroid, m (simulator frame), or None.
    """

    index: int
    stage: str
    method: str
    plan: dict[str, Any] | None
    subgoals: tuple[np.ndarray, np.ndarray] | None
    goal: tuple[np.ndarray, np.ndarray]
    frames: list[Frame]
    ni: dict[int, float]
    final_ni: float
    success: bool
    wall_s: float
    extra: dict[str, Any] = field(default_factory=dict)
    goal_centroid: tuple[float, float, float] | None = None

    def _skill_end_frames(self) -> list[int]:
        """Frame indices where each skill ends (the frame before its tool reset), then the last frame
        unless a reset ends the episode."""
        ends = [i - 1 for i in range(1, len(self.frames)) if self.frames[i].kind == "reset_tools"]
        last = len(self.frames) - 1
        return ends if ends and ends[-1] == last else ends + [last]

    def _centroid(self, k: int) -> list[float]:
        """The dough's centroid (x, y, z) in frame ``k``, m."""
        return [float(v) for v in np.asarray(self.frames[k].particles, dtype=np.float64).mean(0)]

    def skill_end_centroids(self) -> list[list[float]]:
        """The dough's centroid (x, y, z), m, where each skill ends, then at the end (as :meth:`skill_end_ni`):
        with ``goal_centroid`` it says where a skill put the dough, not only how well (evaluation.placement)."""
        return [self._centroid(k) for k in self._skill_end_frames()]

    def centroid_curve(self) -> dict[str, list[float]]:
        """The dough's centroid (x, y, z), m, at the frames where the metric was evaluated (the keys
        of ``ni_curve``): where the dough drifts between skill ends (LiftSpread's sphere rolls in z
        while carried and after the spatula lets go; docs/RESULTS.md, session 46)."""
        return {str(k): self._centroid(k) for k in sorted(self.ni)}

    def skill_end_ni(self) -> list[float]:
        """Normalized improvement where each skill ends (the frame before its tool reset), then at the end."""
        return [self.ni[k] for k in self._skill_end_frames()[:-1] if k in self.ni] + [self.final_ni]

    def summary(self) -> dict[str, Any]:
        """JSON-ready per-configuration row."""
        return {"index": self.index, "stage": self.stage, "method": self.method, "normalized_improvement": self.final_ni,
                "success": self.success, "steps": sum(f.kind in ("act", "zero") for f in self.frames),
                "plan": self.plan, "ni_curve": {str(k): v for k, v in sorted(self.ni.items())},
                "ni_after_skill": self.skill_end_ni(), "centroid_after_skill": self.skill_end_centroids(),
                "centroid_curve": self.centroid_curve(),
                "goal_centroid": None if self.goal_centroid is None else [float(v) for v in self.goal_centroid],
                "wall_s": self.wall_s, **self.extra}


def goal_centroid(configuration) -> tuple[float, float, float]:
    """(3,) centroid of a configuration's goal particles, m."""
    return tuple(float(v) for v in np.asarray(configuration.goal_particles, dtype=np.float64).mean(0))


def ni_frames(frames: list[Frame], every: int) -> list[int]:
    """Frame indices where the metric is evaluated: start, every ``every`` steps, skill ends, the last."""
    keep = {0, len(frames) - 1}
    keep |= {i for i in range(len(frames)) if i % every == 0}
    keep |= {i - 1 for i in range(1, len(frames)) if frames[i].kind == "reset_tools"}
    return sorted(k for k in keep if 0 <= k < len(frames))


def score_frames(task, configuration, frames: list[Frame], cfg: EvalConfig) -> tuple[dict[int, float], float]:
    """Normalized improvement at :func:`ni_frames`, on the task's ShapeMetric fixed at the start state.

    d_0 is the distance of the configuration's initial particles (the same in process and through
    ROS); the subsamples are drawn with ``cfg.metric_seed``.
    """
    metric = ShapeMetric(task.loss)
    metric.reset(np.asarray(configuration.init_particles), np.asarray(configuration.goal_particles),
                 rng=cfg.metric_seed)
    ni = {i: metric.normalized_improvement(frames[i].particles) for i in ni_frames(frames, cfg.ni_every)}
    return ni, ni[len(frames) - 1]


def plan_summary(plan, names: tuple[str, ...]) -> dict[str, Any]:
    """JSON-ready summary of a :class:`~diffskill_ros.planning.PlanResult` (``/plan`` carries the same)."""
    return plan.summary(names)


def check_reused_plan(plan: Any, H: int, K: int, D: int) -> tuple[list[int], torch.Tensor]:
    """(tool ids, latents (H, D) float32) of an earlier episode's ``plan`` row.

    Raises:
        ValueError: not a plan of H skills over K tools with finite D-dim latents (a hand-edited
            or foreign file): the caller plans afresh.
    """
    try:
        tools = [int(k) for k in plan["tool_ids"]]
        latents = torch.tensor(plan["latents"], dtype=torch.float32)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"not a plan row: {exc!r}") from None
    if len(tools) != H or not all(0 <= k < K for k in tools):
        raise ValueError(f"tool_ids {tools} is not {H} tools in [0, {K})")
    if latents.shape != (H, D) or not bool(torch.isfinite(latents).all()):
        raise ValueError(f"latents of shape {tuple(latents.shape)} (want ({H}, {D}), finite)")
    return tools, latents


def oracle_sequence(task, names: tuple[str, ...], H: int) -> tuple[int, ...]:
    """direct_execution_oracle's tool sequence: one stage per skill in the task YAML's order, the
    last skill repeated for the stages after it (CutRearrange: knife, gripper, gripper, one cut
    and then a move per piece). Indices into ``names``."""
    order = [s.name for s in task.skills if s.name in names]
    return tuple(names.index(order[min(i, len(order) - 1)]) for i in range(H))


class EpisodeRunner:
    """Runs episodes of one method in process (one env, one set of models).

    Args:
        cfg: the evaluation settings.
        task: the TaskConfig.
        env: a ``DoughEnv`` of the task (reset per episode).
        models: the task's :class:`~diffskill_ros.models.SkillModels` (None for the oracle).
    """

    def __init__(self, cfg: EvalConfig, task, env, models) -> None:
        self.cfg, self.task, self.env, self.models = cfg, task, env, models
        self.H = cfg.planner.horizon or task.num_stages
        self.names = tuple(models.config.action_tools) if models is not None else tuple(
            t.name for t in task.actuated_tools)
        self._rl = None

    # ------------------------------------------------------------------ helpers
    def observe(self, rgb: np.ndarray, depth: np.ndarray) -> torch.Tensor:
        """Images -> the models' normalised observation (1, 4, H, W)."""
        return self.models.observation(rgb, depth)[None]

    def tool_sequence(self, index: int) -> tuple[int, ...]:
        """The tool sequence of the sequence-fixing methods for configuration ``index``."""
        K, m = len(self.names), self.cfg.method
        if m == "single_tool_a":
            return (0,) * self.H
        if m == "single_tool_b":
            return (min(1, K - 1),) * self.H
        if m in ("direct_execution_oracle", "oracle_sequence_planning"):
            return oracle_sequence(self.task, self.names, self.H)
        rng = np.random.default_rng([self.cfg.seed, index, 7])
        return tuple(int(k) for k in rng.integers(0, K, self.H))

    # ------------------------------------------------------------------ methods
    def run(self, configuration, reuse_plan: dict[str, Any] | None = None) -> Episode:
        """One episode of ``cfg.method`` on ``configuration``.

        Args:
            configuration: the task configuration.
            reuse_plan: a planning method's earlier plan for it (a row's ``plan``, checked by
                :func:`check_reused_plan`) to execute instead of planning again.
        """
        t0 = time.perf_counter()
        env, cfg = self.env, self.cfg
        env.reset(configuration)
        goal = env.goal_images()
        m = cfg.method
        plan = subgoals = monitor = None
        extra: dict[str, Any] = {}
        if m == "trajopt_oracle":
            frames, extra = self._oracle(configuration)
        elif m in ("sac", "td3"):
            frames = self._rl_episode(goal)
        else:
            rgb, depth = env.render()
            obs, goal_obs = self.observe(rgb, depth), self.observe(*goal)
            ecfg = cfg.executor
            if m == "bc":
                policy = lambda tool, o, g: self._bc(o, g)  # noqa: E731
                tools, goals = [0], [goal_obs]
                ecfg = ExecutorConfig(ecfg.max_steps * self.H, ecfg.zero_steps, ecfg.done_threshold)  # one skill
            elif m.startswith("direct_execution"):
                policy, tools, goals = models_policy(self.models), list(self.tool_sequence(configuration.index)), \
                    [goal_obs] * self.H
                ecfg = replace(ecfg, stop_ratio=0.0)  # no plan to monitor
            else:
                if reuse_plan is None:
                    seqs = None if m == "diffskill" else [self.tool_sequence(configuration.index)]
                    res = plan_with_models(self.models, obs, goal_obs, _with_horizon(cfg.planner, self.H), seqs)
                    plan, tools, latents = plan_summary(res, self.names), list(res.tools), res.latents
                else:
                    plan = reuse_plan
                    tools, latents = check_reused_plan(plan, self.H, len(self.names), self.models.config.vae.latent_dim)
                subgoals = plan_goal_images(self.models, latents, goal, cfg.planner)
                policy = models_policy(self.models)
                goals = [self.observe(subgoals[0][i], subgoals[1][i]) for i in range(self.H)]
                monitor = models_monitor(self.models, *ecfg.skills_of(tools, goals), goal_obs, cfg.planner)
            if plan is None:
                plan = {"skills": [self.names[k] for k in tools] if m != "bc" else ["bc"], "tool_ids": tools}
            ex = SkillExecutor(policy, tools, goals, env.action_dim, ecfg, monitor)
            trace: ExecutionTrace = execute_plan(env, ex, self.observe)
            frames = trace.frames
            extra = {"skill_steps": trace.skill_steps,
                     "policy_ms_per_step": float(np.median(trace.inference_ms)) if trace.inference_ms else None}
            if monitor is not None:
                extra |= {"monitor": trace.monitor_log, "stopped_before_skill": trace.stopped_before}
        ni, final = score_frames(self.task, configuration, frames, cfg)
        return Episode(configuration.index, configuration.stage, m, plan, subgoals, goal, frames, ni, final,
                       success(self.task, final), time.perf_counter() - t0, extra,
                       goal_centroid=goal_centroid(configuration))

    def _bc(self, obs: torch.Tensor, goal: torch.Tensor) -> tuple[np.ndarray, float]:
        a, done = self.models.act_bc(obs, goal)
        return a[0].double().numpy(), float(done[0])

    def _oracle(self, configuration) -> tuple[list[Frame], dict[str, Any]]:
        try:
            from diffskill_ros.trajopt import trajopt_oracle
        except ImportError as exc:  # pragma: no cover - depends on the trajopt package being present
            raise RuntimeError(f"trajopt_oracle needs diffskill_ros.trajopt.trajopt_oracle ({exc})") from exc
        env = self.env
        start = Frame(*env.render(), env.particles(), -1, "start")
        from diffskill_ros.trajopt.config import preset
        n = self.cfg.oracle_iterations
        budget = preset(self.cfg.oracle_preset, self.task, **({} if n is None else {"iterations": int(n)}))
        actions, oracle_ni = trajopt_oracle(env, configuration, budget)
        end = Frame(*env.render(), env.particles(), 0, "act")
        return [start, end], {"oracle_own_ni": float(oracle_ni), "oracle_steps": int(len(actions))}

    def _rl_episode(self, goal: tuple[np.ndarray, np.ndarray]) -> list[Frame]:
        if self._rl is None:
            try:
                from diffskill_ros.rl import load_rl_policy
            except ImportError as exc:  # pragma: no cover
                raise RuntimeError(f"{self.cfg.method} needs diffskill_ros.rl.load_rl_policy ({exc})") from exc
            run = self.cfg.rl_run or str(self.cfg.models_dir() / self.cfg.method)
            self._rl = load_rl_policy(run)
        env = self.env
        rgb, depth = env.render()
        frames = [Frame(rgb, depth, env.particles(), -1, "start")]
        for _ in range(self.cfg.executor.max_steps * self.H):
            env.step(np.asarray(self._rl(self._rl.observation(rgb, depth, *goal)), np.float64))
            rgb, depth = env.render()
            frames.append(Frame(rgb, depth, env.particles(), 0, "act"))
        return frames


def _with_horizon(p, H: int):
    import dataclasses
    return dataclasses.replace(p, horizon=H)
