"""Open-loop action fit: does a skill policy reproduce its demos' actions, on training and held-out demos?

``python -m diffskill_ros.evaluation.action_fit --data D --models R [--skills S ...] [--json]``
feeds each demo's frames with the demo's own goal image to the skill's policy (no simulator, no
compounding) and compares the actions it outputs with the demo's, per action dimension: the two
standard deviations, the correlation, the least-squares slope of the policy's action on the
demo's (1: the demos' amplitude; toward 0: actions shrunk to their mean) and the MSE. Rows are
per skill and per split of the run's own skills stage (``train`` / ``val``; ``all`` for a
dataset the run was not trained on, or where the split cannot be rebuilt).

A policy that fits its training demos and not its held-out ones overfits: LiftSpread's rolling
pin of session 35 has correlations 0.92 / 0.92 / 0.96 (spin / yaw / slide) on its 102 training
demos and 0.38 / -0.21 / 0.57 on its 11 held-out ones (docs/RESULTS.md, session 36), and closed loop it spreads
the dough ~60% as far as its demos (``evaluation.imitation_gap``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np


def _dim_stats(demo: np.ndarray, policy: np.ndarray) -> dict[str, list[float]]:
    """Per-dimension statistics of (n, d) demo and policy actions (NaN where a side is constant)."""
    corr, slope = [], []
    for j in range(demo.shape[1]):
        a, p = demo[:, j].astype(np.float64), policy[:, j].astype(np.float64)
        ok = a.std() > 1e-8
        slope.append(float(np.cov(a, p, bias=True)[0, 1] / a.var()) if ok else float("nan"))
        corr.append(float(np.corrcoef(a, p)[0, 1]) if ok and p.std() > 1e-8 else float("nan"))
    return {"demo_std": demo.std(0).tolist(), "policy_std": policy.std(0).tolist(), "corr": corr, "slope": slope,
            "mse": ((demo - policy) ** 2).mean(0).tolist()}


def action_fit(data_dir: str | Path, run_dir: str | Path, skills: Sequence[str] | None = None,
               max_demos: int | None = None, batch: int = 256) -> list[dict[str, Any]]:
    """Open-loop fit of each skill policy of ``run_dir`` on the demos of ``data_dir`` (module docstring).

    Args:
        data_dir: dataset directory; run_dir: a training run or bundle.
        skills: skills to measure (default: every skill the run has a policy for).
        max_demos: at most this many demos per skill and split (in file order).
        batch: frames per policy call.

    Returns:
        One dict per (skill, split) with demos, frames, dims (the tool's action dimension names
        or indices) and the per-dimension lists of :func:`_dim_stats`.

    Raises:
        ValueError: a skill the run has no policy for, or no demo of the selected skills.
    """
    import torch

    from diffskill_ros.data.dataset import DemoDataset
    from diffskill_ros.evaluation.imitation_gap import load_policies, run_split

    models, wanted = load_policies(run_dir, skills)
    tools = tuple(models.config.action_tools)
    ds = DemoDataset.load(data_dir, val_fraction=0.0)
    split = run_split(Path(run_dir), dict(zip(ds.files, ds.metas)), ds.manifest_digest) or {}
    out: list[dict[str, Any]] = []
    for skill in wanted:
        k = tools.index(skill)
        lo, hi = models.config.action_slices[k]
        mine = [i for i in range(ds.n_traj) if ds.metas[i].skill == skill]
        for part in ("train", "val", "all"):
            sel = [i for i in mine if split.get(ds.files[i], "all") == part][:max_demos]
            if not sel:
                continue
            demo, pol = [], []
            for i in sel:
                f = ds.frames_of(np.array([i]), transitions_only=True)
                goal = models.observation(ds.goal_rgb[i], ds.goal_depth[i])[None]
                for s in range(0, f.size, batch):
                    fb = f[s:s + batch]
                    with torch.no_grad():
                        a, _ = models.policies[k](models.observation(ds.rgb[fb], ds.depth[fb]),
                                                  goal.expand(fb.size, -1, -1, -1))
                    pol.append(a.numpy())
                demo.append(ds.actions[f][:, lo:hi])
            out.append({"skill": skill, "split": part, "demos": len(sel), "frames": int(sum(map(len, demo))),
                        **_dim_stats(np.concatenate(demo), np.concatenate(pol))})
    if not out:
        raise ValueError(f"{data_dir}: no demos of {list(wanted)}")
    return out


def _fmt(v: Sequence[float]) -> str:
    return " / ".join("nan" if not np.isfinite(x) else f"{x:.2f}" for x in v)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m diffskill_ros.evaluation.action_fit", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="dataset directory (manifest.json)")
    p.add_argument("--models", required=True, help="training run or bundle directory")
    p.add_argument("--skills", nargs="+", help="skills to measure (default: every policy of the run)")
    p.add_argument("--max-demos", type=int, help="at most this many demos per skill and split (default: all)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--json", action="store_true", help="one JSON line per skill and split, no table")
    a = p.parse_args(argv)
    if a.max_demos is not None and a.max_demos < 1:
        p.error("--max-demos must be >= 1")
    import torch
    torch.set_num_threads(a.threads)
    from diffskill_ros.models.checkpoint import CheckpointError
    try:
        rows = action_fit(a.data, a.models, a.skills, a.max_demos)
    except (ValueError, FileNotFoundError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.json:
        for r in rows:
            print(json.dumps(r))
        return 0
    print(f"{Path(a.models).name} on {Path(a.data).name}: each policy on its demos' frames toward the demo's goal "
          "(per action dimension)")
    print("| skill | split | demos | frames | demo std | policy std | corr | slope | MSE |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['skill']} | {r['split']} | {r['demos']} | {r['frames']} | {_fmt(r['demo_std'])} | "
              f"{_fmt(r['policy_std'])} | {_fmt(r['corr'])} | {_fmt(r['slope'])} | {_fmt(r['mse'])} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
