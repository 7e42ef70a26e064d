"""Benchmarks: ``python -m diffskill_ros.bench NAME [--task T] [--json]``.

Each capability has one benchmark that prints its figures (and one JSON line with ``--json``):

- ``sim``: forward ms per action step, ns per particle-substep forward (env.step, and the MPM
  kernel alone) and backward, render ms per frame, forward+backward seconds of a 50-step horizon,
  peak memory, kernel compile times (cold in a fresh cache, and cached), per task at the CPU profile.
  Rollout times are the best of ``--repeats`` runs and forward times the best of 5x as many (a
  shared machine varies by tens of percent from one minute to the next, and a 20-step forward run
  takes ~50 ms: more of them cost little and find a quiet moment more surely; their median is
  reported too); ``cpu_reference_ms`` (a fixed pure-Python loop) puts
  figures from different machines on one scale.
- ``render``, ``trajopt``, ``train``, ``gym``, ``ros``, ``planner``, ``policy``: delegate to the
  owning package's bench function (each reports its own figures).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from typing import Any, Callable

import numpy as np


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _compile_probe(task_name: str, profile: str) -> dict[str, float]:
    """Time the first forward step and first backward of a fresh process (run as a subprocess)."""
    import torch

    from diffskill_ros.sim.env import DoughEnv
    from diffskill_ros.tasks import load_task
    from diffskill_ros.tasks.generators import make_configuration

    task = load_task(task_name)
    t0 = time.perf_counter()
    env = DoughEnv(task, profile)
    env.reset(make_configuration(task, "test", 0, profile=profile))
    env.step(np.zeros(env.action_dim))
    t1 = time.perf_counter()
    actions = torch.zeros(1, env.action_dim, dtype=torch.float64, requires_grad=True)
    states, _ = env.rollout(actions)
    states[-1].x.sum().backward()
    t2 = time.perf_counter()
    return {"forward_compile_s": t1 - t0, "backward_compile_s": t2 - t1, "total_compile_s": t2 - t0}


def _measure_compile(task_name: str, profile: str) -> dict[str, float]:
    """Cold (empty Taichi offline cache) and cached compile times, each in a fresh process."""
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, DIFFSKILL_TAICHI_CACHE=cache)
        for label in ("cold", "cached"):
            r = subprocess.run([sys.executable, "-m", "diffskill_ros.bench", "_compile_probe", "--task", task_name,
                                "--profile", profile], env=env, capture_output=True, text=True, check=True)
            probe = json.loads(r.stdout.strip().splitlines()[-1])
            out.update({f"{k.replace('_s', '')}_{label}_s": v for k, v in probe.items()})
    return out


def cpu_reference_ms(repeats: int = 5) -> float:
    """Single-thread speed of this machine: the fastest of ``repeats`` runs of ``sum(range(2e6))``, ms.

    Printed beside every timing so that figures from different machines (or one shared machine
    at different moments: 2-4x apart here) can be compared: divide by it.
    """
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        sum(range(2_000_000))
        best = min(best, time.perf_counter() - t)
    return best * 1e3


def bench_sim(task_name: str = "LiftSpread", profile: str = "cpu", steps: int = 20, horizon: int = 50,
              compile_times: bool = True, repeats: int = 3) -> dict[str, Any]:
    """Simulator figures for one task (see module docstring); forward times (env.step and kernel,
    ``steps`` action steps each) are the best of ``5 * repeats`` runs, rollout times of ``repeats``."""
    import taichi as ti
    import torch

    from diffskill_ros.sim.env import DoughEnv
    from diffskill_ros.tasks import load_task
    from diffskill_ros.tasks.generators import make_configuration

    task = load_task(task_name)
    env = DoughEnv(task, profile)
    cfg = make_configuration(task, "test", 0, profile=profile)
    env.reset(cfg)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.3, 0.3, size=(horizon, env.action_dim))
    env.step(actions[0])  # compile / warm up
    start = env.get_state()
    # The MPM substeps alone: the fused kernel from frame 0 with fixed collider poses; the rest
    # of env.step is tool kinematics, the frame copies and the health check.
    solver = env.solver
    poses = env.rig.step(env._tools, np.zeros(env.action_dim))[:2]
    solver.advance(*poses)
    fwd_runs, kernel_runs = [], []
    for _ in range(5 * repeats):  # the same `steps` actions from the same state each time
        env.set_state(start)
        ti.sync()
        t = time.perf_counter()
        for a in actions[1:steps + 1]:
            env.step(a)
        ti.sync()
        fwd_runs.append((time.perf_counter() - t) / steps)
        t = time.perf_counter()
        for _ in range(steps):
            solver.advance(*poses)
        ti.sync()
        kernel_runs.append((time.perf_counter() - t) / steps)
    fwd_step, kernel_step = min(fwd_runs), min(kernel_runs)
    n, S = env.n_particles, env.res.substeps

    env.render()
    t = time.perf_counter()
    for _ in range(20):
        env.render()
    render_ms = (time.perf_counter() - t) / 20 * 1e3

    a = torch.tensor(actions, dtype=torch.float64, requires_grad=True)
    env.reset(cfg)
    states, _ = env.rollout(a[:2])  # warm up the backward kernels
    states[-1].x.sum().backward()
    rss0 = _peak_rss_mb()
    # The fastest of `repeats` rollouts: shared machines vary by tens of percent from one
    # minute to the next, and the minimum is the least disturbed run.
    fwds, bwds = [], []
    for _ in range(repeats):
        env.reset(cfg)
        a.grad = None
        t = time.perf_counter()
        states, _ = env.rollout(a)
        fwds.append(time.perf_counter() - t)
        loss = sum(s.x[:, 1].mean() for s in states[1:])
        t = time.perf_counter()
        loss.backward()
        bwds.append(time.perf_counter() - t)
    t_fwd, t_bwd = min(fwds), min(bwds)
    tape_mb = sum(sum(v.numel() * v.element_size() for v in (s.x, s.v, s.C, s.F)) for s in states) / 2**20
    out = {
        "task": task_name, "profile": profile, "cpu_reference_ms": cpu_reference_ms(),
        "particles": n, "substeps": S,
        "grid": list(env.res.grid_shape), "dx": env.res.dx, "dt": env.res.dt,
        "forward_ms_per_step": fwd_step * 1e3,
        "forward_ns_per_particle_substep": fwd_step / (n * S) * 1e9,
        "forward_kernel_ns_per_particle_substep": kernel_step / (n * S) * 1e9,
        "forward_repeats": len(fwd_runs),
        "forward_ns_per_particle_substep_median": float(np.median(fwd_runs)) / (n * S) * 1e9,
        "backward_ns_per_particle_substep": t_bwd / horizon / (n * S) * 1e9,
        "backward_over_forward": t_bwd / t_fwd,
        "horizon": horizon, "rollout_repeats": repeats, "rollout_forward_s": t_fwd, "rollout_backward_s": t_bwd,
        "rollout_forward_backward_s": t_fwd + t_bwd,
        "render_ms_per_frame": render_ms,
        "tape_checkpoints_mb": tape_mb, "peak_rss_mb": max(rss0, _peak_rss_mb()),
    }
    if compile_times:
        out.update(_measure_compile(task_name, profile))
    return out


def _print_table(d: dict[str, Any]) -> None:
    width = max(len(k) for k in d)
    for k, v in d.items():
        val = f"{v:.4g}" if isinstance(v, float) else v
        print(f"  {k:<{width}}  {val}")


def _delegate(module: str, fn: str, **kwargs) -> dict[str, Any]:
    import importlib
    return getattr(importlib.import_module(module), fn)(**kwargs)


BENCHES: dict[str, Callable[[argparse.Namespace], Any]] = {
    "sim": lambda a: [bench_sim(t, a.profile, compile_times=not a.no_compile, repeats=a.repeats) for t in a.tasks],
    "render": lambda a: _delegate("diffskill_ros.render.renderer", "bench_render"),
    "trajopt": lambda a: [_delegate("diffskill_ros.trajopt.bench", "bench_trajopt", task=t, profile=a.profile)
                          for t in a.tasks],
    "train": lambda a: _delegate("diffskill_ros.train.bench", "bench_train"),
    "gym": lambda a: _delegate("diffskill_ros.rl.bench", "bench_gym", task=a.task, profile=a.profile),
    "ros": lambda a: _delegate("ros_tools.bench", "ros_benchmark"),
    "planner": lambda a: _delegate("diffskill_ros.planning", "bench_planner", task=a.task, models_dir=a.models,
                                   threads=a.threads, fused=not a.autograd, dtype=a.dtype),
    "policy": lambda a: _delegate("diffskill_ros.planning", "bench_policy", task=a.task, models_dir=a.models,
                                  threads=a.threads),
}


def main(argv: list[str] | None = None) -> int:
    """Run one benchmark; print a table (and a JSON line with --json)."""
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_compile_probe"]:  # internal: run in a fresh process by _measure_compile
        ap = argparse.ArgumentParser()
        ap.add_argument("--task")
        ap.add_argument("--profile")
        a = ap.parse_args(argv[1:])
        print(json.dumps(_compile_probe(a.task, a.profile)))
        return 0
    ap = argparse.ArgumentParser(prog="python -m diffskill_ros.bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("name", choices=sorted(BENCHES), help="what to benchmark")
    ap.add_argument("--task", default=None, help="task name, or 'all' (sim, trajopt); default LiftSpread, or for "
                                                 "planner and policy with --models the models' own task")
    ap.add_argument("--profile", default="cpu", help="simulation profile (sim)")
    ap.add_argument("--no-compile", action="store_true", help="skip the cold/cached compile measurement (sim)")
    ap.add_argument("--repeats", type=int, default=3, help="runs of each 50-step rollout timing, the best reported; 5x as many 20-step forward runs (sim)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (planner, policy; default 1)")
    ap.add_argument("--models", default=None, help="trained models directory (planner, policy; the planner then runs with "
                                                     "its planner.json settings, as planner_node does; default untrained "
                                                     "heads of the task's layout: timing does not depend on weights)")
    ap.add_argument("--dtype", default="auto", choices=("auto", "float32", "bfloat16"),
                    help="planner precision (default auto: bfloat16 on CPUs with native bf16, e.g. AVX512-BF16, "
                         "else float32, as evaluate and planner_node)")
    ap.add_argument("--autograd", action="store_true",
                    help="planner: time the autograd path instead of the fused loss-and-gradient (PlannerConfig.fused)")
    ap.add_argument("--json", action="store_true", help="also print one JSON line")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    if args.threads < 1:
        ap.error("--threads must be >= 1")
    from diffskill_ros.tasks import TASK_NAMES
    if args.task is None and args.name not in ("planner", "policy"):  # those two default to their models' task
        args.task = "LiftSpread"
    args.tasks = list(TASK_NAMES) if args.task == "all" else [args.task]
    try:
        result = BENCHES[args.name](args)
    except ValueError as e:  # bad input (a task the models do not match, ...): a usage error, not a traceback
        ap.error(str(e))
    for r in result if isinstance(result, list) else [result]:
        print(f"bench {args.name}:")
        _print_table(r)
    if args.json:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
