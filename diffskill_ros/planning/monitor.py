"""Plan monitoring: at each skill boundary, is the rest of the plan still worth running?

The planner scores a plan as ``prod_i f_{k_i}(z_{i-1}, z_i) * r_bar(z_H, z_g)`` from the latent
of the *first* observation. Once skills have run, the dough is wherever they left it, not at the
planned subgoal. Before skill i >= 1 (0-based) the monitor scores, with the planner's own score
function (:func:`~diffskill_ros.planning.search.score_terms`) and from the latent z_o of the
current observation:

- **stop**: run nothing more, ``r_bar(z_o, z_g)`` (an empty product of feasibilities);
- **continue**: the plan's remaining skills, ``f_{k_i}(z_o, z_i) * prod_{j>i} f_{k_j}(z_{j-1}, z_j)
  * r_bar(z_H, z_g)``.

Subgoal latents are the encodings of the subgoal images the policy is given, and z_g that of the
goal image: in process and in ``policy_node`` alike, the monitor sees only images a real robot has
(the camera, the goal, the plan's subgoals), so the two paths decide the same. :class:`SkillExecutor`
ends the plan when ``stop > ExecutorConfig.stop_ratio * continue``
(:attr:`~diffskill_ros.planning.config.ExecutorConfig.stop_ratio`; 0 never stops, the reference).
"""

from __future__ import annotations

import math
from typing import Callable, Mapping, Sequence

import torch

from diffskill_ros.planning.config import PlannerConfig
from diffskill_ros.planning.search import score_terms

#: monitor(skill index i >= 1, current observation (1, 4, H, W)) -> (stop score, continue score).
MonitorFn = Callable[[int, torch.Tensor], tuple[float, float]]
#: the PlannerConfig fields a plan's score depends on (``/plan`` carries them as ``score_settings``)
SCORE_SETTINGS = ("feasibility_floor", "reward_scale")


def score_settings(cfg: PlannerConfig) -> dict[str, float]:
    """The settings a plan was scored with, for ``/plan`` (a monitor elsewhere scores the same way)."""
    return {k: float(getattr(cfg, k)) for k in SCORE_SETTINGS}


def scoring_config(settings: Mapping[str, float] | None) -> PlannerConfig:
    """A PlannerConfig that scores as ``settings`` (:func:`score_settings`; None: the defaults) say.

    Raises:
        ValueError: unknown keys or invalid values.
    """
    settings = dict(settings or {})
    if set(settings) - set(SCORE_SETTINGS):
        raise ValueError(f"score_settings may name only {SCORE_SETTINGS}, got {sorted(settings)}")
    try:
        values = {k: float(v) for k, v in settings.items()}
    except (TypeError, ValueError) as exc:
        raise ValueError(f"score_settings must be numbers, got {settings}") from exc
    if not all(math.isfinite(v) for v in values.values()):
        raise ValueError(f"score_settings must be finite, got {settings}")
    return PlannerConfig(objective="product", **values)


def models_monitor(models, tools: Sequence[int], goals: Sequence[torch.Tensor], goal_obs: torch.Tensor,
                   cfg: PlannerConfig) -> MonitorFn:
    """:data:`MonitorFn` of a plan, scored by the models that planned it.

    Args:
        models: :class:`~diffskill_ros.models.SkillModels` (eval mode).
        tools: the plan's tool ids, one per skill (H).
        goals: the skills' goal observations, each (1, 4, H, W) (what the executor is given).
        goal_obs: (1, 4, H, W) the final goal observation.
        cfg: the planner settings (objective resolved; its floor and reward scale score).
    """
    tools = [int(t) for t in tools]
    if len(tools) != len(goals) or not tools:
        raise ValueError(f"need one goal per skill, got {len(tools)} tools and {len(goals)} goals")
    with torch.no_grad():
        z_sub = models.encode(torch.cat(list(goals)))                            # (H, D)
        z_goal = models.encode(goal_obs.reshape(1, *goal_obs.shape[-3:]))       # (1, D)
        r_end = models.reward_value(z_sub[-1:], z_goal)                          # (1,)

    @torch.no_grad()
    def monitor(skill: int, obs: torch.Tensor) -> tuple[float, float]:
        if not 0 <= skill < len(tools):
            raise ValueError(f"skill {skill} is outside the plan's {len(tools)} skills")
        z_o = models.encode(obs.reshape(1, *obs.shape[-3:]))                     # (1, D)
        stop = score_terms(torch.ones(1, 0), models.reward_value(z_o, z_goal), cfg)[0]
        prev = torch.cat([z_o, z_sub[skill:-1]])                                  # (H - skill, D)
        feas = torch.cat([models.feasibility_prob(tools[j], prev[j - skill:j - skill + 1], z_sub[j:j + 1])
                          for j in range(skill, len(tools))])
        cont = score_terms(feas[None], r_end, cfg)[0]
        return float(stop[0]), float(cont[0])

    return monitor
