"""Planner and skill-execution settings (frozen; reference section 5 numbers unless noted)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

#: planner loss choices ('auto': the run directory's ``planner.json``, see :func:`resolve_for_run`).
OBJECTIVES = ("product", "log", "auto")
#: the file in a run directory naming the planner (and execution) settings its models were validated with.
PLANNER_JSON = "planner.json"
#: where the planner's seeds and ball live ('auto': the run directory's ``planner.json``).
LATENT_PRIORS = ("standard", "data", "auto")
#: what a plan's last skill is given as its goal image (``PlannerConfig.last_subgoal``; 'auto':
#: the run directory's ``planner.json``, else 'decoded').
LAST_SUBGOALS = ("decoded", "goal", "goal_decoded", "auto")
#: ``PlannerConfig.reward_scale`` 'auto': the run directory's ``planner.json``, else 10.
REWARD_SCALE_AUTO = -1.0
#: ``PlannerConfig.rerank`` 'auto': the run directory's ``planner.json``, else 0.
RERANK_AUTO = -1
#: ``ExecutorConfig.repeat_last`` 'auto': the run directory's ``planner.json``, else 0.
REPEAT_AUTO = -1
#: the settings ``planner.json`` may name, with their valid values there (rerank, repeat_last: an
#: int >= 0; reward_scale: a number >= 0); repeat_last is an ExecutorConfig field, the others
#: PlannerConfig's.
BUNDLE_SETTINGS = {"objective": ("product", "log"), "latent_prior": ("standard", "data"), "rerank": "an integer >= 0",
                   "reward_scale": "a number >= 0", "last_subgoal": LAST_SUBGOALS[:-1],
                   "repeat_last": "an integer >= 0"}
_EXECUTOR_SETTINGS = ("repeat_last",)
#: what 'auto' means without ``planner.json`` (the reference).
_REFERENCE = {"objective": "product", "latent_prior": "standard", "rerank": 0, "reward_scale": 10.0,
              "last_subgoal": "decoded", "repeat_last": 0}
#: each setting's 'auto' value in its config
_AUTO = {"objective": "auto", "latent_prior": "auto", "rerank": RERANK_AUTO, "reward_scale": REWARD_SCALE_AUTO,
         "last_subgoal": "auto", "repeat_last": REPEAT_AUTO}


def _valid_bundle_value(key: str, value) -> bool:
    if key in ("rerank", "repeat_last"):
        return isinstance(value, int) and not isinstance(value, bool) and value >= 0
    if key == "reward_scale":
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value >= 0
    return value in BUNDLE_SETTINGS[key]


def check_bundle_settings(settings, where: str) -> dict:
    """``settings`` if it is what ``planner.json`` may hold: a JSON object with keys among
    :data:`BUNDLE_SETTINGS` and valid values ('auto' is not one: a bundle names concrete ones).

    Raises:
        ValueError: naming ``where`` (the file, or the option the settings came from).
    """
    if not isinstance(settings, dict) or set(settings) - set(BUNDLE_SETTINGS):
        raise ValueError(f"{where}: must be a JSON object with keys among {tuple(BUNDLE_SETTINGS)}, "
                         f"got {settings!r}")
    for k, v in settings.items():
        if not _valid_bundle_value(k, v):
            allowed = BUNDLE_SETTINGS[k]
            raise ValueError(f"{where}: {k} must be {allowed if isinstance(allowed, str) else f'one of {allowed}'}, "
                             f"got {v!r}")
    return settings


@dataclass(frozen=True)
class PlannerConfig:
    """Latent subgoal planning: exhaustive tool-sequence search + Adam over subgoal latents.

    Args:
        horizon: H, skills per plan (reference plan_step: 2; 3 for CutRearrange). 0 = the task's
            ``num_stages``.
        n_seeds: N, initial latent sets z_1..z_H ~ N(0, I) per tool sequence (reference 1000).
        iterations: Adam iterations (reference 500).
        lr: Adam learning rate (reference 0.5).
        max_sq_norm: M, every subgoal is projected onto ||z_i||^2 <= M after every step (and at
            the start). Reference min_zlogl -4: -0.5 ||z||^2 >= -4, i.e. M = 8.
        feasibility_floor: f is clamped below at this in the score (0.01).
        reward_scale: r_bar = exp(reward_scale * min(R, 0)) (10, the reference). -1
            (:data:`REWARD_SCALE_AUTO`, the entry points' default): the models' ``planner.json``,
            else 10.
        feasibility_bonus: loss = -score - feasibility_bonus * sum_i f_i (0.01).
        objective: 'product' (the reference's loss above) or 'log' (-sum_i log f_i - reward_scale
            min(R, 0): the same maximiser, with gradients where a feasibility is near 0; see
            :mod:`diffskill_ros.planning.search`). Selection uses the score either way. 'auto'
            (the entry points' default: ``evaluate``, planner_node): the models' own setting,
            ``planner.json`` in their run directory, else 'product'; :func:`resolve_for_run`
            replaces it before planning.
        fused: in float32, compute the Adam steps' loss and gradient with
            :mod:`diffskill_ros.planning.fused` (chunked, no autograd; the same function, equal to
            autograd's up to float rounding) instead of autograd over the whole batch.
        top_k: best seeds kept per sequence for plots (3).
        rerank: 0 (the reference) or M >= 1: after the search, re-score each sequence's best M
            seeds at the latents of their decoded subgoal images (encode(decode(z)), through the
            same uint8 RGB + depth images the policy gets) and choose by that score. The heads
            are then judged on latents of images they could have seen, not on the optimised
            latents, where (LiftSpread, session 8) the reward head saturated at R >= 0 and every
            sequence tied. Costs M x K^H x H decodes and encodes. -1 (:data:`RERANK_AUTO`, the
            entry points' default): the models' ``planner.json``, else 0.
        last_subgoal: what the plan's last skill is given as its goal image: 'decoded' (the
            reference: G(z_H), like every other subgoal) or 'goal' (the goal image itself; z_H is
            optimised toward the goal anyway, and G(z_H) is a blurred copy of it) or
            'goal_decoded' (G(E(goal)): the goal through the VAE, as blurred as the subgoals the
            policies were trained toward but where the goal is; the optimised G(z_H) places the
            dough 1.9 px = 2.5 cm from the goal's column, median, on LiftSpread's test
            configurations, G(E(goal)) 0.75 px; yet the pin did worse toward it, -0.022 NI
            paired; docs/RESULTS.md, session 36; with a decoder that keeps the dough's place,
            ``train.decoder``, +0.013, session 44). 'auto' (the entry points' default): the models'
            ``planner.json``, else 'decoded'. See :func:`~diffskill_ros.planning.search.plan_goal_images`.
        latent_prior: where seeds and ball live. 'standard' (the reference): z ~ N(0, I) and
            ||z||^2 <= M. 'data': in the training images' latent distribution, the models'
            :class:`~diffskill_ros.models.latent_prior.LatentPrior` (mean m, std s per dimension):
            Adam runs on u = (z - m) / s, seeds u ~ N(0, I), ||u||^2 <= M. A VAE with a low KL
            weight puts most of its data outside the standard ball (CutRearrange at beta 0.02:
            median ||z||^2 21 against M = 8; docs/RESULTS.md, session 21). 'auto' (the entry
            points' default): the models' ``planner.json``, else 'standard'.
        seed: seed of the initial latents (planning is deterministic for a fixed seed and
            thread count).
        batch_sequences: optimise all K^H sequences in one batch (same result, faster).
        dtype: 'float32', 'bfloat16' (autocast of the heads' matmuls and their backward; ~3x
            faster on CPUs with AMX / AVX512-BF16, emulated and slow elsewhere) or 'auto'
            (bfloat16 where the CPU has native support, else float32; see :func:`resolve_dtype`).
    """

    horizon: int = 0
    n_seeds: int = 1000
    iterations: int = 500
    lr: float = 0.5
    max_sq_norm: float = 8.0
    feasibility_floor: float = 0.01
    reward_scale: float = 10.0
    feasibility_bonus: float = 0.01
    top_k: int = 3
    seed: int = 0
    batch_sequences: bool = True
    dtype: str = "auto"
    objective: str = "product"
    fused: bool = True
    rerank: int = 0
    last_subgoal: str = "decoded"
    latent_prior: str = "standard"

    def __post_init__(self) -> None:
        if self.horizon < 0 or self.n_seeds < 1 or self.iterations < 0 or self.top_k < 1:
            raise ValueError(f"need horizon >= 0, n_seeds >= 1, iterations >= 0, top_k >= 1; got {self}")
        if not (self.lr > 0 and self.max_sq_norm > 0 and self.feasibility_floor >= 0
                and (self.reward_scale >= 0 or self.reward_scale == REWARD_SCALE_AUTO)):
            raise ValueError(f"need lr > 0, max_sq_norm > 0, feasibility_floor >= 0, reward_scale >= 0 (or "
                             f"{REWARD_SCALE_AUTO:g}, auto); got {self}")
        if self.dtype not in ("float32", "bfloat16", "auto"):
            raise ValueError(f"dtype must be 'float32', 'bfloat16' or 'auto', got {self.dtype!r}")
        if self.last_subgoal not in LAST_SUBGOALS:
            raise ValueError(f"last_subgoal must be one of {LAST_SUBGOALS}, got {self.last_subgoal!r}")
        if self.rerank < RERANK_AUTO:
            raise ValueError(f"rerank must be >= 0 (or {RERANK_AUTO}, auto), got {self.rerank}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.latent_prior not in LATENT_PRIORS:
            raise ValueError(f"latent_prior must be one of {LATENT_PRIORS}, got {self.latent_prior!r}")


def bundle_auto(cfg: PlannerConfig | None = None) -> PlannerConfig:
    """``cfg`` (default ``PlannerConfig()``) with every setting a bundle may name set to 'auto',
    for :func:`resolve_for_run` to fill from ``planner.json`` (what planner_node runs)."""
    return dataclasses.replace(cfg or PlannerConfig(), **{k: v for k, v in _AUTO.items() if k not in _EXECUTOR_SETTINGS})


def _resolve(cfg, keys: tuple[str, ...], run_dir: str | os.PathLike):
    """``cfg`` with those of ``keys`` that are 'auto' replaced by the run directory's ``planner.json``
    (the reference's value where it names none)."""
    auto = [k for k in keys if getattr(cfg, k) == _AUTO[k]]
    if not auto:
        return cfg
    path = Path(run_dir) / PLANNER_JSON
    bundled: dict = {}
    if path.is_file():
        try:
            bundled = json.loads(path.read_text())
        except ValueError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from exc
        check_bundle_settings(bundled, str(path))
    return dataclasses.replace(cfg, **{k: bundled.get(k, _REFERENCE[k]) for k in auto})


def resolve_for_run(cfg: PlannerConfig, run_dir: str | os.PathLike) -> PlannerConfig:
    """``cfg`` with its 'auto' settings (``objective``, ``latent_prior``, ``rerank``,
    ``reward_scale``, ``last_subgoal``) replaced by the run directory's ``planner.json``.

    A bundle can name the planner settings it was validated with (``{"objective": "log"}``,
    models/GatherTransport; ``{"rerank": 10}``); settings the caller chose explicitly win.
    Without the file, or where it names none, 'auto' means the reference's ('product',
    'standard', 0, 10, 'decoded').

    Raises:
        ValueError: ``planner.json`` is not a JSON object of known settings with valid values.
    """
    return _resolve(cfg, tuple(k for k in BUNDLE_SETTINGS if k not in _EXECUTOR_SETTINGS), run_dir)


@dataclass(frozen=True)
class ExecutorConfig:
    """Closed-loop execution of a plan's skills (reference compose_skills.execute).

    Args:
        max_steps: T, policy steps per skill at most (reference 50).
        zero_steps: zero-action steps after each skill, with the tools back at their start poses,
            so the dough settles (reference 10).
        done_threshold: a skill ends early once its done probability rounds to 1, i.e. >= this;
            never on its first step (0.5, the reference). Above 1: never early, every skill runs
            ``max_steps`` (the done head's labels mark the demo's best remaining frame, which for
            LiftSpread's spatula is often the dough still held over the board, and the reset
            after the skill drops it; docs/RESULTS.md, session 16).
        last_max_steps: policy steps of the plan's last skill at most; 0 = ``max_steps``. Nothing
            follows the last skill, so a longer budget there cannot carry the dough past a later
            subgoal (CutRearrange's second gripper still carries at step 50; docs/RESULTS.md,
            sessions 40-41).
        stop_ratio: 0 (the reference): every skill of the plan runs. Above 0: before each skill
            after the first, the plan monitor (:mod:`~diffskill_ros.planning.monitor`) scores
            stopping there against running the rest; the plan ends when stop > stop_ratio *
            continue (1: whichever the planner's score prefers; above 1: stop only by that margin).
        repeat_last: the plan's last skill runs this many more times after it, each after the
            usual tool reset and settling, toward the same subgoal (0: the reference). A rolling
            pin's pass ends on a plateau; another pass from the start pose flattens further
            (models/LiftSpread; docs/RESULTS.md, session 42). -1 ('auto', the default of
            ``evaluate`` and policy_node): the models' ``planner.json``, else 0
            (:meth:`resolve_for_run`).
    """

    max_steps: int = 50
    zero_steps: int = 10
    done_threshold: float = 0.5
    last_max_steps: int = 0
    stop_ratio: float = 0.0
    repeat_last: int = 0

    def __post_init__(self) -> None:
        if self.max_steps < 1 or self.zero_steps < 0 or not self.done_threshold > 0.0 or self.last_max_steps < 0:
            raise ValueError(f"need max_steps >= 1, zero_steps >= 0, done_threshold > 0, last_max_steps >= 0; "
                             f"got {self}")
        if self.repeat_last < REPEAT_AUTO:
            raise ValueError(f"repeat_last must be >= 0 (or {REPEAT_AUTO}, auto), got {self.repeat_last}")
        if not (self.stop_ratio >= 0 and math.isfinite(self.stop_ratio)):
            raise ValueError(f"stop_ratio must be a finite number >= 0 (0: never stop early), got {self.stop_ratio}")

    def skills_of(self, tools: Sequence[int], goals: Sequence) -> tuple[list[int], list]:
        """The skills executed for a plan's (tools, goals): the plan's, its last ``repeat_last`` more times."""
        if self.repeat_last == REPEAT_AUTO:
            raise ValueError("executor repeat_last -1 (auto) must be resolved against the models' run directory "
                             "first (ExecutorConfig.resolve_for_run)")
        tools, goals = list(tools), list(goals)
        return tools + tools[-1:] * self.repeat_last, goals + goals[-1:] * self.repeat_last

    def bundle_auto(self) -> ExecutorConfig:
        """This config with the settings a bundle may name (``repeat_last``) set to 'auto'."""
        return dataclasses.replace(self, **{k: _AUTO[k] for k in _EXECUTOR_SETTINGS})

    def resolve_for_run(self, run_dir: str | os.PathLike) -> ExecutorConfig:
        """This config with its 'auto' settings replaced by the run directory's ``planner.json``
        (as :func:`resolve_for_run` for the planner's)."""
        return _resolve(self, _EXECUTOR_SETTINGS, run_dir)

    def steps_of(self, skill: int, n_skills: int) -> int:
        """Policy step budget of skill ``skill`` (0-based) of a plan of ``n_skills``."""
        return self.last_max_steps if self.last_max_steps and skill == n_skills - 1 else self.max_steps


def native_bf16() -> bool:
    """Whether this CPU has native bfloat16 matmuls (AMX-BF16 or AVX512-BF16; Linux /proc/cpuinfo)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith("flags")), "").split()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_dtype(dtype: str) -> str:
    """'auto' -> 'bfloat16' on CPUs with native bf16 (:func:`native_bf16`), else 'float32'."""
    if dtype != "auto":
        return dtype
    return "bfloat16" if native_bf16() else "float32"
