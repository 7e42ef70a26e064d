"""``python -m diffskill_ros.evaluate --task TASK --method M --configs N [--split test] [--through-ros]``.

Runs a method on the first N configurations of a split and writes, under ``--out``:
``<task>_<method>.json`` / ``.md`` (per configuration), ``summary.json`` + ``table.md`` (every
(task, method) evaluated into this folder, shaped like the paper's Table 1 and ablation table),
``<task>_<method>/config_<i>.png`` (plan figure) and ``config_<i>.mp4`` (execution video).

With ``--through-ros`` each episode runs through sim_node + planner_node + policy_node in
lockstep (``ros_tools.episode``, loaded by name: this core library never imports ROS) and gives
the same numbers as the in-process path.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import sys
from pathlib import Path
from typing import Any

from diffskill_ros.evaluation.config import METHOD_NOTES, METHODS, EvalConfig
from diffskill_ros.planning.config import (LAST_SUBGOALS, REPEAT_AUTO, RERANK_AUTO, REWARD_SCALE_AUTO, ExecutorConfig,
                                          PlannerConfig)


def _auto_or(kind: type, auto: float | int):
    """An argparse type for a planner setting that may be 'auto' (-> ``auto``, resolved later
    against the models' planner.json) or a finite ``kind`` (int or float) >= 0."""
    noun = "an integer" if kind is int else "a number"

    def parse(text: str):
        if text == "auto":
            return auto
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected 'auto' or {noun} >= 0, got {text!r}") from None
        if not (0 <= value < float("inf")):  # NaN fails too
            raise argparse.ArgumentTypeError(f"expected 'auto' or a finite {noun.split()[1]} >= 0, got {text!r}")
        return value
    return parse


def build_parser() -> argparse.ArgumentParser:
    """The CLI's parser (defaults from :class:`EvalConfig`, :class:`PlannerConfig`, :class:`ExecutorConfig`)."""
    d, p, e = EvalConfig(), PlannerConfig(), ExecutorConfig()
    ap = argparse.ArgumentParser(prog="python -m diffskill_ros.evaluate", description=__doc__.split("\n\n")[0],
                                 epilog="methods:\n" + "\n".join(f"  {m}: {METHOD_NOTES[m]}" for m in METHODS),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default=d.task, help=f"task name (default {d.task})")
    ap.add_argument("--method", default=d.method, choices=METHODS, help=f"method (default {d.method})")
    ap.add_argument("--configs", type=int, default=d.configs, help=f"number of configurations (default {d.configs})")
    ap.add_argument("--start", type=int, default=d.start,
                    help="first configuration index (default 0); runs over disjoint ranges can share --out")
    ap.add_argument("--fresh", action="store_true",
                    help="rerun every episode (default: reuse finished episodes with the same settings)")
    ap.add_argument("--split", default=d.split, help=f"configuration split (default {d.split})")
    ap.add_argument("--seed", type=int, default=d.seed, help="configuration seed (default 0)")
    ap.add_argument("--profile", default=d.profile, help=f"simulator profile (default {d.profile})")
    ap.add_argument("--models", default=None, help="training run directory (default models/<task>)")
    ap.add_argument("--out", default=d.out, help=f"output directory (default {d.out})")
    ap.add_argument("--through-ros", action="store_true", help="run through sim_node + planner_node + policy_node")
    ap.add_argument("--seeds", type=int, default=p.n_seeds, help=f"planner seeds per tool sequence ({p.n_seeds})")
    ap.add_argument("--iterations", type=int, default=p.iterations, help=f"planner Adam iterations ({p.iterations})")
    ap.add_argument("--lr", type=float, default=p.lr, help=f"planner Adam lr ({p.lr})")
    ap.add_argument("--horizon", type=int, default=p.horizon, help="skills per plan (0 = the task's num_stages)")
    ap.add_argument("--dtype", default=p.dtype, choices=("auto", "float32", "bfloat16"), help="planner precision")
    ap.add_argument("--objective", default="auto", choices=("product", "log", "auto"),
                    help="planner loss: the reference's product, or its log (gradients where a feasibility is ~0); "
                         "default auto: the models' planner.json, else product")
    ap.add_argument("--latent-prior", default="auto", choices=("standard", "data", "auto"),
                    help="where the planner searches: N(0, I) and ||z||^2 <= M (standard, the reference), or the "
                         "training images' latent distribution (data: the models' latent_prior.json); default "
                         "auto: the models' planner.json, else standard")
    ap.add_argument("--rerank", type=_auto_or(int, RERANK_AUTO), default=RERANK_AUTO, metavar="M",
                    help="re-score each sequence's best M seeds at the latents of their decoded subgoal images "
                         "and choose by that (0 = off, the reference); default auto: the models' planner.json, "
                         "else 0")
    ap.add_argument("--reward-scale", type=_auto_or(float, REWARD_SCALE_AUTO), default=REWARD_SCALE_AUTO, metavar="S",
                    help=f"planner reward weight: r_bar = exp(S * min(R, 0)) ({p.reward_scale:g}, the reference); "
                         f"higher trades the subgoals' feasibility for reaching the goal; default auto: the "
                         f"models' planner.json, else {p.reward_scale:g}")
    ap.add_argument("--last-subgoal", default="auto", choices=LAST_SUBGOALS,
                    help="the last skill's goal image: its decoded subgoal (the reference), the goal image itself, "
                         "or the goal through the VAE (goal_decoded); default auto: the models' planner.json, "
                         "else decoded")
    ap.add_argument("--planner-autograd", action="store_true",
                    help="planner gradients by autograd over the whole batch instead of the fused chunked kernel "
                         "(same loss; slower on CPU)")
    ap.add_argument("--max-steps", type=int, default=e.max_steps, help=f"policy steps per skill ({e.max_steps})")
    ap.add_argument("--last-max-steps", type=int, default=e.last_max_steps,
                    help="policy steps of the plan's last skill (default 0: --max-steps)")
    ap.add_argument("--stop-ratio", type=float, default=e.stop_ratio,
                    help="plan monitor: before each skill after the first, end the plan when the planner's score of "
                         "stopping there beats stop-ratio x its score of the remaining skills, both from the current "
                         "observation (default 0: never; 1: whichever scores higher)")
    ap.add_argument("--repeat-last", type=int, default=REPEAT_AUTO,
                    help="run the plan's last skill this many more times, each after a tool reset, toward the same "
                         "subgoal (0: the reference); default auto: the models' planner.json, else 0")
    ap.add_argument("--zero-steps", type=int, default=e.zero_steps, help=f"settling steps per skill ({e.zero_steps})")
    ap.add_argument("--done-threshold", type=float, default=e.done_threshold,
                    help=f"a skill ends early once its done probability is >= this ({e.done_threshold}, the "
                         f"reference); above 1: never early, every skill runs --max-steps")
    ap.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads (default 1)")
    ap.add_argument("--ni-every", type=int, default=d.ni_every, help="metric every n steps (default 10)")
    ap.add_argument("--no-figure", action="store_true", help="skip the plan figures")
    ap.add_argument("--no-video", action="store_true", help="skip the MP4s")
    ap.add_argument("--oracle-preset", default=d.oracle_preset, choices=("fast", "reference"),
                    help=f"trajopt_oracle settings (default {d.oracle_preset}: the demo generator's; reference: "
                         f"the original's, ~1 h per episode on a 2-core CPU)")
    ap.add_argument("--oracle-iterations", type=int, default=None,
                    help="trajopt_oracle Adam iterations (default: the preset's)")
    ap.add_argument("--rl-run", default=None, help="sac/td3 run directory (default <models>/<method>)")
    ap.add_argument("--reuse-plans", default=None, metavar="DIR",
                    help="execute the plans of an earlier evaluation (its --out, or its <task>_<method> folder) "
                         "where they were made with the same models, planner search settings and configuration, "
                         "instead of planning again: execution-only ablations (--last-subgoal, --max-steps, --last-max-steps, "
                         "--stop-ratio, --repeat-last, --zero-steps, --done-threshold) in seconds per episode; other episodes are planned")
    return ap


def config_from_args(a: argparse.Namespace) -> EvalConfig:
    """EvalConfig from parsed arguments."""
    return EvalConfig(
        task=a.task, method=a.method, configs=a.configs, start=a.start, split=a.split, seed=a.seed, profile=a.profile,
        models=a.models, out=a.out, through_ros=a.through_ros,
        planner=PlannerConfig(horizon=a.horizon, n_seeds=a.seeds, iterations=a.iterations, lr=a.lr, dtype=a.dtype,
                              reward_scale=a.reward_scale, objective=a.objective, fused=not a.planner_autograd, rerank=a.rerank,
                              last_subgoal=a.last_subgoal, latent_prior=a.latent_prior),
        executor=ExecutorConfig(max_steps=a.max_steps, zero_steps=a.zero_steps, done_threshold=a.done_threshold,
                              last_max_steps=a.last_max_steps, stop_ratio=a.stop_ratio,
                              repeat_last=a.repeat_last),
        threads=a.threads,
        ni_every=a.ni_every, figure=not a.no_figure, video=not a.no_video, oracle_preset=a.oracle_preset, oracle_iterations=a.oracle_iterations,
        rl_run=a.rl_run, reuse_plans=a.reuse_plans)


def _read_episode(path: Path, configuration: str, fingerprint: str | None = None) -> dict[str, Any] | None:
    """The saved episode at ``path`` (``{"fingerprint", "plan_fingerprint", "configuration", "row"}``)
    if it ran on the same configuration (``Configuration.content_sha256``: a generator change can
    redraw index i) and, where given, with the same ``fingerprint``; else None."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # absent or unreadable (a kill mid-write leaves only a temp file): rerun it
    if not isinstance(doc, dict) or not isinstance(doc.get("row"), dict) or doc.get("configuration") != configuration:
        return None
    if fingerprint is not None and doc.get("fingerprint") != fingerprint:
        return None
    return doc


def _reused_plan(cfg, index: int, plan_fingerprint: str, configuration: str) -> tuple[dict[str, Any] | None, str]:
    """(the plan of configuration ``index`` in ``cfg.reuse_plans`` or None, where it came from or why not)."""
    root = Path(cfg.reuse_plans)
    path = next((d / f"config_{index}.json" for d in (root, root / f"{cfg.task}_{cfg.method}")
                 if (d / f"config_{index}.json").exists()), None)
    if path is None:
        return None, f"no config_{index}.json in {root}"
    doc = _read_episode(path, configuration)
    if doc is None:
        return None, f"{path} is unreadable or of another configuration"
    if "plan_fingerprint" not in doc:
        return None, (f"{path} predates plan fingerprints: rerun its own evaluation command once (it reuses its "
                      f"episodes and adds them)")
    if doc["plan_fingerprint"] != plan_fingerprint or not isinstance(doc["row"].get("plan"), dict):
        return None, f"{path} was planned with other models or planner settings"
    return doc["row"]["plan"], str(path)


def _save_episode(path: Path, fingerprint: str, plan_fingerprint: str | None, configuration: str,
                  row: dict[str, Any]) -> None:
    from diffskill_ros.data.trajectory import atomic_write_bytes
    from diffskill_ros.evaluation.report import json_default
    saved = {"fingerprint": fingerprint, "configuration": configuration, "row": row}
    if plan_fingerprint is not None:
        saved["plan_fingerprint"] = plan_fingerprint
    atomic_write_bytes(path, lambda f: f.write(json.dumps(saved, default=json_default).encode()))


def run_evaluation(cfg: EvalConfig, log=print, fresh: bool = False) -> dict[str, Any]:
    """Evaluate ``cfg.method`` on configurations ``cfg.indices()``; returns the run's JSON document.

    Each finished episode's row is written atomically to ``<media>/config_<i>.json`` together
    with :meth:`EvalConfig.fingerprint`; a later run with the same settings reuses it (unless
    ``fresh``), so a killed evaluation resumes and disjoint ``start`` ranges can run in parallel.
    A planning method's episodes also carry :meth:`EvalConfig.plan_fingerprint` (added to older
    files when they are reused), which ``cfg.reuse_plans`` matches to execute their plans again.

    Raises:
        FileNotFoundError / CheckpointError: models missing (see scripts/train_bundled.sh).
        RuntimeError: a baseline's package is missing.
    """
    import torch

    from diffskill_ros.evaluation.episode import EpisodeRunner, Episode, check_reused_plan, goal_centroid, score_frames
    from diffskill_ros.evaluation.config import PLANNING_METHODS
    from diffskill_ros.evaluation.report import plan_figure, write_run, write_video
    from diffskill_ros.losses import success
    from diffskill_ros.models import load_skill_models
    from diffskill_ros.tasks import load_task
    from diffskill_ros.tasks.generators import make_configuration

    torch.set_num_threads(cfg.threads)
    task = load_task(cfg.task)
    models = None
    if cfg.model_parts():
        if not (cfg.models_dir() / "checkpoint.json").exists():
            raise FileNotFoundError(f"no models in {cfg.models_dir()}: pass --models RUN_DIR or build the "
                                    f"bundled ones with scripts/train_bundled.sh")
        models = load_skill_models(cfg.models_dir(), parts=cfg.model_parts())
    out = Path(cfg.out)
    media = out / f"{cfg.task}_{cfg.method}{'_ros' if cfg.through_ros else ''}"
    rows = []
    runner = env = None
    fingerprint = cfg.fingerprint()
    plan_fp = cfg.plan_fingerprint() if cfg.method in PLANNING_METHODS else None
    for i in cfg.indices():
        row_path = media / f"config_{i}.json"
        conf = make_configuration(task, cfg.split, i, cfg.seed, profile=cfg.profile)
        conf_sha = conf.content_sha256()
        doc = None if fresh else _read_episode(row_path, conf_sha, fingerprint)
        if doc is not None:
            row = doc["row"]
            if plan_fp is not None and doc.get("plan_fingerprint") != plan_fp:
                # made with these very settings before plans were fingerprinted: record it, so that
                # its plan can be reused
                _save_episode(row_path, fingerprint, plan_fp, conf_sha, row)
            rows.append(row)
            log(f"{cfg.task} {cfg.method} config {i}: NI {row['normalized_improvement']:.3f} (finished earlier, "
                f"{row_path})")
            continue
        if cfg.through_ros:
            ros = importlib.import_module("ros_tools.episode")
            frames, plan, subgoals, goal, wall = ros.run_episode(cfg, i)
            ni, final = score_frames(task, conf, frames, cfg)
            ep = Episode(i, conf.stage, cfg.method, plan, subgoals, goal, frames, ni, final, success(task, final),
                         wall, {"through_ros": True}, goal_centroid=goal_centroid(conf))
        else:
            if runner is None:
                from diffskill_ros.sim.env import DoughEnv
                env = DoughEnv(task, cfg.profile)
                runner = EpisodeRunner(cfg, task, env, models)
            plan = None
            if cfg.reuse_plans is not None:
                plan, source = _reused_plan(cfg, i, plan_fp, conf_sha)
                if plan is not None:
                    try:
                        check_reused_plan(plan, runner.H, len(runner.names), models.config.vae.latent_dim)
                    except ValueError as exc:
                        plan, source = None, f"{source} holds a malformed plan: {exc}"
                log(f"{cfg.task} {cfg.method} config {i}: " + (f"executing the plan of {source}" if plan is not None
                                                              else f"planning ({source})"))
            ep = runner.run(conf, reuse_plan=plan)
            if plan is not None:
                ep.plan = {**plan, "reused_from": source}
        if cfg.figure:
            plan_figure(media / f"config_{i}.png", ep, last_subgoal=cfg.planner.last_subgoal)
        if cfg.video:
            write_video(media / f"config_{i}.mp4", ep, cfg.fps)
        rows.append(ep.summary())
        _save_episode(row_path, fingerprint, plan_fp, conf_sha, rows[-1])
        log(f"{cfg.task} {cfg.method} config {i} ({conf.stage}): NI {ep.final_ni:.3f}"
            f"{' success' if ep.success else ''}, plan {(ep.plan or {}).get('skills')}, {ep.wall_s:.1f} s")
    meta = {"config": dataclasses.asdict(cfg), "models": str(cfg.models_dir()), "media": str(media)}
    doc = write_run(out, cfg.task, cfg.method + ("_ros" if cfg.through_ros else ""), rows, meta)
    log(f"{cfg.task} {cfg.method}: NI {doc['ni_mean']:.3f} ± {doc['ni_std']:.3f}, success "
        f"{100 * doc['success_rate']:.0f}% over {doc['n']}; tables in {out}/table.md, figures/videos in {media}")
    return doc


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    a = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(a)
    except ValueError as exc:
        print(f"evaluate: {exc}", file=sys.stderr)
        return 2
    try:
        doc = run_evaluation(cfg, fresh=a.fresh)
    except (FileNotFoundError, RuntimeError) as exc:
        print(f"evaluate: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({k: doc[k] for k in ("task", "method", "n", "ni_mean", "ni_std", "success_rate")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
