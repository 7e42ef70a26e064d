"""CLI: ``python -m diffskill_ros.generate --task Lift --configs 4`` / ``... generate report DIR``."""

from __future__ import annotations

import argparse
import json
import sys


def _gen_parser() -> argparse.ArgumentParser:
    from diffskill_ros.trajopt.config import FAST_ITERATIONS, PRESETS
    p = argparse.ArgumentParser(
        prog="python -m diffskill_ros.generate",
        description="Generate demonstrations by trajectory optimisation (one .npz per (configuration, skill)), "
                    "resuming an existing dataset directory. Subcommand: 'report DIR' summarises a dataset.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--task", required=True, help="task name (LiftSpread, GatherTransport, CutRearrange, Lift, Spread)")
    p.add_argument("--configs", type=int, required=True, help="number of configurations")
    p.add_argument("--tools", nargs="+", default=None, metavar="SKILL",
                   help="skills to demonstrate (tool names, or 'all' for all tools at once); default: every "
                        "single-tool skill of the task")
    p.add_argument("--workers", type=int, default=None,
                   help="local worker processes (default: CPU count; 0 = run in this process)")
    p.add_argument("--out", default=None, help="dataset directory (default: data/<task>_<profile>)")
    p.add_argument("--profile", default="cpu", choices=["cpu", "tiny", "paper"], help="simulator profile")
    p.add_argument("--preset", default="fast", choices=list(PRESETS),
                   help=f"optimiser settings: 'fast' ({FAST_ITERATIONS} it, cosine lr) or 'reference' "
                        "(the original's 200 it, lr 0.02)")
    p.add_argument("--iters", type=int, default=None, help="Adam iterations (default: the preset's)")
    p.add_argument("--skill-iters", nargs="+", default=None, metavar="SKILL=N",
                   help="Adam iterations for some skills, overriding --iters for them (e.g. rolling_pin=80)")
    p.add_argument("--skill-opt", nargs="+", default=None, metavar="SKILL:FIELD=V",
                   help="optimiser settings for some skills: action_hold (steps each action is held, 1 = every "
                        "step free), smooth_weight (weight of sum_t ||a_t+1 - a_t||^2, 0 = off) or lift_restarts (also "
                        "try n inits that raise the tools first, y = +1 for 10, 20, ... steps; the lowest "
                        "objective wins) or side_restarts (also try 2 n inits that move the tools sideways first, "
                        "x = -1 and +1 for 10, 20, ... steps; the lowest objective wins), e.g. "
                        "rolling_pin:action_hold=5 spatula:lift_restarts=2 gripper:side_restarts=1; part of the "
                        "dataset's config hash")
    p.add_argument("--reuse", nargs="+", default=(), metavar="DIR",
                   help="copy finished demos of the same jobs made with the same settings from these datasets "
                        "instead of recomputing them (e.g. the spatula demos when only --skill-iters "
                        "rolling_pin changed)")
    p.add_argument("--horizon", type=int, default=None, help="action steps per demo (default: the task's, 50)")
    p.add_argument("--split", default="train", choices=["train", "val", "test"], help="configuration split")
    p.add_argument("--start", type=int, default=0, help="first configuration index")
    p.add_argument("--stages", nargs="+", default=None, metavar="STAGE",
                   help="only configurations of these stages ('INIT->GOAL', e.g. 'board_sphere->flat_box', or an "
                        "init kind alone); --configs then counts the matching ones from --start on "
                        "(default: every configuration)")
    p.add_argument("--after", default=None, metavar="SKILL",
                   help="chain demos: start each where SKILL's demo of the same configuration (already in --out) "
                        "leaves the dough after the tools reset, as in a plan's second skill (e.g. --tools "
                        "rolling_pin --after spatula); files <split>_<index>_<skill>-after-SKILL.npz")
    p.add_argument("--after-min-ni", type=float, default=None, metavar="X",
                   help="with --after: skip configurations whose earlier demo reached a normalized improvement "
                        "below X (a failed first skill; default: keep all)")
    p.add_argument("--after-policy", default=None, metavar="MODELS",
                   help="with --after: policy chains (DAgger-style) instead of demo chains: start each where "
                        "MODELS' own plan leaves the dough after its first skill, SKILL's policy toward its planned "
                        "subgoal, as evaluate --method diffskill runs it (no earlier demo needed); files "
                        "<split>_<index>_<skill>-after-SKILL-policy-<models id>.npz. --after knife+gripper runs "
                        "the plan's first two skills")
    p.add_argument("--after-plan", type=int, nargs=2, default=(1000, 500), metavar=("SEEDS", "ITERS"),
                   help="with --after-policy: the plan's seeds and Adam iterations (default 1000 500, as evaluate)")
    p.add_argument("--goal-stage", default=None, metavar="STAGE",
                   help="replace each configuration's goal by this later stage of its scene (CutRearrange: cut, "
                        "one_moved, both_moved): chains toward what a plan's later skill aims at, e.g. --stages "
                        "uncut --tools gripper --after knife --goal-stage one_moved, or --stages cut --tools "
                        "gripper --after gripper --goal-stage both_moved; files ...-to-STAGE.npz")
    p.add_argument("--seed", type=int, default=0, help="configuration seed")
    p.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="run the jobs on this Ray cluster (e.g. 127.0.0.1:6379) instead of the local pool")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    return p


