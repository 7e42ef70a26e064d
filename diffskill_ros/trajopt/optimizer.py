"""Gradient-based trajectory optimisation through the differentiable simulator (reference section 3).

Adam over an open-loop (T, A) normalized action sequence (or its ceil(T / h) free rows, each held
for h steps: ``TrajOptConfig.action_hold``); after each step the actions are clamped to [-1, 1]
and multiplied by the skill's action mask; the lowest-loss iterate is kept. The objective may add
an action-smoothness term (``TrajOptConfig.smooth_weight``).
One iteration = a differentiable rollout (``DoughEnv.rollout``), the batched objective
(:class:`~diffskill_ros.trajopt.losses.SkillObjective`), and the backward pass, split so that the
loss's own backward (down to the particle states) and the simulator's backward are timed apart.

Typical use::

    env = DoughEnv(task, "cpu")
    res = solve(env, configuration, "spatula", TrajOptConfig.fast(task))
    res.actions   # (T, A) float32, the best iterate
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from diffskill_ros.losses import ShapeMetric
from diffskill_ros.sim.mpm import SimulationDiverged
from diffskill_ros.trajopt.config import LIFT_STEPS, TrajOptConfig
from diffskill_ros.trajopt.losses import SkillObjective


@dataclass
class TrajOptResult:
    """Outcome of one optimisation.

    Args:
        actions: (T, A) float32 best actions (already clamped and masked).
        mask: (A,) float32 action mask of the skill.
        best_loss: objective of ``actions``.
        best_iteration: iteration that produced them (0 = the initial actions).
        initial_loss: objective of the initial actions.
        normalized_improvement: (d0 - dT) / d0 of the best iterate's final state on the fixed
            evaluation subsample (d0 = the state the optimisation started from).
        losses, nis: per-iteration objective and normalized improvement.
        timings: wall seconds: 'forward' (simulation), 'backward' (simulation adjoint), 'loss'
            (objective forward + its backward to the states), 'metric', 'total'.
        restart: name of the winning initialisation.
        iterations: iterations run (all restarts).
    """

    actions: np.ndarray
    mask: np.ndarray
    best_loss: float
    best_iteration: int
    initial_loss: float
    normalized_improvement: float
    losses: list[float] = field(default_factory=list)
    nis: list[float] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    restart: str = "zeros"
    iterations: int = 0


def skill_tools(task, skill: str | None) -> tuple[str, ...]:
    """Names of the tools ``skill`` moves (``None`` = every actuated tool)."""
    return tuple(task.skill(skill).tools) if skill else tuple(t.name for t in task.actuated_tools)


def skill_mask(task, skill: str | None) -> np.ndarray:
    """(A,) float32: 1 on the action dims of the skill's tools (``None`` or 'all' = every tool)."""
    A = task.action_dim
    if skill is None:
        return np.ones(A, np.float32)
    tools = skill_tools(task, skill)
    m = np.zeros(A, np.float32)
    for name, sl in task.action_slices().items():
        if name in tools:
            m[sl] = 1.0
    return m


def settle(env, steps: int) -> None:
    """Run ``steps`` zero-action steps (the reference lets the scene settle for 10 before solving)."""
    zero = np.zeros(env.action_dim)
    for _ in range(int(steps)):
        env.step(zero)


def _tool_dims(task, skill: str | None, axis: str, option: str) -> list[int]:
    """Action indices of the skill's tools' ``axis`` action (e.g. 'y').

    Raises:
        ValueError: no tool of the skill has that action (``option`` would do nothing).
    """
    tools = skill_tools(task, skill)
    slices = task.action_slices()
    dims = [slices[t].start + task.tool(t).action.names.index(axis) for t in tools if axis in task.tool(t).action.names]
    if not dims:
        raise ValueError(f"{option}: no tool of {task.name}'s skill {skill or 'all'} ({list(tools)}) has a {axis!r} action")
    return dims


