"""Frozen settings of the trajectory optimiser: the one source of truth for its numbers.

Two presets:

- :meth:`TrajOptConfig.reference`: the original's demonstration generator (reference section 3):
  Adam, lr 0.02 (0.01 CutRearrange), 200 iterations, constant step size, zero initial actions,
  500-particle Sinkhorn subsample redrawn every iteration and summed over all T steps, the
  lowest-loss iterate kept, 10 zero-action settling steps first, CutRearrange's three restarts.
- :meth:`TrajOptConfig.fast`: the same objective with a larger, cosine-decayed step size and a
  few times fewer iterations (see ``diffskill_ros/trajopt/MEASUREMENTS.md`` for the measured quality side by side).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from diffskill_ros.config import TaskConfig


@dataclass(frozen=True)
class TrajOptConfig:
    """Adam over an open-loop (T, A) action sequence.

    Args:
        iterations: Adam iterations per restart (reference 200).
        lr: Adam step size, normalized action units (reference 0.02; CutRearrange 0.01).
        lr_final: step size at the last iteration when ``schedule`` is 'cosine' (ignored for 'constant').
        schedule: 'constant' (reference) or 'cosine' (decay from ``lr`` to ``lr_final``).
        betas: Adam moment coefficients (torch defaults, as the reference).
        init: initial actions: 'zeros' (reference).
        restarts: 'auto' (the reference's: CutRearrange configurations with index % 3 == 1 also try
            gripper x = -1 and +1 for the first 10 steps; the largest relative loss drop wins) or 'none'.
        settle_steps: zero-action steps the env runs before solving (reference 10).
        rest_steps: zero-action steps appended to every rollout (not optimised, not part of the
            returned actions): the shape and velocity terms and the metric then see where the dough
            comes to rest. The executor follows every skill with ``ExecutorConfig.zero_steps`` (10)
            zero steps, and demos optimised at step T alone threw the dough: LiftSpread spatula
            demos left it moving at ~3 m/s, losing 0.13 NI in those 10 steps. Reference 0; fast 10.
        subsample: particles per point cloud in the Sinkhorn shape term (reference 500), redrawn
            every iteration (the same indices at every step; the goal is subsampled independently).
        step_stride: evaluate the shape term every ``step_stride``-th step (always incl. the last),
            rescaled by T / (number of evaluated steps) so the loss keeps the reference's scale (1 = all steps).
        select: which iterate is returned: 'loss' (lowest objective, reference) or 'metric' (highest
            normalized improvement of the final state on the fixed evaluation subsample).
        seed: seed of the per-iteration subsample draws (the run is deterministic given it).
        progress: show a tqdm progress bar (iteration, loss, normalized improvement).
        torch_threads: torch intra-op threads during optimisation (default 1: the batched Sinkhorn
            ran 2-10x slower with 2 threads on the shared 2-core machine; None = leave as is).
        action_hold: steps each optimised action is held for: Adam moves ceil(T / action_hold)
            rows, each repeated ``action_hold`` times (1 = every step free, the reference). Held
            actions are piecewise constant, so a per-step policy can imitate them: LiftSpread's
            free-step pin demos change spin and slide by ~0.25 per step in contact, flipping sign
            on a quarter of the steps, and a policy regressed on them outputs their mean
            (docs/RESULTS.md, session 27).
        smooth_weight: weight of the action-smoothness term sum_t ||a_{t+1} - a_t||^2 over the
            (T, A) normalized actions, added to the objective (0 = off, the reference).
        lift_restarts: n >= 1 also tries n lift-first initialisations: the skill's tools' ``y``
            action at +1 for the first 10, 20, ..., 10 n steps, the rest zeros; the restart with
            the lowest objective wins (0 = off, the reference). From zeros, Adam on LiftSpread's
            spatula pushes down and slides the dough along the floor, a local optimum the shape
            loss's gradient never leaves (5 of 6 spatula_sphere -> flat_box demos at NI 0.2-0.37;
            with a lift first 0.76-0.88, docs/RESULTS.md session 34).
        side_restarts: n >= 1 also tries 2 n sideways initialisations: the skill's tools' ``x``
            action at -1 and at +1 for the first 10, 20, ..., 10 n steps, the rest zeros; the
            lowest objective wins, also over 'auto''s restarts (0 = off). n = 1 is the reference's CutRearrange
            gripper restarts, which ``restarts='auto'`` gives the cut dough only, on any
            configuration: from zeros the gripper of CutRearrange's second piece never reaches it
            on 17 of 90 one_moved -> both_moved demos (NI 0.00, docs/RESULTS.md session 38).
    """

    iterations: int = 200
    lr: float = 0.02
    lr_final: float = 0.002
    schedule: str = "constant"
    betas: tuple[float, float] = (0.9, 0.999)
    init: str = "zeros"
    restarts: str = "auto"
    settle_steps: int = 10
    rest_steps: int = 0
    subsample: int = 500
    step_stride: int = 1
    select: str = "loss"
    seed: int = 0
    progress: bool = False
    torch_threads: int | None = 1
    action_hold: int = 1
    smooth_weight: float = 0.0
    lift_restarts: int = 0
    side_restarts: int = 0

    def __post_init__(self) -> None:
        if self.iterations < 0 or self.lr <= 0 or self.lr_final <= 0:
            raise ValueError(f"invalid iterations/lr: {self.iterations}, {self.lr}, {self.lr_final}")
        if self.schedule not in ("constant", "cosine"):
            raise ValueError(f"schedule must be 'constant' or 'cosine', got {self.schedule!r}")
        if self.init != "zeros":
            raise ValueError(f"init must be 'zeros', got {self.init!r}")
        if self.restarts not in ("auto", "none"):
            raise ValueError(f"restarts must be 'auto' or 'none', got {self.restarts!r}")
        if self.select not in ("loss", "metric"):
            raise ValueError(f"select must be 'loss' or 'metric', got {self.select!r}")
        if self.subsample < 1 or self.step_stride < 1 or self.settle_steps < 0 or self.rest_steps < 0:
            raise ValueError("subsample and step_stride must be >= 1, settle_steps and rest_steps >= 0")
        if int(self.action_hold) != self.action_hold or self.action_hold < 1:
            raise ValueError(f"action_hold must be an integer >= 1, got {self.action_hold!r}")
        if not self.smooth_weight >= 0:  # also refuses NaN
            raise ValueError(f"smooth_weight must be >= 0, got {self.smooth_weight!r}")
        if int(self.lift_restarts) != self.lift_restarts or not 0 <= self.lift_restarts <= MAX_LIFT_RESTARTS:
            raise ValueError(f"lift_restarts must be an integer in [0, {MAX_LIFT_RESTARTS}], got {self.lift_restarts!r}")
        if int(self.side_restarts) != self.side_restarts or not 0 <= self.side_restarts <= MAX_LIFT_RESTARTS:
            raise ValueError(f"side_restarts must be an integer in [0, {MAX_LIFT_RESTARTS}], got {self.side_restarts!r}")

    def replace(self, **kw) -> "TrajOptConfig":
        """A copy with some fields changed."""
        return dataclasses.replace(self, **kw)

    @classmethod
    def reference(cls, task: TaskConfig | str, **kw) -> "TrajOptConfig":
        """The original's settings for ``task`` (lr 0.01 for CutRearrange, else 0.02; 200 iterations)."""
        name = task if isinstance(task, str) else task.name
        base = dict(iterations=200, lr=0.01 if name == "CutRearrange" else 0.02, schedule="constant")
        base.update(kw)
        return cls(**base)

    @classmethod
    def fast(cls, task: TaskConfig | str, **kw) -> "TrajOptConfig":
        """Fewer iterations with a larger cosine-decayed step and a cheaper shape term (see module doc)."""
        name = task if isinstance(task, str) else task.name
        lr = 0.05 if name == "CutRearrange" else 0.1
        base = dict(iterations=FAST_ITERATIONS, lr=lr, lr_final=lr / 10.0, schedule="cosine",
                    subsample=FAST_SUBSAMPLE, step_stride=FAST_STRIDE, rest_steps=FAST_REST_STEPS)
        base.update(kw)
        return cls(**base)