def _report_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m diffskill_ros.generate report",
                                description="Summarise a demonstration dataset: per task and skill the number "
                                            "of trajectories, the distribution of final normalized improvement "
                                            "and wall time per trajectory; writes a PNG of a few demos.")
    p.add_argument("dir", help="dataset directory")
    p.add_argument("--png", default=None, help="output PNG (default: DIR/report.png)")
    p.add_argument("--demos", type=int, default=4, help="demos in the PNG")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "report":
        from diffskill_ros.generate.report import format_report, report
        a = _report_parser().parse_args(argv[1:])
        summary = report(a.dir, png=a.png, n_demos=a.demos)
        print(json.dumps(summary, indent=1) if a.json else format_report(summary))
        return 0
    a = _gen_parser().parse_args(argv)
    from diffskill_ros.generate import generate
    from diffskill_ros.models.checkpoint import CheckpointError
    from diffskill_ros.tasks import TASK_NAMES, load_task
    if a.task not in TASK_NAMES:
        print(f"unknown task {a.task!r}; tasks: {', '.join(TASK_NAMES)}", file=sys.stderr)
        return 2
    skills = a.tools
    if skills:
        known = [s.name for s in load_task(a.task).skills]
        bad = [s for s in skills if s not in known]
        if bad:
            print(f"unknown skill(s) {bad} for {a.task}; skills: {known}", file=sys.stderr)
            return 2
    skill_iters = {}
    for item in a.skill_iters or []:
        name, _, n = item.partition("=")
        if not n.isdigit() or int(n) < 1:
            print(f"--skill-iters wants SKILL=N with N >= 1, got {item!r}", file=sys.stderr)
            return 2
        skill_iters[name] = int(n)
    skill_opts: dict = {}
    for item in a.skill_opt or []:
        name, _, rest = item.partition(":")
        field, _, val = rest.partition("=")
        if not name or not field or not val:
            print(f"--skill-opt wants SKILL:FIELD=VALUE (e.g. rolling_pin:action_hold=5), got {item!r}",
                  file=sys.stderr)
            return 2
        skill_opts.setdefault(name, {})[field] = val
    out = a.out or f"data/{a.task}_{a.profile}"
    try:
        summary = generate(a.task, a.configs, out, skills=skills, workers=a.workers, profile=a.profile,
                           preset=a.preset, iterations=a.iters, split=a.split, seed=a.seed, start=a.start,
                           ray_address=a.ray_address, progress=not a.no_progress,
                           horizon=a.horizon, skill_iterations=skill_iters or None, reuse=a.reuse,
                           stages=a.stages, after=a.after,
                           after_min_ni=a.after_min_ni, skill_options=skill_opts or None,
                           after_policy=a.after_policy, after_plan=tuple(a.after_plan), goal_stage=a.goal_stage)
    except (ValueError, FileNotFoundError, CheckpointError) as e:
        print(str(e), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished trajectories are kept; re-run the same command to resume", file=sys.stderr)
        return 130
    if a.json:
        print(json.dumps(summary, indent=1))
    else:
        print(f"{summary['done']} made, {summary['skipped']} already there, {summary['reused']} reused, "
              f"{summary['failed']} failed "
              f"of {summary['total']} in {summary['wall_s']:.1f} s -> {summary['out']}")
        for f, e in summary["errors"].items():
            print(f"  {f}: {e.splitlines()[0]}")
    return 1 if summary["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
