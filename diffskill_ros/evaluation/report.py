"""Evaluation outputs: Markdown + JSON tables (Table 1 / ablation shaped), plan figure, MP4."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from diffskill_ros.evaluation.config import ABLATION_METHODS, MAIN_METHODS, METHOD_NOTES

PAPER = {"LiftSpread": (0.92, 1.0), "GatherTransport": (0.68, 0.6), "CutRearrange": (0.30, 0.2)}


def aggregate(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Mean / std of the normalized improvement and the success rate over episodes."""
    ni = np.array([r["normalized_improvement"] for r in rows], np.float64)
    return {"n": len(rows), "ni_mean": float(ni.mean()), "ni_std": float(ni.std()),
            "success_rate": float(np.mean([r["success"] for r in rows]))}


def _cell(s: dict[str, Any] | None) -> str:
    if not s:
        return "-"
    return f"{s['ni_mean']:.3f} ± {s['ni_std']:.3f} / {100 * s['success_rate']:.0f}% (n={s['n']})"


def render_tables(summary: dict[str, dict[str, Any]]) -> str:
    """Markdown: Table 1 (methods x tasks) and the ablation table, from ``{task: {method: aggregate}}``."""
    tasks = sorted(summary)
    out = ["# Evaluation", "", "Cells: normalized improvement mean ± std / success rate (n episodes).", ""]
    known = set(MAIN_METHODS) | set(ABLATION_METHODS)
    other = sorted({m for t in tasks for m in summary[t]} - known)  # e.g. diffskill_ros (through ROS)
    for title, methods in (("Table 1: methods", MAIN_METHODS + tuple(other)), ("Ablations", ABLATION_METHODS)):
        present = [m for m in methods if any(m in summary[t] for t in tasks)]
        if not present:
            continue
        out += [f"## {title}", "", "| method | " + " | ".join(tasks) + " |", "|---" * (len(tasks) + 1) + "|"]
        for m in present:
            out.append(f"| {m} | " + " | ".join(_cell(summary[t].get(m)) for t in tasks) + " |")
        if title.startswith("Table 1"):
            out.append("| paper DiffSkill | " + " | ".join(
                f"{PAPER[t][0]:.2f} / {100 * PAPER[t][1]:.0f}%" if t in PAPER else "-" for t in tasks) + " |")
        out.append("")
    out += ["## Methods", ""] + [f"- `{m}`: {METHOD_NOTES[m]}" for m in MAIN_METHODS + ABLATION_METHODS]
    out += ["- `<method>_ros`: the same episodes run through sim_node + planner_node + policy_node (lockstep)", ""]
    return "\n".join(out)


def per_config_table(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown rows of one run: index, stage, plan, normalized improvement, success."""
    out = ["| config | stage | plan | NI | success | planning s/seq (load / CPUs) |", "|---|---|---|---|---|---|"]
    for r in rows:
        plan = r.get("plan") or {}
        per = plan.get("planning_s_per_sequence")
        out.append(f"| {r['index']} | {r['stage']} | {' -> '.join(plan.get('skills', []))} | "
                   f"{r['normalized_improvement']:.3f} | {'yes' if r['success'] else 'no'} | "
                   f"{'-' if per is None else f'{per:.2f}'}{_load_cell(plan.get('machine_load'))} |")
    return "\n".join(out)


def _load_cell(load: dict[str, Any] | None) -> str:
    """' (2.05 / 2)': the 1-minute load average and CPU count a plan was timed under
    (:func:`diffskill_ros.planning.search.machine_load`); '' for plans recorded before it existed."""
    if not load or load.get("load_avg_1min") is None:
        return ""
    return f" ({load['load_avg_1min']:.2f} / {load.get('cpus', '?')})"


def plan_counts(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown: how often each tool sequence was chosen per configuration stage, with its mean NI.

    The planner's choice is the first thing to check when a method underperforms (e.g. a
    LiftSpread plan without the rolling pin cannot flatten the dough).
    """
    groups: dict[tuple[str, str], list[float]] = {}
    for r in rows:
        plan = " -> ".join((r.get("plan") or {}).get("skills", [])) or "-"
        groups.setdefault((r["stage"], plan), []).append(float(r["normalized_improvement"]))
    out = ["| stage | plan | episodes | NI mean |", "|---|---|---|---|"]
    for (stage, plan), nis in sorted(groups.items()):
        out.append(f"| {stage} | {plan} | {len(nis)} | {np.mean(nis):.3f} |")
    return "\n".join(out)


def write_run(out: Path, task: str, method: str, rows: list[dict[str, Any]], meta: dict[str, Any]) -> dict[str, Any]:
    """Write ``<out>/<task>_<method>.{json,md}`` and merge into ``<out>/summary.json`` + ``table.md``.

    Every file is replaced atomically, so a reader (or a kill) never sees half a table.
    """
    from diffskill_ros.data.trajectory import atomic_write_bytes

    def put(name: str, text: str) -> None:
        atomic_write_bytes(out / name, lambda f: f.write(text.encode()))

    out.mkdir(parents=True, exist_ok=True)
    agg = aggregate(rows)
    doc = {"task": task, "method": method, **agg, "meta": meta, "episodes": rows}
    put(f"{task}_{method}.json", json.dumps(doc, indent=1, default=json_default))
    put(f"{task}_{method}.md", f"# {task} / {method}\n\n{_cell(agg)}\n\n{per_config_table(rows)}\n\n"
                                 f"## Plans chosen\n\n{plan_counts(rows)}\n")
    path = out / "summary.json"
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError):
        summary = {}
    summary.setdefault(task, {})[method] = agg
    put("summary.json", json.dumps(summary, indent=1, sort_keys=True))
    put("table.md", render_tables(summary))
    return doc


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for numpy scalars and arrays."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