#: Measured fast preset (diffskill_ros/trajopt/MEASUREMENTS.md): iterations, shape-term subsample, step stride.
FAST_ITERATIONS = 30
#: = ExecutorConfig.zero_steps: a demo is scored where the executor next looks at the dough.
FAST_REST_STEPS = 10
FAST_SUBSAMPLE = 200
FAST_STRIDE = 5

PRESETS = ("fast", "reference")

#: Fields added after datasets were made with the optimiser, at their off values: a config hash
#: leaves a field out at this value, so the datasets made before it existed keep their hash (and
#: stay resumable and reusable). These are also the settings ``generate --skill-opt`` may set per skill.
OPTIONAL_DEFAULTS: dict[str, int | float] = {"action_hold": 1, "smooth_weight": 0.0, "lift_restarts": 0,
                                             "side_restarts": 0}
#: lift_restarts (and side_restarts) at most this many (the longest lift, 10 n steps, must leave steps to act in a skill).
MAX_LIFT_RESTARTS = 4
#: steps each further lift-first restart holds the tools' ``y`` action at +1 (10, 20, ...).
LIFT_STEPS = 10


def hashed_settings(cfg: TrajOptConfig) -> dict:
    """The fields of ``cfg`` a demo depends on, as config hashes see them: without the seed,
    progress bar and threads, and without :data:`OPTIONAL_DEFAULTS` fields at their off values."""
    d = dataclasses.asdict(cfg)
    for k in ("seed", "progress", "torch_threads"):
        d.pop(k)
    for k, off in OPTIONAL_DEFAULTS.items():
        if d[k] == off:
            d.pop(k)
    return d


def preset(name: str, task: TaskConfig | str, **kw) -> TrajOptConfig:
    """:meth:`TrajOptConfig.fast` or :meth:`TrajOptConfig.reference` by name."""
    if name == "fast":
        return TrajOptConfig.fast(task, **kw)
    if name == "reference":
        return TrajOptConfig.reference(task, **kw)
    raise ValueError(f"unknown preset {name!r}; presets: {PRESETS}")