def _lift_inits(task, skill: str | None, T: int, n: int) -> list[tuple[str, np.ndarray]]:
    """``TrajOptConfig.lift_restarts``: n initialisations with the skill's tools' ``y`` action at +1
    for the first 10, 20, ... steps (at most T - 1), the rest zeros.

    Raises:
        ValueError: no tool of the skill has a ``y`` action (the option would do nothing).
    """
    dims = _tool_dims(task, skill, "y", "lift_restarts")
    inits = []
    # a short horizon caps the lifts at T - 1 steps: each length once
    for k in sorted({min(LIFT_STEPS * i, T - 1) for i in range(1, n + 1)}):
        a = np.zeros((T, task.action_dim), np.float32)
        a[:k, dims] = 1.0
        inits.append((f"lift{k}", a))
    return inits


def _side_inits(task, skill: str | None, T: int, n: int) -> list[tuple[str, np.ndarray]]:
    """``TrajOptConfig.side_restarts``: 2 n initialisations with the skill's tools' ``x`` action at
    -1 and at +1 for the first 10, 20, ... steps (at most T - 1), the rest zeros. The 10-step pair
    of a skill with the gripper is named as the reference's ('gripper_x-1', 'gripper_x+1').

    Raises:
        ValueError: no tool of the skill has an ``x`` action.
    """
    dims = _tool_dims(task, skill, "x", "side_restarts")
    tag = "_".join(t for t in skill_tools(task, skill) if "x" in task.tool(t).action.names)
    inits = []
    for k in sorted({min(LIFT_STEPS * i, T - 1) for i in range(1, n + 1)}):
        for sign, val in (("-", -1.0), ("+", 1.0)):
            a = np.zeros((T, task.action_dim), np.float32)
            a[:k, dims] = val
            inits.append((f"{tag}_x{sign}1" + ("" if k == LIFT_STEPS else f"_{k}"), a))
    return inits


def _restart_inits(task, configuration, skill: str | None, T: int, cfg: TrajOptConfig) -> list[tuple[str, np.ndarray]]:
    """Initial action sequences: zeros, the lift-first ones of ``cfg.lift_restarts``, the
    reference's CutRearrange restarts, and the sideways ones of ``cfg.side_restarts`` (each name once)."""
    A = task.action_dim
    inits = [("zeros", np.zeros((T, A), np.float32))]
    if cfg.lift_restarts:
        inits += _lift_inits(task, skill, T, int(cfg.lift_restarts))
    if cfg.restarts == "auto" and task.name == "CutRearrange" and configuration is not None:
        # Reference: init_v % 3 == 1 (the cut dough, whose next skill moves a piece with the gripper).
        tools = skill_tools(task, skill)
        if str(configuration.stage).startswith("cut->") and "gripper" in tools:
            gx = task.action_slices()["gripper"].start  # gripper x dim
            for name, val in (("gripper_x-1", -1.0), ("gripper_x+1", 1.0)):
                a = np.zeros((T, A), np.float32)
                a[:10, gx] = val
                inits.append((name, a))
    if cfg.side_restarts:
        have = {name for name, _ in inits}
        inits += [(name, a) for name, a in _side_inits(task, skill, T, int(cfg.side_restarts)) if name not in have]
    return inits


