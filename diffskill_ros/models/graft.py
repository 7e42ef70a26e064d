"""Graft one tool's skill policy from other models of the same task into a run or bundle.

A retrain moves every skill policy at once, and a skill that got worse hides behind one that got
better: CutRearrange's session-39 bundle trained a better gripper and, on the same knife demos, a
knife whose cuts leave the gripper less to work with (docs/RESULTS.md, session 41). Grafting the
earlier knife back is a change of that one policy:

* the VAE, the feasibility and reward heads, the other tools' policies and BC are copied as they
  are, so the planner's plans do not change (``evaluate --reuse-plans`` pairs the runs);
* the donor must see the same inputs: the same task, action layout, policy architecture and
  image normalisation (depth range); its reward statistics do not matter to a policy;
* a single donor policy grafted into an M-member ensemble fills every member with it (the
  average of M copies is the policy itself); a donor ensemble needs the same M;
* ``--members 2`` replaces only those members (base member i by donor member i), so the ensemble
  mixes the two policies: its action is the members' mean, e.g. 2/3 base and 1/3 donor
  (LiftSpread's spatula, docs/RESULTS.md session 43).

::

    python -m diffskill_ros.models.graft --base models/CutRearrange --tool knife \\
        --donor /tmp/cr37/models/CutRearrange --out runs/CR41_knife37

The output is a run directory (``checkpoint.json``, safetensors parts), with the graft recorded
in ``checkpoint.json``'s ``extra.grafts``; ``python -m diffskill_ros.models.export`` bundles it.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any, Sequence

#: normalisation keys a policy's inputs depend on.
INPUT_NORMALIZATION = ("depth_near", "depth_far")


def graft_policy(base: str | os.PathLike, tool: str, donor: str | os.PathLike, out: str | os.PathLike,
                 members: Sequence[int] | None = None) -> dict[str, Any]:
    """Write ``out``: ``base``'s models with ``tool``'s skill policy taken from ``donor``.

    Args:
        members: indices of the base's ensemble members to replace (None: all). Member i takes the
            donor's member i, or the donor's one policy when it has a single member.

    Returns:
        The graft record stored in ``checkpoint.json`` (``extra.grafts[-1]``).

    Raises:
        CheckpointError: ``base`` or ``donor`` does not load.
        ValueError: ``out`` is ``base``; an unknown tool; the donor's task, action layout, policy
            architecture, image normalisation or ensemble size does not fit; ``members`` is empty,
            repeats an index or names one outside the ensemble.
    """
    import torch

    from diffskill_ros.models.checkpoint import load_skill_models, read_checkpoint_info, save_checkpoint, start_derived_run
    from diffskill_ros.models.policy import policy_members

    base, donor, out = Path(base), Path(donor), Path(out)
    if out.resolve() == base.resolve():
        raise ValueError(f"--out {out} is --base: the graft writes a new run and leaves the base as it is")
    info, dinfo = read_checkpoint_info(base), read_checkpoint_info(donor)
    models = load_skill_models(base, parts=tuple(p for p in ("vae", "skills", "bc") if p in info.get("weights", {})))
    given = load_skill_models(donor, parts=("vae", "skills"))
    mc, dc = models.config, given.config
    if tool not in mc.action_tools:
        raise ValueError(f"unknown tool {tool!r}; the base's tools: {list(mc.action_tools)}")
    if (mc.task, tuple(mc.action_tools), tuple(map(tuple, mc.action_slices))) != \
            (dc.task, tuple(dc.action_tools), tuple(map(tuple, dc.action_slices))):
        raise ValueError(f"{donor}: task {dc.task!r} with tools {list(dc.action_tools)} is not the base's "
                         f"({mc.task!r}, {list(mc.action_tools)}) or their action layout differs")
    if mc.policy != dc.policy:
        raise ValueError(f"{donor}: policy architecture {dc.policy} is not the base's {mc.policy}")
    bn, dn = info.get("normalization", {}), dinfo.get("normalization", {})
    if any(bn.get(k) != dn.get(k) for k in INPUT_NORMALIZATION):
        raise ValueError(f"{donor}: image normalisation {[dn.get(k) for k in INPUT_NORMALIZATION]} is not the base's "
                         f"{[bn.get(k) for k in INPUT_NORMALIZATION]}: the policy would see other inputs")
    k = mc.action_tools.index(tool)
    targets, sources = policy_members(models.policies[k]), policy_members(given.policies[k])
    if len(sources) not in (1, len(targets)):
        raise ValueError(f"{donor}: {len(sources)} policy members for {tool!r}; the base has {len(targets)} "
                         f"(a single donor fills every member)")
    chosen = list(range(len(targets))) if members is None else [int(i) for i in members]
    if not chosen or len(set(chosen)) != len(chosen) or not all(0 <= i < len(targets) for i in chosen):
        raise ValueError(f"members {list(members or [])}: need distinct indices in 0..{len(targets) - 1} "
                         f"(the base's {tool!r} ensemble)")
    with torch.no_grad():
        for i in chosen:
            targets[i].load_state_dict(sources[0 if len(sources) == 1 else i].state_dict())

    extra = start_derived_run(base, out)
    record = {"tool": tool, "base": str(base), "base_weights": info.get("weights", {}), "donor": str(donor),
              "donor_weights": dinfo.get("weights", {}), "donor_members": len(sources), "members": len(targets),
              "replaced_members": chosen}
    extra["grafts"] = [*extra.get("grafts", []), record]
    # The dataset digest stays the base's: its VAE and heads were trained on it.
    save_checkpoint(out, models, ["skills"], info["dataset_manifest_sha256"], extra=extra)
    return record


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m diffskill_ros.models.graft",
        description="Take one tool's skill policy from other models of the same task (same action layout, policy "
                    "architecture and image normalisation) into a run or bundle, keeping its VAE, heads, other "
                    "policies and BC as they are (the plans do not change). A single donor policy fills every "
                    "member of an ensemble.")
    p.add_argument("--base", required=True, metavar="MODELS", help="run directory or bundle to start from (read only)")
    p.add_argument("--tool", required=True, help="the tool whose policy is replaced, e.g. knife")
    p.add_argument("--donor", required=True, metavar="MODELS", help="run directory or bundle the policy comes from")
    p.add_argument("--out", required=True, help="run directory to write (not --base)")
    p.add_argument("--members", type=int, nargs="+", default=None, metavar="I",
                   help="replace only these members of the base's ensemble (0-based; member i takes the donor's "
                        "member i), mixing the two policies (default: all)")
    return p


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; prints the graft record as JSON (exit 2 on bad input)."""
    a = build_parser().parse_args(argv)
    from diffskill_ros.models.checkpoint import derived_run_cli
    return derived_run_cli(lambda: graft_policy(a.base, a.tool, a.donor, a.out, members=a.members))


if __name__ == "__main__":
    sys.exit(main())
