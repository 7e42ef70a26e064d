"""What each feasibility head believes about the demos: mean f_k from one demo group's starts to
another group's results, by (skill, stage).

The planner chains skills through these numbers, so a head that credits the spatula with the
gripper's gathering, or scores nothing from the gripper's results, shows here before any
evaluation does (docs/RESULTS.md, session 18)::

    python -m diffskill_ros.train.feasibility_report --data data/GatherTransport_s17 \
        --models models/GatherTransport
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from diffskill_ros.data.dataset import DemoDataset
from diffskill_ros.models.checkpoint import CheckpointError, load_skill_models, read_checkpoint_info
from diffskill_ros.train.prepared import PreparedData
from diffskill_ros.train.skills_stage import encode_images

#: endpoint kinds of a group's demos: the final frame, and the observation after the tool reset.
ENDPOINTS = ("final", "after_reset")


@dataclass(frozen=True)
class FeasibilityReport:
    """Mean feasibility per (head, start group, end group, endpoint kind).

    Args:
        tools: head names (K,).
        groups: demo groups "skill stage" (G,), in order of first appearance.
        counts: demos per group (G,).
        mean: float (K, G, G, 2): mean over all pairs (o_0 of a demo of group a, endpoint of a demo
            of group b) of f_k, endpoints in :data:`ENDPOINTS` order (own pairs included).
        own: float (K, G, 2): the same over each demo's own pairs only (its o_0 and its endpoint),
            which, unlike ``mean``, does not mix configurations whose goals lie elsewhere.
    """

    tools: tuple[str, ...]
    groups: tuple[str, ...]
    counts: tuple[int, ...]
    mean: np.ndarray
    own: np.ndarray

    def markdown(self) -> str:
        """One table per head: rows = start group, columns = end group x endpoint kind."""
        out = []
        cols = [f"{g} {e}" for g in self.groups for e in ENDPOINTS] + [f"own {e}" for e in ENDPOINTS]
        for k, tool in enumerate(self.tools):
            out += [f"### f_{tool}(o_0 of row, endpoint of column)", "",
                    "| start \\ end | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
            for a, g in enumerate(self.groups):
                cells = [f"{self.mean[k, a, b, e]:.3f}" for b in range(len(self.groups)) for e in range(2)]
                cells += [f"{self.own[k, a, e]:.3f}" for e in range(2)]
                out.append(f"| {g} ({self.counts[a]}) | " + " | ".join(cells) + " |")
            out.append("")
        return "\n".join(out)

    def to_json(self) -> dict:
        """JSON-ready dict."""
        return {"tools": list(self.tools), "groups": list(self.groups), "counts": list(self.counts),
                "endpoints": list(ENDPOINTS), "mean": self.mean.round(4).tolist(), "own": self.own.round(4).tolist()}


@torch.no_grad()
def feasibility_report(data_dir: str | Path, run_dir: str | Path) -> FeasibilityReport:
    """Evaluate the run's feasibility heads between the dataset's demo groups.

    The dataset is loaded with the run's own ``skill_by_stage`` (so its normalisation matches).

    Raises:
        CheckpointError: the run's models do not load or were trained on other data.
    """
    info = read_checkpoint_info(run_dir)
    by_stage = dict((info.get("extra", {}).get("train_config_by_stage", {}).get("skills", {})
                     .get("skill_by_stage") or []))
    ds = DemoDataset.load(data_dir, skill_by_stage=by_stage or None)
    data = PreparedData.from_dataset(ds)
    models = load_skill_models(run_dir, parts=("vae", "skills"), expected_manifest_digest=ds.manifest_digest)
    models.eval()
    first = encode_images(models, data.frames(ds.start))
    final = encode_images(models, data.frames(ds.start + ds.horizon))
    after = encode_images(models, data.after)
    names = ds.action_tools
    label = [f"{names[t] if t >= 0 else 'all'} {m.extra.get('stage', '')}".strip() for t, m in zip(ds.tool_id, ds.metas)]
    groups = tuple(dict.fromkeys(label))
    members = [np.flatnonzero(np.array(label) == g) for g in groups]
    K, G = len(names), len(groups)
    mean, own = np.zeros((K, G, G, 2)), np.zeros((K, G, 2))
    for k in range(K):
        for a, ia in enumerate(members):
            t = torch.from_numpy(ia)
            for e, ends in enumerate((final, after)):
                own[k, a, e] = float(models.feasibility_prob(k, first[t], ends[t]).mean())
            for b, ib in enumerate(members):
                za = first[torch.from_numpy(ia)].repeat_interleave(ib.size, 0)
                for e, ends in enumerate((final, after)):
                    zb = ends[torch.from_numpy(ib)].repeat(ia.size, 1)
                    mean[k, a, b, e] = float(models.feasibility_prob(k, za, zb).mean())
    return FeasibilityReport(tuple(names), groups, tuple(int(m.size) for m in members), mean, own)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit status."""
    ap = argparse.ArgumentParser(prog="python -m diffskill_ros.train.feasibility_report",
                                 description="Mean feasibility of each tool's head from one demo group's starts to "
                                             "another's final and after-reset frames, by (skill, stage).")
    ap.add_argument("--data", required=True, nargs="+", metavar="DATA",
                    help="dataset directory (or directories) the run was trained on")
    ap.add_argument("--models", required=True, help="training run directory (or a bundle, models/<task>)")
    ap.add_argument("--json", action="store_true", help="print one JSON line instead of Markdown")
    a = ap.parse_args(argv)
    try:
        rep = feasibility_report(a.data[0] if len(a.data) == 1 else a.data, a.models)
    except (OSError, ValueError, CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(rep.to_json()) if a.json else rep.markdown())
    return 0


if __name__ == "__main__":
    sys.exit(main())