def optimize_actions(env, skill: str | None, cfg: TrajOptConfig, goal: np.ndarray | None = None,
                     init: np.ndarray | None = None, horizon: int | None = None,
                     metric: ShapeMetric | None = None, desc: str = "trajopt") -> TrajOptResult:
    """Optimise one action sequence from the env's current state (the env itself does not move).

    Args:
        env: a reset (and settled) ``DoughEnv``.
        skill: skill name (mask + contact tools from ``task.skill``); None = all tools, contact on
            the 'all' skill's tools if the task has one.
        cfg: optimiser settings.
        goal: (M, 3) goal particles (default: the episode's goal).
        init: (T, A) initial actions (default zeros).
        horizon: T (default ``task.horizon``).
        metric: normalized-improvement metric (default: a fresh ShapeMetric reset on the current
            particles with ``cfg.seed``).
        desc: progress-bar label.

    Returns:
        :class:`TrajOptResult`.
    """
    from tqdm import tqdm

    task = env.task
    T = int(horizon or task.horizon)
    goal = env.goal_particles() if goal is None else goal
    if goal is None:
        raise ValueError("no goal: reset the env with a configuration or pass goal=")
    goal = np.array(goal, np.float32)  # a writable copy (configuration arrays are read-only)
    if skill is None:
        names = [s.name for s in task.skills]
        contact = task.skill("all").contact if "all" in names else ()
    else:
        contact = task.skill(skill).contact
    mask_np = skill_mask(task, skill)
    # Tools this skill does not move: their poses need neither torch ops nor gradients (their
    # action entries stay 0 under the mask, so the other entries' gradients are unchanged).
    still = frozenset(name for name, sl in task.action_slices().items() if not mask_np[sl].any())
    start = env.particle_state()
    dtype = start.x.dtype
    obj = SkillObjective(task, goal, contact, cfg.subsample, cfg.step_stride, dtype)
    if metric is None:
        metric = ShapeMetric(task.loss)
        metric.reset(start.x.numpy(), goal, rng=cfg.seed)
    rng = np.random.default_rng([cfg.seed, 7])
    old_threads = torch.get_num_threads()
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)

    mask = torch.from_numpy(mask_np).to(torch.float64)
    a0 = np.zeros((T, task.action_dim), np.float32) if init is None else np.asarray(init, np.float32)
    hold = int(cfg.action_hold)
    # The free rows: row j drives steps j*hold .. j*hold + hold - 1 (see TrajOptConfig.action_hold).
    b = torch.tensor(a0[::hold], dtype=torch.float64).clamp(-1, 1).mul(mask).requires_grad_(True)

    def expand(rows: torch.Tensor) -> torch.Tensor:
        """(ceil(T / hold), A) free rows -> (T, A) per-step actions."""
        return rows if hold == 1 else rows.repeat_interleave(hold, dim=0)[:T]
    rest = torch.zeros((cfg.rest_steps, task.action_dim), dtype=torch.float64)  # see TrajOptConfig.rest_steps
    opt = torch.optim.Adam([b], lr=cfg.lr, betas=cfg.betas)
    K = cfg.iterations
    tm = dict(forward=0.0, backward=0.0, loss=0.0, metric=0.0, total=0.0)
    losses: list[float] = []
    nis: list[float] = []
    best = (math.inf, 0, b.detach().clone(), float("nan"))  # (key, iteration, free rows, NI)
    t_start = time.perf_counter()
    bar = tqdm(total=K + 1, desc=desc, disable=not cfg.progress, leave=False, dynamic_ncols=True)
    lr_scale = 1.0
    try:
        for it in range(K + 1):  # iteration K only evaluates the last update
            if cfg.schedule == "cosine" and K > 0:
                lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * min(it, K) / K))
            else:
                lr = cfg.lr
            for g in opt.param_groups:
                g["lr"] = lr * lr_scale
            t0 = time.perf_counter()
            a = expand(b)
            try:
                states, tools = env.rollout(torch.cat([a, rest]) if cfg.rest_steps else a, state=start, still=still)
            except SimulationDiverged:
                # Back off: return to the best iterate with half the step size.
                lr_scale *= 0.5
                with torch.no_grad():
                    b.copy_(best[2])
                losses.append(float("nan"))
                nis.append(float("nan"))
                bar.update(1)
                continue
            t1 = time.perf_counter()
            xs = [s.x.detach().requires_grad_(True) for s in states]
            v_last = states[-1].v.detach().requires_grad_(True)
            idx, gidx = obj.draw(xs[0].shape[0], rng)
            parts = obj(xs, v_last, tools, idx, gidx)
            if it < K:
                opt.zero_grad()
                parts.total.backward(retain_graph=True)
            smooth = None
            if cfg.smooth_weight > 0:
                smooth = cfg.smooth_weight * (a[1:] - a[:-1]).pow(2).sum()
            t2 = time.perf_counter()
            ni = metric.normalized_improvement(xs[-1].detach().to(torch.float32).numpy())
            t3 = time.perf_counter()
            loss = float(parts.total.detach()) + (0.0 if smooth is None else float(smooth.detach()))
            losses.append(loss)
            nis.append(ni)
            key = -ni if cfg.select == "metric" else loss
            if key < best[0]:
                best = (key, it, b.detach().clone(), ni)
            if it < K:
                outs, grads = [], []
                for s, x in zip(states[1:], xs[1:]):
                    if x.grad is not None:
                        outs.append(s.x)
                        grads.append(x.grad)
                if v_last.grad is not None:
                    outs.append(states[-1].v)
                    grads.append(v_last.grad)
                if smooth is not None:  # one backward pass: ``a``'s graph is shared with the rollout's
                    outs.append(smooth)
                    grads.append(torch.ones_like(smooth))
                torch.autograd.backward(outs, grads)
                if b.grad is not None:
                    b.grad.nan_to_num_(0.0, 0.0, 0.0)
                opt.step()
                with torch.no_grad():
                    b.clamp_(-1.0, 1.0).mul_(mask)
            t4 = time.perf_counter()
            tm["forward"] += t1 - t0
            tm["loss"] += t2 - t1
            tm["metric"] += t3 - t2
            tm["backward"] += t4 - t3
            bar.set_postfix(loss=f"{loss:.4g}", ni=f"{ni:.3f}", best=f"{best[3]:.3f}")
            bar.update(1)
    finally:
        bar.close()
        if cfg.torch_threads:
            torch.set_num_threads(old_threads)
    tm["total"] = time.perf_counter() - t_start
    finite = [l for l in losses if math.isfinite(l)]
    best_loss = losses[best[1]] if best[1] < len(losses) else math.inf
    return TrajOptResult(actions=expand(best[2]).numpy().astype(np.float32), mask=mask_np, best_loss=float(best_loss),
                         best_iteration=int(best[1]), initial_loss=float(finite[0]) if finite else math.inf,
                         normalized_improvement=float(best[3]), losses=losses, nis=nis, timings=tm,
                         iterations=K)


