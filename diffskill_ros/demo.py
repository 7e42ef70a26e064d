"""The main job: DiffSkill on a LiftSpread test configuration through the full ROS 2 stack.

By default it launches ``sim_node``, ``planner_node`` and ``policy_node`` as processes (lockstep,
localhost-only discovery, a free ROS_DOMAIN_ID), plans the tool sequence and subgoals with the
bundled models (``models/<task>``), executes the plan with the skill policies, and prints the
normalized improvement and where the plan figure and the execution video are. The same episode
as ``python -m diffskill_ros.evaluate --through-ros --configs 1``.

``--scripted`` instead runs the simulator alone (no ROS, no models): a scripted spatula lift on a
configuration whose dough starts on the spatula, written as an RGB-D PNG strip.

Usage::

    python -m diffskill_ros.demo [--task LiftSpread] [--index 0] [--out out/demo] [--in-process]
    python -m diffskill_ros.demo --scripted [--index 0] [--profile cpu]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from diffskill_ros.config import PROFILES


def scripted_lift(task, steps: int = 50) -> np.ndarray:
    """(steps, A) actions: spatula up at half speed, a short pause, then over the board.

    One action step is 2 ms of dough time, so action 1 moves the spatula at 5 m/s: lifting at
    full speed and stopping throws the dough off (it keeps rising and loses contact). Half speed
    and a pause let it settle before the spatula carries it sideways.
    """
    sl = task.action_slices()["spatula"]
    names = task.tool("spatula").action.names
    ix, iy = (sl.start + names.index(n) for n in ("x", "y"))
    a = np.zeros((steps, task.action_dim))
    up, pause = int(0.44 * steps), int(0.06 * steps)
    a[:up, iy] = 0.5
    a[up + pause:, ix] = -1.0
    return a


def find_configuration(task, split: str, stage_prefix: str, start: int = 0, profile="cpu"):
    """The first configuration of ``split`` from index ``start`` whose stage starts with ``stage_prefix``."""
    from diffskill_ros.tasks.generators import make_configuration, split_size
    for i in range(start, split_size(task, split)):
        cfg = make_configuration(task, split, i, profile=profile)
        if cfg.stage.startswith(stage_prefix):
            return cfg
    raise RuntimeError(f"no {split} configuration of {task.name} starts with {stage_prefix!r}")


def run_stack(args) -> int:
    """One DiffSkill episode through sim_node + planner_node + policy_node (or in process)."""
    from diffskill_ros.evaluate import run_evaluation
    from diffskill_ros.evaluation import EvalConfig

    cfg = EvalConfig(task=args.task, method="diffskill", configs=1, start=args.index, split=args.split,
                     profile=args.profile, models=args.models, out=args.out, through_ros=not args.in_process)
    if not (cfg.models_dir() / "checkpoint.json").exists():
        print(f"demo: no bundled models in {cfg.models_dir()} (build them with scripts/train_bundled.sh, "
              f"or run --scripted)", file=sys.stderr)
        return 1
    path = "sim_node + planner_node + policy_node (ROS 2, lockstep)" if cfg.through_ros else "in process"
    print(f"{cfg.task} {cfg.split}[{cfg.start}]: planning and executing DiffSkill {path}, models {cfg.models_dir()}",
          flush=True)
    t0 = time.perf_counter()
    try:
        doc = run_evaluation(cfg, fresh=True, log=lambda s: print(s, flush=True))
    except (FileNotFoundError, RuntimeError) as exc:
        print(f"demo: {exc}", file=sys.stderr)
        return 1
    ep = doc["episodes"][0]
    media = Path(doc["meta"]["media"])
    summary = {"task": cfg.task, "configuration": f"{cfg.split}[{cfg.start}] {ep['stage']}",
               "plan": ep["plan"]["skills"], "normalized_improvement": ep["normalized_improvement"],
               "success": ep["success"], "through_ros": cfg.through_ros,
               "plan_figure": str(media / f"config_{cfg.start}.png"), "video": str(media / f"config_{cfg.start}.mp4"),
               "table": str(Path(cfg.out) / "table.md"), "total_seconds": time.perf_counter() - t0}
    repeats = cfg.executor.repeat_last
    print(f"plan: {' -> '.join(summary['plan'])}"
          + (f" (its last skill {1 + repeats} times: the models' planner.json repeat_last {repeats})" if repeats else ""))
    print(f"normalized improvement {summary['normalized_improvement']:.3f} "
          f"({'success' if ep['success'] else 'no success'} at threshold {_threshold(cfg.task)})")
    print(f"plan figure: {summary['plan_figure']}")
    print(f"video:       {summary['video']}")
    if args.json:
        print(json.dumps(summary))
    return 0


def _threshold(task_name: str) -> float:
    from diffskill_ros.tasks import load_task
    return load_task(task_name).success_threshold


def main(argv: list[str] | None = None) -> int:
    """Run the demo; returns the process exit code."""
    ap = argparse.ArgumentParser(prog="python -m diffskill_ros.demo", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n\n".join(__doc__.split("\n\n")[1:3]))
    ap.add_argument("--task", default="LiftSpread", help="task name (default LiftSpread)")
    ap.add_argument("--split", default="test", choices=["train", "val", "test"])
    ap.add_argument("--index", type=int, default=0,
                    help="configuration index (--scripted: search for a spatula configuration from here)")
    ap.add_argument("--scripted", action="store_true", help="simulator only: a scripted spatula lift, no ROS/models")
    ap.add_argument("--in-process", action="store_true", help="run the DiffSkill episode without ROS")
    ap.add_argument("--models", default=None, help="models directory (default the bundled models/<task>)")
    ap.add_argument("--profile", default="cpu", choices=sorted(PROFILES), help="simulation profile")
    ap.add_argument("--steps", type=int, default=50, help="action steps (default 50)")
    ap.add_argument("--out", default="out/demo", help="output folder (tables, plan figure, video; --scripted: PNG strip)")
    ap.add_argument("--json", action="store_true", help="print one JSON line with the results")
    args = ap.parse_args(argv)
    if not args.scripted:
        return run_stack(args)

    from diffskill_ros.losses.metrics import ShapeMetric, success
    from diffskill_ros.render import save_strip
    from diffskill_ros.sim.env import DoughEnv
    from diffskill_ros.tasks import load_task

    task = load_task(args.task)
    cfg = find_configuration(task, args.split, "spatula", args.index, args.profile)
    t0 = time.perf_counter()
    env = DoughEnv(task, args.profile)
    env.reset(cfg)
    metric = ShapeMetric(task.loss)
    d0 = metric.reset(cfg.init_particles, cfg.goal_particles, rng=cfg.index)
    frames, labels = [env.render()], ["t=0"]
    actions = scripted_lift(task, args.steps)
    t_sim = time.perf_counter()
    for t, a in enumerate(actions, 1):
        env.step(a)
        if t % 10 == 0 or t == len(actions):
            frames.append(env.render())
            labels.append(f"t={t}")
    t_sim = time.perf_counter() - t_sim
    frames.append(env.goal_images())
    labels.append("goal")
    ni = metric.normalized_improvement(env.particles())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    strip = out / f"{task.name}_{cfg.split}{cfg.index}_scripted_lift.png"
    save_strip(strip, frames, labels)
    summary = {
        "task": task.name, "configuration": f"{cfg.split}[{cfg.index}] {cfg.stage}", "particles": env.n_particles,
        "d0": d0, "normalized_improvement": ni, "success": success(task, ni),
        "sim_seconds": t_sim, "ms_per_step": 1e3 * t_sim / len(actions),
        "total_seconds": time.perf_counter() - t0, "strip": str(strip),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"{task.name} {summary['configuration']}: {env.n_particles} particles, {len(actions)} steps "
          f"({summary['ms_per_step']:.1f} ms/step)")
    print(f"normalized improvement {ni:.3f} (success threshold {task.success_threshold})")
    print(f"RGB-D strip: {strip}")
    if args.json:
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
