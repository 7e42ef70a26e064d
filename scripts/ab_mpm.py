"""In-process A/B of the MPM step: this tree's ``MPMSolver`` against another version of ``mpm.py``.

A shared 2-core machine's speed wanders by tens of percent from one minute to the next, more
than most kernel changes gain, so two benchmark processes run one after the other cannot tell
a 5% change. Here both solvers live in one process and alternate over the same recorded action
steps (poses captured from ``DoughEnv.step`` with random actions, so tools move and touch the
dough), and the paired ratios cancel the drift.

Usage::

    git show HEAD~1:diffskill_ros/sim/mpm.py > /tmp/mpm_old.py
    python scripts/ab_mpm.py --baseline /tmp/mpm_old.py --task CutRearrange

Prints ns per particle-substep of each (min and median over rounds), the median of the paired
new/old ratios, and whether the two end states are bitwise equal.
"""

from __future__ import annotations

import argparse
import importlib.util
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", required=True, help="path of the other mpm.py (e.g. from git show)")
    ap.add_argument("--task", default="LiftSpread", help="task name (default LiftSpread)")
    ap.add_argument("--steps", type=int, default=20, help="recorded action steps per round (default 20)")
    ap.add_argument("--rounds", type=int, default=21, help="alternating rounds (default 21)")
    ap.add_argument("--profile", default="cpu", help="simulator profile (default cpu)")
    a = ap.parse_args()

    import taichi as ti

    from diffskill_ros.sim.env import DoughEnv
    from diffskill_ros.tasks import load_task
    from diffskill_ros.tasks.generators import make_configuration

    spec = importlib.util.spec_from_file_location("baseline_mpm", a.baseline)
    base_mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(base_mod)

    task = load_task(a.task)
    env = DoughEnv(task, a.profile)
    env.reset(make_configuration(task, "test", 0, profile=a.profile))
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.3, 0.3, size=(a.steps + 1, env.action_dim))
    env.step(actions[0])
    new = env.solver
    start = new.read_frame(new.HOME)
    poses, advance = [], new.advance

    def record(pos, quat, **kw):
        poses.append((np.array(pos), np.array(quat)))
        return advance(pos, quat, **kw)

    new.advance = record
    for act in actions[1:]:
        env.step(act)
    new.advance = advance
    old = base_mod.MPMSolver(new.res, new.physics, new.colliders, new.capacity, serial=True)
    old.load(*start, frame=old.HOME)

    def run(s) -> tuple[float, np.ndarray]:
        s.write_frame(s.HOME, *start)
        ti.sync()
        t = time.perf_counter()
        for p, q in poses:
            s.advance(p, q, src=s.HOME, dst=s.HOME)
        ti.sync()
        return (time.perf_counter() - t) / len(poses), s.read_frame(s.HOME)[0]

    (_, x_old), (_, x_new) = run(old), run(new)  # warm up (compiles)
    t_old, t_new = [], []
    for i in range(a.rounds):  # alternate which goes first
        pair = (old, new) if i % 2 else (new, old)
        times = {id(s): run(s)[0] for s in pair}
        t_old.append(times[id(old)])
        t_new.append(times[id(new)])
    k = 1e9 / (new.n * new.S)
    t_old, t_new = np.array(t_old) * k, np.array(t_new) * k
    print(f"{a.task}: {new.n} particles x {new.S} substeps, {len(poses)} steps x {a.rounds} rounds")
    print(f"  baseline  min {t_old.min():6.1f}  median {np.median(t_old):6.1f} ns per particle-substep")
    print(f"  this tree min {t_new.min():6.1f}  median {np.median(t_new):6.1f}")
    print(f"  this / baseline, paired median {np.median(t_new / t_old):.3f}; end states bitwise equal: "
          f"{np.array_equal(x_old, x_new)} (max |dx| {np.abs(x_old - x_new).max():.1e} m)")


if __name__ == "__main__":
    main()