def solve(env, configuration, skill: str | None, cfg: TrajOptConfig, horizon: int | None = None,
          desc: str | None = None) -> TrajOptResult:
    """Reset the env to ``configuration``, settle it, and optimise (with the reference's restarts).

    The env is left at the settled start state (ready for replaying the result).

    Args:
        env: a ``DoughEnv`` of the configuration's task.
        configuration: a ``tasks.generators.Configuration``.
        skill: skill name, or None for all tools.
        cfg: optimiser settings.
        horizon: T (default ``task.horizon``).
        desc: progress-bar label.

    Returns:
        The best :class:`TrajOptResult` over the restarts (largest relative loss drop).
    """
    env.reset(configuration)
    settle(env, cfg.settle_steps)
    task = env.task
    T = int(horizon or task.horizon)
    metric = ShapeMetric(task.loss)
    metric.reset(env.particles(), np.array(configuration.goal_particles), rng=cfg.seed)
    best: TrajOptResult | None = None
    best_drop = -math.inf
    iterations = 0
    timings: dict[str, float] = {}
    for name, init in _restart_inits(task, configuration, skill, T, cfg):
        r = optimize_actions(env, skill, cfg, init=init, horizon=T, metric=metric,
                             desc=desc or f"{task.name}/{skill or 'all'}/{name}")
        r.restart = name
        iterations += r.iterations
        for k, v in r.timings.items():
            timings[k] = timings.get(k, 0.0) + v
        # The reference's CutRearrange rule: the largest relative loss drop. Lift and side restarts
        # start from other losses than zeros (a lifted dough is far from a flat goal; a sideways
        # start inflates the drop: one_moved demo 5 took x+1 at NI 0.76 over zeros' 0.83), so
        # there the lowest objective wins: every restart minimises the same one.
        lowest = cfg.lift_restarts or cfg.side_restarts
        drop = -r.best_loss if lowest else (r.initial_loss - r.best_loss) / max(abs(r.initial_loss), 1e-12)
        if best is None or drop > best_drop:
            best, best_drop = r, drop
    assert best is not None
    best.iterations, best.timings = iterations, timings
    return best
