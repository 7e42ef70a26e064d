"""Where a skill leaves the dough, against where its goal wants it.

``python -m diffskill_ros.evaluation.placement DATA [DATA ...] [--skill S] [--at start|end]
[--axis x|y|z] [--json]``: for the demos of each dataset directory, the dough's centroid along one
world axis (metres) at the first or last frame, against the goal's centroid. Printed per dataset:
n, the two means, the median |difference|, and the least-squares slope and correlation of the
dough's position on the goal's. A skill that places the dough where its goal says has slope ~1;
a policy that ignores the goal has slope ~0 (docs/RESULTS.md, session 35: LiftSpread's spatula
policies put the dough at one x whatever the goal, their demos at slope 0.98).

``--at start`` on policy chains (``generate --after-policy``) measures the *policy* that ran
before them: their first frame is where that policy left the dough. ``--at end`` on a skill's own
demos measures the demos. An ``evaluate`` JSON (``<out>/<task>_<method>.json``) in place of a
directory measures its episodes where skill ``--after-skill`` (0 = the first) ended, from the
rows' ``centroid_after_skill`` and ``goal_centroid`` (episodes run before session 35 lack them).
An ``evaluation.imitation_gap`` JSON measures each policy run from its demo's start toward the
demo's goal: ``--at start`` the start, ``--at end`` where the policy left the dough (the demos'
own ends: the dataset itself, ``--at end``; rows before session 36 lack centroids).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from diffskill_ros.data.trajectory import read_trajectory

AXES = {"x": 0, "y": 1, "z": 2}


def _evaluation_rows(doc: dict, k: int, after_skill: int) -> list[tuple[int, float, float]]:
    """(config index, dough, goal) along axis k from an evaluate JSON's episodes."""
    rows = []
    for ep in doc["episodes"]:
        cents, goal = ep.get("centroid_after_skill"), ep.get("goal_centroid")
        if cents and goal and after_skill < len(cents):
            rows.append((int(ep["index"]), float(cents[after_skill][k]), float(goal[k])))
    return rows


def _read_json(path: Path) -> dict:
    """An evaluate JSON (an 'episodes' list) or an imitation_gap JSON (a 'rows' list)."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not readable as JSON ({e})") from e
    if not isinstance(doc, dict) or not any(isinstance(doc.get(k), list) for k in ("episodes", "rows")):
        raise ValueError(f"{path}: neither an evaluate run ('episodes') nor an imitation_gap result ('rows')")
    return doc


def _imitation_gap_rows(doc: dict, skill: str | None, at: str, k: int) -> list[tuple[int, float, float]]:
    """(row number, dough, goal) along axis k from an imitation_gap JSON's rows."""
    key = "start_centroid" if at == "start" else "policy_centroid"
    return [(i, float(r[key][k]), float(r["goal_centroid"][k])) for i, r in enumerate(doc["rows"])
            if (skill is None or r.get("skill") == skill) and r.get(key) and r.get("goal_centroid")]


def _dataset_rows(directory: Path, skill: str | None, frame: int, k: int) -> list[tuple[int, float, float]]:
    """(config index, dough, goal) along axis k from a dataset's demos with particles."""
    rows = []
    for path in sorted(directory.glob("*.npz")):
        traj = read_trajectory(path)
        if (skill is None or traj.meta.skill == skill) and traj.particles is not None \
                and traj.goal_particles is not None:
            rows.append((traj.meta.config_index, float(traj.particles[frame][:, k].mean()),
                         float(traj.goal_particles[:, k].mean())))
    return rows


