"""Evaluation settings (one frozen dataclass; ``python -m diffskill_ros.evaluate`` builds it)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from diffskill_ros.planning.config import ExecutorConfig, PlannerConfig, bundle_auto, resolve_dtype

#: settings added after episodes were recorded without them, per section, with the behaviour they
#: added to: hashed only when they differ from it, so older episodes and plans stay valid
_DEFAULTS_BEFORE_THEY_EXISTED = {
    "planner": {"objective": "product", "rerank": 0, "last_subgoal": "decoded", "latent_prior": "standard"},
    "executor": {"last_max_steps": 0, "stop_ratio": 0.0, "repeat_last": 0},
}

#: Table 1 methods, then the ablations (reference section 6; definitions in METHOD_NOTES).
MAIN_METHODS = ("diffskill", "trajopt_oracle", "bc", "sac", "td3")
ABLATION_METHODS = ("single_tool_a", "single_tool_b", "no_discrete_planning", "direct_execution_random",
                    "direct_execution_oracle", "oracle_sequence_planning")
METHODS = MAIN_METHODS + ABLATION_METHODS
#: the methods that plan (sequence search and/or subgoal optimisation): their plans can be reused
PLANNING_METHODS = ("diffskill", "single_tool_a", "single_tool_b", "no_discrete_planning", "oracle_sequence_planning")
#: settings that change how a plan is executed or scored but not the plan itself
_EXECUTION_ONLY = ("executor", "metric_seed", "ni_every", "through_ros", "oracle_preset", "oracle_iterations", "rl_run")
METHOD_NOTES = {
    "diffskill": "exhaustive K^H tool-sequence search + Adam subgoals, skill policies toward decoded subgoals",
    "trajopt_oracle": "gradient trajectory optimisation of all tools from the full simulator state (oracle)",
    "bc": "one goal-conditioned BC policy over all tools, toward the final goal, H*T steps",
    "sac": "SAC (diffskill_ros.rl) toward the final goal, H*T steps",
    "td3": "TD3 (diffskill_ros.rl) toward the final goal, H*T steps",
    "single_tool_a": "DiffSkill planning restricted to the sequence (a, ..., a), a = first tool",
    "single_tool_b": "DiffSkill planning restricted to the sequence (b, ..., b), b = second tool",
    "no_discrete_planning": "no sequence search: a random tool sequence (seeded), subgoals optimised for it",
    "direct_execution_random": "no subgoals: a random tool sequence, each skill toward the final goal",
    "direct_execution_oracle": "no subgoals: the task's skill order (YAML; the last skill repeated for further stages), "
                               "each skill toward the final goal",
    "oracle_sequence_planning": "DiffSkill's subgoals for the task's skill order (as direct_execution_oracle), no "
                                "sequence search: diffskill minus this is what the discrete search costs",
}


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation run: a method on configurations ``start .. start + configs - 1`` of a split.

    Args:
        task: task name.
        method: one of :data:`METHODS`.
        configs: number of configurations.
        start: first configuration index (runs over disjoint ranges can share ``out``; each
            finished episode is kept and reused by a later run with the same settings).
        split: configuration split ('test').
        seed: configuration generator seed (and the seed of random tool sequences).
        profile: simulator profile ('cpu'; 'tiny' for tests).
        models: training run directory (default ``models/<task>`` of the repository).
        out: output directory (tables, figures, videos).
        through_ros: run each episode through sim_node + planner_node + policy_node in lockstep.
        planner: planner settings (horizon 0 = the task's num_stages; 'auto' settings are resolved
            against the models' run directory at construction). Default: the reference's, except
            the settings a bundle may name ('auto': its ``planner.json``, as planner_node runs).
        executor: skill execution settings ('auto' ones resolved as the planner's; default: the
            reference's, except ``repeat_last``, the bundle's).
        threads: torch CPU threads (planning results depend on it; both paths use the same).
        metric_seed: seed of the metric's fixed 500-particle subsamples.
        ni_every: normalized improvement is evaluated every this many steps (plus at each skill's
            end and the last step); a Sinkhorn evaluation costs ~0.1-0.2 s.
        figure: write the plan figure per episode.
        video: write the MP4 per episode.
        fps: video frame rate.
        oracle_preset: trajopt_oracle settings: 'fast' (default: the demonstration generator's
            preset, ~1-2 min per episode on this CPU) or 'reference' (the original's 200
            iterations on the full 500-point x 50-step shape term: ~1 h per episode here).
        oracle_iterations: trajopt_oracle Adam iterations (None = the preset's).
        rl_run: sac/td3 run directory (default ``<models>/<method>``).
        reuse_plans: an earlier evaluation's folder (its ``--out`` or its ``<task>_<method>``
            media folder) whose plans to execute instead of planning again, for each
            configuration whose plan was made with the same :meth:`plan_fingerprint` (the
            same models, planner search settings and configuration). Execution-only ablations
            (``executor``, ``planner.last_subgoal``) then cost seconds, not minutes, per episode;
            the results are those of replanning, since planning is deterministic.
    """

    task: str = "LiftSpread"
    method: str = "diffskill"
    configs: int = 20
    start: int = 0
    split: str = "test"
    seed: int = 0
    profile: str = "cpu"
    models: str | None = None
    out: str = "out/eval"
    through_ros: bool = False
    planner: PlannerConfig = field(default_factory=bundle_auto)
    executor: ExecutorConfig = field(default_factory=lambda: ExecutorConfig().bundle_auto())
    threads: int = 1
    metric_seed: int = 0
    ni_every: int = 10
    figure: bool = True
    video: bool = True
    fps: int = 10
    oracle_preset: str = "fast"
    oracle_iterations: int | None = None
    rl_run: str | None = None
    reuse_plans: str | None = None

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {list(METHODS)}, got {self.method!r}")
        if self.configs < 1 or self.threads < 1 or self.ni_every < 1 or self.fps < 1:
            raise ValueError(f"need configs, threads, ni_every, fps >= 1; got {self}")
        if self.start < 0:
            raise ValueError(f"start must be >= 0, got {self.start}")
        from diffskill_ros.trajopt.config import PRESETS
        if self.oracle_preset not in PRESETS:
            raise ValueError(f"oracle_preset must be one of {list(PRESETS)}, got {self.oracle_preset!r}")
        if self.through_ros and self.method != "diffskill":
            raise ValueError("--through-ros runs the DiffSkill planner and policy nodes: method must be 'diffskill'")
        if self.reuse_plans is not None and (self.method not in PLANNING_METHODS or self.through_ros):
            raise ValueError(f"reuse_plans needs an in-process method that plans ({', '.join(PLANNING_METHODS)}); "
                             f"got {self.method!r}{' through ROS' if self.through_ros else ''}")
        # 'auto' planner settings become the models' own (planner.json) here, so episodes, their
        # fingerprint and the ROS nodes' parameters all see concrete values.
        from diffskill_ros.planning.config import resolve_for_run
        object.__setattr__(self, "planner", resolve_for_run(self.planner, self.models_dir()))
        object.__setattr__(self, "executor", self.executor.resolve_for_run(self.models_dir()))

    def indices(self) -> range:
        """Configuration indices this run covers."""
        return range(self.start, self.start + self.configs)

    def model_parts(self) -> tuple[str, ...]:
        """The bundle parts this method loads (none for the oracle; sac/td3 load their own run)."""
        if self.method in ("trajopt_oracle", "sac", "td3"):
            return ()
        return ("vae", "skills", "bc") if self.method == "bc" else ("vae", "skills")

    def fingerprint(self) -> str:
        """Hash of every setting that changes an episode's result (not which indices, nor outputs).

        Includes the models this method loads: ``checkpoint.json``'s config, normalisation and
        the weight digests of :meth:`model_parts` (so retraining them invalidates old episodes,
        adding another part such as BC to the bundle does not); sac/td3 hash their run's files.
        Where the plans came from (``reuse_plans``) is not hashed: a reused plan is the plan.
        """
        return self._settings_hash(plan_only=False)

    def plan_fingerprint(self) -> str:
        """Hash of every setting that changes a plan: :meth:`fingerprint`'s less the execution-only
        ones (executor, metric, ``planner.last_subgoal``: which image the last skill is given)
        and less the policies (their config and weights: ``planning_weights_digest`` hashes the
        skills part's heads only), so fine-tuned policies execute the plans of their starting models."""
        return self._settings_hash(plan_only=True)

    def _settings_hash(self, plan_only: bool) -> str:
        import dataclasses
        import hashlib
        import json
        d = dataclasses.asdict(self)
        for k in ("configs", "start", "out", "figure", "video", "fps", "models", "reuse_plans"):
            d.pop(k)
        if plan_only:
            for k in _EXECUTION_ONLY:
                d.pop(k)
            d["planner"].pop("last_subgoal")
        for section, defaults in _DEFAULTS_BEFORE_THEY_EXISTED.items():
            for k, before in defaults.items():
                if section in d and d[section].get(k) == before:
                    d[section].pop(k)
        # how the gradient is computed (fused or autograd) is not a setting of the result: the same
        # loss, equal up to float rounding, like the thread count (which is not hashed either)
        d["planner"].pop("fused", None)
        # ... but the precision is: 'auto' is bfloat16 on a CPU with native bf16 and float32 elsewhere,
        # whose plans differ by more than rounding, so an evaluation resumed on another machine
        # does not mix the two
        d["planner"]["dtype"] = resolve_dtype(d["planner"]["dtype"])
        parts = self.model_parts()
        ckpt = self.models_dir() / "checkpoint.json"
        if parts and ckpt.exists():
            try:
                c = json.loads(ckpt.read_text())
                from diffskill_ros.models.checkpoint import config_without_old_defaults
                # keys added later are hashed only where they differ from what older models have, so
                # a fine-tune written by newer code keeps the plans of the older bundle it started from
                config = config_without_old_defaults(c.get("config", {}))
                d["models"] = {"config": {k: v for k, v in config.items() if k != "bc" or "bc" in parts},
                               "normalization": c.get("normalization"),
                               "weights": {p: c.get("weights", {}).get(p) for p in parts}}
                if plan_only:  # a plan depends on the VAE and the heads, not on the policies
                    from diffskill_ros.models.checkpoint import encoder_weights_digest, planning_weights_digest
                    for k in ("policy", "policy_ensemble"):
                        d["models"]["config"].pop(k, None)
                    d["models"]["weights"]["skills"] = planning_weights_digest(self.models_dir())
                    if self.planner.rerank == 0:  # ... and on the VAE's encoder only, unless it re-ranks
                        d["models"]["weights"]["vae"] = encoder_weights_digest(self.models_dir())
            except ValueError:
                d["models"] = ckpt.read_text()
            if self.planner.latent_prior == "data":  # the planner searches where this file says
                from diffskill_ros.models.latent_prior import LATENT_PRIOR_JSON
                prior = self.models_dir() / LATENT_PRIOR_JSON
                d["latent_prior"] = prior.read_text() if prior.is_file() else None
        elif self.method in ("sac", "td3"):
            run = Path(self.rl_run or self.models_dir() / self.method)
            d["models"] = sorted((f.name, f.stat().st_size, f.stat().st_mtime_ns) for f in run.glob("*") if f.is_file()) \
                if run.is_dir() else None
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]

    def models_dir(self) -> Path:
        """The models' run directory."""
        if self.models:
            return Path(self.models)
        return Path(__file__).resolve().parents[2] / "models" / self.task
