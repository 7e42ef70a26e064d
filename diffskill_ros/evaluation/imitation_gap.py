"""Closed-loop imitation gap: each skill policy run from its own demos' start states.

``python -m diffskill_ros.evaluation.imitation_gap --data D --models R [--skills S ...]`` resets the
simulator to where each demo of D started (a chain demo's start is rebuilt by replaying the demo
it follows, ``generate.jobs.chain_configuration``), lets the skill's policy of run R act with the
demo's own goal image for the demo's horizon, and scores the result with the same shape metric
as the demo. It separates a policy that cannot reproduce its own data (a gap on the *training*
demos: fitting, compounding error, inconsistent demos) from one that meets new states (a gap on
held-out demos only) or from a planner at fault (no gap, yet a poor plan). Measured on
LiftSpread (docs/RESULTS.md, session 27): the rolling pin's policy reached 0.19-0.27 from the
starts of chain demos that reach 0.57.

Writes ``<out>/imitation_gap.json`` (one row per demo and a summary per skill and split) and
``<out>/imitation_gap.png`` (policy NI against demo NI).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

#: A rebuilt start further than this from the demo's recorded first frame is reported as a mismatch.
START_TOLERANCE_M = 1e-3


@dataclass(frozen=True)
class GapRow:
    """One demo against its skill policy.

    Args:
        file: the demo's file name.
        skill: its skill; stage: its configuration's stage.
        split: 'train' or 'val' in the run's own split, or None where it cannot be rebuilt.
        demo_ni: the demo's normalized improvement, re-scored here with the policy's metric.
        policy_ni: the policy's, from the same start with the same goal.
        policy_steps: policy steps taken (the demo's horizon unless the done head stopped it).
        start_error_m: max |particle - the demo's first frame| of the rebuilt start, metres.
        ni_curve: the policy's NI every 5 steps.
        start_centroid, demo_centroid, policy_centroid, goal_centroid: (x, y, z) dough centroid
            in metres at the start, at the demo's end, at the policy's end, and the goal's (where
            each leaves the dough: ``evaluation.placement`` reads them).
    """

    file: str
    skill: str
    stage: str
    split: str | None
    demo_ni: float
    policy_ni: float
    policy_steps: int
    start_error_m: float
    ni_curve: tuple[float, ...]
    start_centroid: tuple[float, ...] = ()
    demo_centroid: tuple[float, ...] = ()
    policy_centroid: tuple[float, ...] = ()
    goal_centroid: tuple[float, ...] = ()


def run_split(run_dir: Path, metas: dict[str, Any], manifest_digest: str | None = None) -> dict[str, str] | None:
    """{file: 'train' | 'val'} as the run's skills stage split the dataset of ``metas`` ({file:
    TrajectoryMeta} of every manifest entry, in file order); None if that cannot be rebuilt,
    or if ``manifest_digest`` (the dataset's) is not the one the run was trained on or is one a
    fine-tune of it trained on (``train.finetune``)."""
    from diffskill_ros.data.dataset import split_by_trajectory, tool_groups
    from diffskill_ros.models.checkpoint import read_checkpoint_info

    info = read_checkpoint_info(run_dir)
    if manifest_digest is not None:
        if info.get("dataset_manifest_sha256") != manifest_digest:
            return None  # another dataset: its demos are neither the run's training nor its held-out ones
        tuned = {d for f in info.get("extra", {}).get("finetunes", [])
                 for d in f.get("data_manifest_sha256s", [f.get("data_manifest_sha256")])}
        if manifest_digest in tuned:
            return None  # a fine-tune trained on it under its own split
    cfg = info.get("extra", {}).get("train_config_by_stage", {}).get("skills")
    if not cfg or cfg.get("skill_by_stage") or cfg.get("max_trajectories") is not None:
        return None  # a filtered dataset: its indices are not the manifest's
    names = list(metas)
    train, val = split_by_trajectory(tool_groups(metas.values()), float(cfg["val_fraction"]), int(cfg["split_seed"]))
    return {**{names[i]: "train" for i in train}, **{names[i]: "val" for i in val}}


def load_policies(run_dir: str | Path, skills: Sequence[str] | None = None) -> tuple[Any, tuple[str, ...]]:
    """(the run's models, the skills to measure: ``skills``, or every tool the run has a policy for).

    Raises:
        CheckpointError: the run does not load. ValueError: a skill the run has no policy for.
    """
    from diffskill_ros.models.checkpoint import load_skill_models
    models = load_skill_models(run_dir)
    tools = tuple(models.config.action_tools)
    wanted = tuple(skills) if skills else tools
    unknown = sorted(set(wanted) - set(tools))
    if unknown:
        raise ValueError(f"{run_dir} has policies for {list(tools)}, not {unknown}")
    return models, wanted


def demo_start(env, data_dir: Path, name: str, tr) -> Any:
    """The configuration the demo ``tr`` (file ``name``) started from; a chain demo's
    (``<split>_<index>_<skill>-after-<earlier>.npz``) is rebuilt by replaying the earlier demo, a
    policy chain's (``...-after-<earlier>-policy-<id>.npz``) by planning and executing again with
    the models it names (``extra['after_policy']``, which must still be those models)."""
    from diffskill_ros.generate.jobs import Job, chain_configuration, goal_stage_of
    from diffskill_ros.generate.policy_chain import policy_chain_configuration, split_chain_name
    from diffskill_ros.tasks.generators import make_configuration

    m = tr.meta
    goal_stage = goal_stage_of(name)
    conf = make_configuration(env.task, m.split, m.config_index, m.seed, m.sim_profile, goal_stage=goal_stage)
    _, after, pid = split_chain_name(Path(name).stem.split("_", 2)[2])
    if after is not None:
        job = Job(m.task, m.split, m.config_index, m.seed, m.skill, m.sim_profile, str(m.extra.get("preset")),
                  None, str(data_dir), after=after, goal_stage=goal_stage)
        if pid is None:
            conf, _ = chain_configuration(env, job, conf)
        else:
            from dataclasses import replace
            job = replace(job, after_policy=str(m.extra["after_policy"]), after_policy_id=pid,
                          after_plan=tuple(m.extra.get("after_plan", (1000, 500))))
            conf, _ = policy_chain_configuration(env, job, conf)
    return conf


def measure(data_dir: str | Path, run_dir: str | Path, skills: Sequence[str] | None = None,
            max_demos: int | None = None, done_threshold: float = 0.5, progress: bool = True,
            policy=None, demos: Sequence[str] | None = None) -> list[GapRow]:
    """Run every selected demo's skill policy from the demo's start (module docstring).

    Both NIs are taken at the last policy (demo) step, before any tool reset.

    Args:
        data_dir: dataset directory (manifest.json); run_dir: a training run or bundle.
        skills: skills to measure (default: every skill the run has a policy for).
        max_demos: at most this many demos per skill (in file order).
        done_threshold: the executor's (``planning.config.ExecutorConfig``; above 1: never stop early).
        policy: ``planning.execute.PolicyFn`` factory, demo -> policy (default: the run's policies).
        demos: only these file names (default: every demo of the selected skills).
    """
    import torch
    from tqdm import tqdm

    from diffskill_ros.data.manifest import Manifest
    from diffskill_ros.data.trajectory import read_meta, read_trajectory
    from diffskill_ros.generate.jobs import get_env
    from diffskill_ros.losses import ShapeMetric
    from diffskill_ros.planning.config import ExecutorConfig
    from diffskill_ros.planning.execute import SkillExecutor, execute_plan, models_policy
    from diffskill_ros.trajopt.optimizer import settle

    data_dir, run_dir = Path(data_dir), Path(run_dir)
    models, wanted = load_policies(run_dir, skills)
    tools = tuple(models.config.action_tools)
    manifest = Manifest.load(data_dir)
    names = sorted(manifest.trajectories)
    metas = {n: read_meta(data_dir / n) for n in names}  # metadata only; a demo is read in full when run
    split = run_split(run_dir, metas, manifest.digest())
    if demos:
        missing = sorted(set(demos) - set(names))
        if missing:
            raise ValueError(f"{data_dir}: no demos {missing[:3]} in its manifest")
        names = [n for n in names if n in set(demos)]
    chosen: list[str] = []
    for s in wanted:
        mine = [n for n in names if metas[n].skill == s]
        chosen += mine[:max_demos]
    observe = lambda rgb, depth: models.observation(rgb, depth)[None]  # noqa: E731
    ni = lambda e: float((e[0] - e[-1]) / e[0]) if e[0] > 0 else float("nan")  # noqa: E731
    run_policy = models_policy(models)
    centroid = lambda x: tuple(float(v) for v in np.asarray(x, np.float64).mean(0))  # noqa: E731
    rows: list[GapRow] = []
    for n in tqdm(chosen, desc="imitation gap", disable=not progress):
        tr = read_trajectory(data_dir / n)
        m = tr.meta
        env = get_env(m.task, m.sim_profile)
        if tr.particles is None:
            raise ValueError(f"{data_dir / n}: stores no particles (made before session 7); regenerate it")
        conf = demo_start(env, data_dir, n, tr)
        env.reset(conf)
        settle(env, int(m.extra.get("settle_steps", 0)))
        start = env.particles()
        err = float(np.abs(start - tr.particles[0]).max())
        metric = ShapeMetric(env.task.loss)
        metric.reset(start, np.asarray(conf.goal_particles), rng=0)
        act = run_policy if policy is None else policy(tr)
        ex = SkillExecutor(act, [tools.index(m.skill)], [observe(*env.goal_images())], env.action_dim,
                           ExecutorConfig(max_steps=tr.horizon, zero_steps=0, done_threshold=done_threshold))
        trace = execute_plan(env, ex, observe)
        acted = [f.particles for f in trace.frames if f.kind in ("start", "act")]
        with torch.no_grad():
            pol = metric.distance_torch(torch.from_numpy(np.stack(acted).astype(np.float32)))
            demo = metric.distance_torch(torch.from_numpy(np.asarray(tr.particles, np.float32)))
        pol = pol.numpy()
        rows.append(GapRow(n, m.skill, str(m.extra.get("stage", "")), None if split is None else split.get(n),
                           ni(demo.numpy()), ni(pol), int(sum(c.kind == "act" for c in trace.commands)), err,
                           tuple(ni(pol[:i + 1]) for i in range(0, len(pol), 5)),
                           centroid(start), centroid(tr.particles[-1]), centroid(acted[-1]), centroid(conf.goal_particles)))
    return rows


def summarize(rows: Sequence[GapRow]) -> list[dict[str, Any]]:
    """Mean demo and policy NI per (skill, split, start kind: the stage's initial part, e.g.
    'after_spatula' for chain demos)."""
    from diffskill_ros.tasks.generators import STAGE_SEP

    def key(r: GapRow) -> tuple[str, str, str]:
        return r.skill, r.split or "?", r.stage.split(STAGE_SEP)[0]
    out = []
    for skill, split, start in sorted({key(r) for r in rows}):
        sel = [r for r in rows if key(r) == (skill, split, start)]
        d, p = np.array([r.demo_ni for r in sel]), np.array([r.policy_ni for r in sel])
        out.append({"skill": skill, "split": split, "start": start, "n": len(sel), "demo_ni": float(d.mean()),
                    "policy_ni": float(p.mean()), "gap": float((d - p).mean()),
                    "policy_reaches_half_of_demo": int(np.sum(p >= 0.5 * d))})
    return out


def plot(rows: Sequence[GapRow], path: Path, title: str) -> None:
    """Scatter of policy NI against demo NI, one colour per skill, hollow markers for held-out demos."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 5))
    for i, skill in enumerate(sorted({r.skill for r in rows})):
        for split, face in (("train", None), ("val", "none"), (None, None)):
            sel = [r for r in rows if r.skill == skill and r.split == split]
            if sel:
                ax.scatter([r.demo_ni for r in sel], [r.policy_ni for r in sel], color=f"C{i}",
                           facecolors=face if face else f"C{i}", label=f"{skill} ({split or 'all'})", s=24)
    lim = [min(-0.1, *(r.policy_ni for r in rows)), 1.0]
    ax.plot(lim, lim, "k--", lw=0.8)
    ax.set(xlabel="demo NI", ylabel="policy NI from the demo's start", title=title, xlim=lim, ylim=lim)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m diffskill_ros.evaluation.imitation_gap", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="dataset directory (manifest.json)")
    p.add_argument("--models", required=True, help="training run or bundle directory")
    p.add_argument("--skills", nargs="+", help="skills to measure (default: every policy of the run)")
    p.add_argument("--demos", nargs="+", help="only these demo file names (default: all of the skills)")
    p.add_argument("--max-demos", type=int, help="at most this many demos per skill (default: all)")
    p.add_argument("--done-threshold", type=float, default=0.5,
                   help="stop a skill once its done probability reaches this (default 0.5; above 1: never early)")
    p.add_argument("--out", default="out/imitation_gap", help="output directory (default out/imitation_gap)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    if a.max_demos is not None and a.max_demos < 1:
        raise SystemExit("--max-demos must be >= 1")
    import torch
    torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    rows = measure(a.data, a.models, a.skills, a.max_demos, a.done_threshold, progress=not a.no_progress,
                   demos=a.demos)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(rows)
    doc = {"data": str(a.data), "models": str(a.models), "summary": summary,
           "rows": [r.__dict__ | {"ni_curve": list(r.ni_curve)} for r in rows], "wall_s": time.perf_counter() - t0}
    tmp = out / "imitation_gap.json.tmp"
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(out / "imitation_gap.json")
    plot(rows, out / "imitation_gap.png", f"{Path(a.models).name} on {Path(a.data).name}")
    print(f"{'file':44s} {'split':5s} {'demo':>6s} {'policy':>6s} {'steps':>5s}")
    for r in rows:
        flag = "" if not r.start_error_m > START_TOLERANCE_M else f"  (start differs by {r.start_error_m:.4f} m)"
        print(f"{r.file:44s} {r.split or '?':5s} {r.demo_ni:6.3f} {r.policy_ni:6.3f} {r.policy_steps:5d}{flag}")
    print(f"\n{'skill':14s} {'split':5s} {'start':16s} {'n':>3s} {'demo':>6s} {'policy':>6s} {'gap':>6s}")
    for s in summary:
        print(f"{s['skill']:14s} {s['split']:5s} {s['start']:16s} {s['n']:3d} {s['demo_ni']:6.3f} "
              f"{s['policy_ni']:6.3f} {s['gap']:6.3f}")
    print(f"\nwrote {out / 'imitation_gap.json'} and {out / 'imitation_gap.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