def slope_and_corr(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(least-squares slope of y on x, correlation); NaN below two points or without spread."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 2 or x.std() == 0:
        return float("nan"), float("nan")
    return float(np.polyfit(x, y, 1)[0]), (float(np.corrcoef(x, y)[0, 1]) if y.std() > 0 else float("nan"))


def placement_stats(directory: str | Path, skill: str | None = None, at: str = "end",
                    axis: str = "x", after_skill: int = 0) -> dict:
    """Centroid statistics of one dataset directory's demos (those with particles).

    Args:
        directory: a dataset directory (``*.npz`` trajectories), an ``evaluate`` JSON file, or an
            ``evaluation.imitation_gap`` JSON file.
        skill: only demos (imitation-gap rows) of this skill (None: all); not evaluate JSONs.
        at: 'start' (first frame) or 'end' (last frame; imitation gap: the policy's end); not
            evaluate JSONs.
        axis: world axis, 'x', 'y' or 'z'.
        after_skill: evaluate JSON only: where this skill of the plan (0 = the first) ended.

    Returns:
        dict with n, dough_mean and goal_mean (m), median_abs_diff (m), slope and corr (NaN below
        two demos or without spread in the goals), and per-demo (config_index, dough, goal) rows.

    Raises:
        ValueError: unknown ``at`` / ``axis``, or no demo with particles matched.
    """
    if at not in ("start", "end"):
        raise ValueError(f"at must be 'start' or 'end', not {at!r}")
    if axis not in AXES:
        raise ValueError(f"axis must be one of {sorted(AXES)}, not {axis!r}")
    k, frame = AXES[axis], (0 if at == "start" else -1)
    src = Path(directory)
    doc = _read_json(src) if src.suffix == ".json" else None
    if doc is not None and "episodes" in doc:
        rows, missing = _evaluation_rows(doc, k, after_skill), "episodes with centroids"
    elif doc is not None:
        rows = _imitation_gap_rows(doc, skill, at, k)
        missing = "imitation-gap rows with centroids" + (f" of skill {skill!r}" if skill else "")
    else:
        rows = _dataset_rows(src, skill, frame, k)
        missing = "demos with particles" + (f" of skill {skill!r}" if skill else "")
    if not rows:
        raise ValueError(f"{directory}: no {missing}")
    dough = np.array([r[1] for r in rows])
    goal = np.array([r[2] for r in rows])
    slope, corr = slope_and_corr(goal, dough)
    return {"directory": str(directory), "skill": skill, "at": at, "axis": axis, "n": len(rows),
            "dough_mean": float(dough.mean()), "goal_mean": float(goal.mean()),
            "median_abs_diff": float(np.median(np.abs(dough - goal))), "slope": slope, "corr": corr,
            "rows": rows}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m diffskill_ros.evaluation.placement",
                                description="Where a skill leaves the dough against its goal: centroid "
                                            "means, median |difference|, slope and correlation on the "
                                            "goal's position, per dataset directory.")
    p.add_argument("data", nargs="+", help="dataset directories, evaluate JSONs or imitation_gap JSONs")
    p.add_argument("--skill", default=None, help="only this skill's demos (default all)")
    p.add_argument("--at", choices=("start", "end"), default="end",
                   help="first frame (policy chains: where the policy before them left the dough) "
                        "or last frame (default end)")
    p.add_argument("--axis", choices=sorted(AXES), default="x", help="world axis (default x)")
    p.add_argument("--after-skill", type=int, default=0,
                   help="evaluate JSONs: where this skill of the plan ended (0 = the first; default 0)")
    p.add_argument("--json", action="store_true", help="one JSON line per directory, no table")
    args = p.parse_args(argv)
    try:
        stats = [placement_stats(d, args.skill, args.at, args.axis, args.after_skill) for d in args.data]
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        for s in stats:
            print(json.dumps({k: v for k, v in s.items() if k != "rows"}))
        return 0
    print(f"dough centroid {args.axis} at the {args.at} against the goal's (m)")
    print("| data | n | dough mean | goal mean | median abs diff | slope | corr |")
    print("|---|---|---|---|---|---|---|")
    for s in stats:
        print(f"| {s['directory']} | {s['n']} | {s['dough_mean']:.3f} | {s['goal_mean']:.3f} | "
              f"{s['median_abs_diff']:.3f} | {s['slope']:.2f} | {s['corr']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
