"""Long-horizon planning and execution with learned skills (reference section 5).

- :mod:`~diffskill_ros.planning.planner`: Adam over batches of latent subgoals, given only a batch
  loss closure and a projection (:func:`adam_optimize`, :func:`project_ball`).
- :mod:`~diffskill_ros.planning.search`: exhaustive K^H tool-sequence search with the DiffSkill
  cost (:func:`search_plans`), bound to trained models by :func:`plan_with_models`.
- :mod:`~diffskill_ros.planning.execute`: the skill-execution state machine shared by the
  evaluation and ``policy_node`` (:class:`SkillExecutor`, :func:`execute_plan`).
- :mod:`~diffskill_ros.planning.monitor`: the rest of a plan re-scored at each skill boundary
  against stopping there (:func:`models_monitor`).
- :func:`bench_planner`, :func:`bench_policy`: ``python -m diffskill_ros.bench planner|policy``.
"""

from diffskill_ros._lazy import lazy_attributes

# Names resolve on first use (PEP 562), so importing one light submodule (``planning.config``:
# a CLI's ``--help``) does not load torch and Taichi through the rest.
_WHERE = {
    "bench_planner": "bench", "bench_policy": "bench",
    "ExecutorConfig": "config", "PlannerConfig": "config", "resolve_dtype": "config",
    "resolve_for_run": "config",
    "Command": "execute", "ExecutionTrace": "execute", "SkillExecutor": "execute", "execute_plan": "execute",
    "models_policy": "execute", "MonitorFn": "monitor", "models_monitor": "monitor",
    "AdamResult": "planner", "adam_optimize": "planner", "project_ball": "planner",
    "PlanResult": "search", "SequenceResult": "search", "plan_with_models": "search", "score_terms": "search",
    "search_plans": "search", "subgoal_images": "search", "tool_sequences": "search",
    "plan_goal_images": "search", "rerank_reencoded": "search",
}
__all__ = sorted(_WHERE)
__getattr__ = lazy_attributes(__name__, _WHERE)
