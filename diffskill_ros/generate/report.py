"""Dataset quality report: per (task, skill) counts, normalized-improvement distribution, wall time; a PNG."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np


def _stats(v: list[float]) -> dict:
    a = np.asarray([x for x in v if np.isfinite(x)], np.float64)
    if a.size == 0:
        return {"n": 0}
    q = np.percentile(a, [0, 25, 50, 75, 100])
    return {"n": int(a.size), "mean": float(a.mean()), "min": float(q[0]), "p25": float(q[1]),
            "median": float(q[2]), "p75": float(q[3]), "max": float(q[4])}


#: A demo "moved the dough toward its goal" above this normalized improvement (report only).
MOVED_NI = 0.1


def _by_stage(stages: list[str], ni: np.ndarray, before_ni: np.ndarray | None = None) -> dict:
    """Per configuration stage (e.g. 'board_sphere->flat_box'): count, mean NI, fraction above MOVED_NI.

    A skill is only expected to succeed on its own stage; the per-skill mean hides that (at 30
    iterations half of LiftSpread's pin demos on its own stage never touched the dough).
    ``before_ni``: per demo, the NI of the demo a chain demo started after (NaN for plain demos);
    a stage of chain demos then also gets 'chained', the mean of 1 - (1 - before)(1 - NI): the two
    skills' improvement from the configuration's own start, taking the chain start's distance to
    the goal as the earlier demo's last (the tool reset in between moves it a little).
    """
    out = {}
    for st in sorted(set(stages)):
        sel = np.asarray(stages) == st
        v = ni[sel]
        ok = np.isfinite(v)
        v = v[ok]
        out[st] = {"count": int(v.size), "mean": float(v.mean()) if v.size else float("nan"),
                   "moved": float(np.mean(v > MOVED_NI)) if v.size else float("nan")}
        if before_ni is not None and np.isfinite(before_ni[sel][ok]).any():
            b = before_ni[sel][ok]
            chained = 1.0 - (1.0 - b) * (1.0 - v)
            out[st]["chained"] = float(np.nanmean(chained))
    return out


def report(directory: str, png: str | None = None, n_demos: int = 4) -> dict:
    """Summarise a dataset directory and write a PNG of a few demos' first/middle/last frames.

    Args:
        directory: the dataset directory (``*.npz`` + ``manifest.json``).
        png: output image (default ``directory/report.png``); '' = no image.
        n_demos: demos shown in the image (one row each).

    Returns:
        {'dir', 'groups': {'<task>/<skill>': {'count', 'normalized_improvement': stats, 'wall_time_s': stats,
        'success_rate', 'histogram', 'by_stage': {stage: {'count', 'mean', 'moved'}}}}, 'corrupt': [...],
        'png': path or None}.
    """
    from diffskill_ros.data.manifest import scan_dataset
    from diffskill_ros.data.trajectory import read_trajectory
    from diffskill_ros.tasks import load_task

    d = Path(directory)
    scan = scan_dataset(d)
    groups: dict[str, dict[str, list]] = defaultdict(lambda: {"ni": [], "wall": [], "files": [], "stage": [],
                                                              "before": []})
    thresholds: dict[str, float] = {}
    for name in scan.valid:
        from diffskill_ros.data.trajectory import read_meta
        m = read_meta(d / name)
        g = groups[f"{m.task}/{m.skill}"]
        g["ni"].append(m.normalized_improvement)
        g["wall"].append(m.wall_time_s)
        g["files"].append(name)
        g["stage"].append(str(m.extra.get("stage", "?")))
        g["before"].append(float(m.extra.get("after_ni", np.nan)))
        if m.task not in thresholds:
            try:
                thresholds[m.task] = load_task(m.task).success_threshold
            except KeyError:
                thresholds[m.task] = float("nan")
    out = {"dir": str(d), "groups": {}, "corrupt": sorted(scan.corrupt), "png": None}
    for key, g in sorted(groups.items()):
        thr = thresholds[key.split("/")[0]]
        ni = np.asarray(g["ni"], np.float64)
        out["groups"][key] = {"count": len(g["files"]), "normalized_improvement": _stats(g["ni"]),
                              "wall_time_s": _stats(g["wall"]), "success_threshold": thr,
                              "success_rate": float(np.mean(ni >= thr)) if ni.size else float("nan"),
                              "histogram": np.histogram(np.clip(ni, -0.5, 1.0), bins=6, range=(-0.5, 1.0))[0].tolist(),
                              "by_stage": _by_stage(g["stage"], ni, np.asarray(g["before"], np.float64))}
    if png != "" and scan.valid:
        from diffskill_ros.render import save_strip
        # a few demos spread over the groups
        picks: list[str] = []
        files = [g["files"] for _, g in sorted(groups.items())]
        i = 0
        while len(picks) < n_demos and any(i < len(f) for f in files):
            for f in files:
                if i < len(f) and len(picks) < n_demos:
                    picks.append(f[i])
            i += 1
        frames, labels = [], []
        for name in picks:
            tr = read_trajectory(d / name)
            T = tr.horizon
            for t, tag in ((0, "first"), (T // 2, "mid"), (T, "last")):
                frames.append((tr.rgb[t], tr.depth[t]))
                labels.append(f"{tr.meta.skill}[{tr.meta.config_index}] {tag}" if t == 0 else
                              (f"{tag} ni={tr.meta.normalized_improvement:.2f}" if t == T else tag))
            frames.append((tr.goal_rgb, tr.goal_depth))
            labels.append("goal")
        path = png or str(d / "report.png")
        out["png"] = _save_grid(path, frames, labels, cols=4, save_strip=save_strip)
    return out


def _save_grid(path: str, frames, labels, cols: int, save_strip) -> str:
    """Rows of ``cols`` strips (save_strip makes one row per call; stacked vertically here)."""
    import tempfile

    from PIL import Image
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(0, len(frames), cols):
            p = str(Path(tmp) / f"row{r}.png")
            save_strip(p, frames[r:r + cols], labels[r:r + cols], scale=2)
            rows.append(Image.open(p).convert("RGB"))
        W = max(im.width for im in rows)
        H = sum(im.height for im in rows)
        canvas = Image.new("RGB", (W, H), (255, 255, 255))
        y = 0
        for im in rows:
            canvas.paste(im, (0, y))
            y += im.height
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        tmp_out = str(Path(path).with_suffix(".tmp.png"))
        canvas.save(tmp_out)
        import os
        os.replace(tmp_out, path)
    return path


def format_report(summary: dict) -> str:
    """Human-readable table of :func:`report`'s summary."""
    lines = [f"dataset {summary['dir']}"]
    hdr = f"{'task/skill':28s} {'n':>4s} {'NI mean':>8s} {'min':>7s} {'p25':>7s} {'median':>7s} {'p75':>7s} " \
          f"{'max':>7s} {'succ':>5s} {'wall s/traj (median, max)':>26s}"
    lines.append(hdr)
    for key, g in summary["groups"].items():
        ni, w = g["normalized_improvement"], g["wall_time_s"]
        if ni.get("n", 0) == 0:
            lines.append(f"{key:28s} {g['count']:4d}  (no finite normalized improvement)")
            continue
        lines.append(f"{key:28s} {g['count']:4d} {ni['mean']:8.3f} {ni['min']:7.3f} {ni['p25']:7.3f} "
                     f"{ni['median']:7.3f} {ni['p75']:7.3f} {ni['max']:7.3f} {g['success_rate']:5.2f} "
                     f"{w.get('median', float('nan')):14.1f} {w.get('max', float('nan')):10.1f}")
        lines.append(f"{'':28s}      NI histogram [-0.5..1.0, 6 bins]: {g['histogram']}")
        for st, b in g.get("by_stage", {}).items():
            chained = f"; chained from the configuration's start {b['chained']:.3f}" if "chained" in b else ""
            lines.append(f"{'':28s}      stage {st}: n={b['count']} NI mean {b['mean']:.3f}, "
                         f"{b['moved']:.0%} above {MOVED_NI}{chained}")
    if summary["corrupt"]:
        lines.append(f"corrupt files: {summary['corrupt']}")
    if summary["png"]:
        lines.append(f"frames: {summary['png']}")
    return "\n".join(lines)
