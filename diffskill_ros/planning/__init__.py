"""Long-horizon planning and execution with learned skills (reference section 5).

- :mod:`~diffskill_ros.planning.planner`: Adam over batches of latent subgoals, given only a batch
  loss closure and a projection (:func:`adam_optimize`, :func:`project_ball`).
- :mod:`~diffskill_ros.planning.search`: exhaustive K^H tool-sequence search with the DiffSkill
  cost (:func:`search_plans`), bound to trained models by :func:`plan_with_models`.
- :mod:`~diffskill_ros.planning.execute`: the skill-execution state machine shared by the
  evaluation and ``policy_node`` (:class:`SkillExecutor`, :func:`execute_plan`).
- :func:`bench_planner`, :func:`bench_policy`: ``python -m diffskill_ros.bench planner|policy``.
"""

from diffskill_ros.planning.bench import bench_planner, bench_policy
from diffskill_ros.planning.config import ExecutorConfig, PlannerConfig, resolve_dtype
from diffskill_ros.planning.execute import Command, ExecutionTrace, SkillExecutor, execute_plan, models_policy
from diffskill_ros.planning.planner import AdamResult, adam_optimize, project_ball
from diffskill_ros.planning.search import (PlanResult, SequenceResult, plan_with_models, score_terms, search_plans,
                                           subgoal_images, tool_sequences)

__all__ = ["AdamResult", "Command", "ExecutionTrace", "ExecutorConfig", "PlanResult", "PlannerConfig",
           "SequenceResult", "SkillExecutor", "adam_optimize", "bench_planner", "bench_policy", "execute_plan",
           "models_policy", "plan_with_models", "project_ball", "resolve_dtype", "score_terms", "search_plans",
           "subgoal_images", "tool_sequences"]