#: the last subgoal's caption suffix by ``PlannerConfig.last_subgoal``: what its image is
_LAST_SUBGOAL_CAPTION = {"goal": " (the goal)", "goal_decoded": " (G(E(goal)))"}


def subgoal_captions(skills: list[str], n: int, last_subgoal: str = "decoded") -> list[str]:
    """Captions of a plan figure's ``n`` subgoal images: each one's index and tool, the last one
    marked when ``last_subgoal`` (``PlannerConfig.last_subgoal``) gave that skill the goal image
    or its VAE reconstruction instead of a decoded subgoal."""
    return [f"subgoal {i + 1}: {skills[i] if i < len(skills) else '?'}"
            + (_LAST_SUBGOAL_CAPTION.get(last_subgoal, "") if i == n - 1 else "") for i in range(n)]


def plan_figure(path: Path, episode, n_exec: int = 8, last_subgoal: str = "decoded") -> Path:
    """Initial, decoded subgoals (with the chosen tool), goal; execution frames with the running NI.

    ``last_subgoal`` (``PlannerConfig.last_subgoal``) names what the last skill was given, so the
    caption says when its image is the goal or the goal through the VAE, not a decoded subgoal."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sub = episode.subgoals
    skills = (episode.plan or {}).get("skills", [])
    top = [("initial", episode.frames[0].rgb)]
    if sub is not None:
        top += list(zip(subgoal_captions(skills, len(sub[0]), last_subgoal), sub[0]))
    top.append(("goal", episode.goal[0]))
    scored = sorted(episode.ni)
    pick = [scored[int(round(j))] for j in np.linspace(0, len(scored) - 1, min(n_exec, len(scored)))]
    pick = list(dict.fromkeys(pick))
    cols = max(len(top), len(pick))
    fig, axes = plt.subplots(2, cols, figsize=(1.9 * cols, 4.3), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for j, (title, img) in enumerate(top):
        axes[0, j].imshow(img)
        axes[0, j].set_title(title, fontsize=7)
    for j, i in enumerate(pick):
        axes[1, j].imshow(episode.frames[i].rgb)
        axes[1, j].set_title(f"step {i}: NI {episode.ni[i]:.2f}", fontsize=7)
    fig.suptitle(f"{episode.method} config {episode.index} ({episode.stage}): final NI {episode.final_ni:.3f}"
                 f"{' success' if episode.success else ''}", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_video(path: Path, episode, fps: int = 10, scale: int = 4) -> Path:
    """MP4 (OpenCV, mp4v): each execution frame beside the goal, with step, skill and running NI."""
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - optional dependency
        raise RuntimeError("writing the MP4 needs OpenCV: pip install opencv-python-headless==5.1.0.95") from exc
    h, w = episode.frames[0].rgb.shape[:2]
    H, W = h * scale, w * scale
    path.parent.mkdir(parents=True, exist_ok=True)
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (2 * W, H + 24))
    if not vw.isOpened():
        raise RuntimeError(f"OpenCV cannot write {path}")
    goal = cv2.resize(episode.goal[0], (W, H), interpolation=cv2.INTER_NEAREST)
    skills = (episode.plan or {}).get("skills", [])
    ni = float("nan")
    for i, f in enumerate(episode.frames):
        ni = episode.ni.get(i, ni)
        canvas = np.zeros((H + 24, 2 * W, 3), np.uint8)
        canvas[24:, :W] = cv2.resize(f.rgb, (W, H), interpolation=cv2.INTER_NEAREST)
        canvas[24:, W:] = goal
        tool = skills[f.skill] if 0 <= f.skill < len(skills) else "-"
        cv2.putText(canvas, f"step {i} {tool} NI {ni:.2f}", (4, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1, cv2.LINE_AA)
        cv2.putText(canvas, "goal", (W + 4, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        vw.write(cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))
    vw.release()
    return path
