"""Export a training run as a bundle (models/<task>/), optionally with float16 weights.

A bundle is what ``evaluate``, the demo, ``planner_node`` and ``policy_node`` load by default and
must fit 10 MB per task (issue 6). A 3-member policy ensemble (``train --policy-ensemble 3``)
takes LiftSpread's float32 weights to ~14 MB; stored as float16 the skills and BC parts halve,
and :func:`~diffskill_ros.models.checkpoint.load_skill_models` casts them back to float32 as it
copies them into the modules, so every consumer runs unchanged (in float32, on rounded weights).

The VAE is never halved: the latent prior (``latent_prior.json``) is tied to its exact weights,
and every observation the planner and policies see goes through it.

::

    python -m diffskill_ros.models.export --run runs/LS29_MN --out models/LiftSpread --half skills bc \\
        --planner '{"objective": "log"}'
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import torch
from safetensors.torch import load_file

from diffskill_ros.data.trajectory import atomic_write_bytes, file_sha256
from diffskill_ros.models.checkpoint import (CHECKPOINT_JSON, CheckpointError, load_skill_models, part_file,
                                             read_checkpoint_info, write_part_file)
from diffskill_ros.planning.config import PLANNER_JSON, check_bundle_settings

#: parts that may be stored as float16 (the VAE stays float32: module docstring).
HALVABLE = ("skills", "bc")
#: files copied as they are when the run has them (provenance and the VAE's latent prior).
SIDE_FILES = ("metrics.json", "latent_prior.json")


@dataclass(frozen=True)
class ExportReport:
    """What :func:`export_bundle` wrote and how far the rounded weights moved the outputs.

    Args:
        out: the bundle directory.
        bytes_by_part: weights file size per part, bytes.
        half: the parts stored as float16.
        max_abs_diff: per output ('action', 'done', 'feasibility', 'reward', 'bc_action'), the
            largest |exported - run| on a fixed random probe (4 observation/goal pairs, 64 latent
            pairs); 0 where nothing was halved.
    """

    out: Path
    bytes_by_part: dict[str, int]
    half: tuple[str, ...]
    max_abs_diff: dict[str, float]

    @property
    def total_bytes(self) -> int:
        return sum(self.bytes_by_part.values())


def _probe(models, parts: Sequence[str]) -> dict[str, torch.Tensor]:
    """Outputs of every head on a fixed random probe (seeded, so two model sets see the same inputs)."""
    g = torch.Generator().manual_seed(0)
    c, s, d = models.config.vae.in_channels, models.config.vae.image_size, models.config.vae.latent_dim
    obs, goal = torch.rand(4, c, s, s, generator=g), torch.rand(4, c, s, s, generator=g)
    z_t, z_g = torch.randn(64, d, generator=g), torch.randn(64, d, generator=g)
    out: dict[str, torch.Tensor] = {}
    with torch.no_grad():
        if "skills" in parts:
            acts = [models.act(k, obs, goal) for k in range(models.config.n_tools)]
            out["action"] = torch.cat([a for a, _ in acts])
            out["done"] = torch.cat([p for _, p in acts])
            out["feasibility"] = torch.cat([models.feasibility_prob(k, z_t, z_g) for k in range(models.config.n_tools)])
            out["reward"] = models.reward_value(z_t, z_g)
        if "bc" in parts:
            out["bc_action"] = models.act_bc(obs, goal)[0]
    return out


def export_bundle(run_dir: str | os.PathLike, out_dir: str | os.PathLike, half: Sequence[str] = (),
                  planner: dict[str, Any] | None = None) -> ExportReport:
    """Copy a run's checkpoint into ``out_dir`` (created; its other files, e.g. README.md, stay).

    Args:
        run_dir: training run directory (checkpoint.json + safetensors).
        out_dir: bundle directory.
        half: parts (of :data:`HALVABLE`) to store as float16.
        planner: the planner settings the bundle was validated with, written to ``planner.json``
            (:func:`~diffskill_ros.planning.config.check_bundle_settings`); None: the run's own
            ``planner.json`` if it has one. Without settings (an empty dict, or None and a run
            without the file) no ``planner.json`` is written and an older bundle's is removed,
            so the bundle never keeps settings it was not validated with.

    Returns:
        :class:`ExportReport`.

    Raises:
        CheckpointError: the run does not load (every part's SHA-256 is checked first).
        ValueError: an unknown part in ``half``, or invalid planner settings. Nothing is written then.
    """
    run, out = Path(run_dir), Path(out_dir)
    half = tuple(dict.fromkeys(half))
    bad = [p for p in half if p not in HALVABLE]
    if bad:
        raise ValueError(f"cannot store {bad} as float16: only {list(HALVABLE)} (the VAE stays float32, "
                         f"its latent prior is tied to its exact weights)")
    where = "--planner"
    if planner is None and (run / PLANNER_JSON).exists():
        where = str(run / PLANNER_JSON)
        try:
            planner = json.loads((run / PLANNER_JSON).read_text())
        except ValueError as exc:
            raise ValueError(f"{where}: not valid JSON ({exc})") from exc
    if planner is not None:
        check_bundle_settings(planner, where)  # the rule resolve_for_run applies when it is loaded
    doc = read_checkpoint_info(run)
    parts = tuple(p for p in ("vae", "skills", "bc") if p in doc.get("weights", {}))
    missing = [p for p in half if p not in parts]
    if missing:
        raise ValueError(f"{run}: no {missing} weights to halve (parts: {list(parts)})")
    reference = load_skill_models(run, parts=parts)  # raises CheckpointError on a corrupt run

    out.mkdir(parents=True, exist_ok=True)
    weights, sizes = {}, {}
    for part in parts:
        src, dst = run / part_file(part), out / part_file(part)
        if part in half:
            tensors = {k: (v.half() if v.is_floating_point() else v) for k, v in load_file(str(src)).items()}
            weights[part] = write_part_file(tensors, dst, part, dtype="float16")
        else:
            tmp = out / f".{part_file(part)}.tmp"
            shutil.copyfile(src, tmp)
            os.chmod(tmp, 0o644)
            os.replace(tmp, dst)
            weights[part] = file_sha256(dst)
        sizes[part] = dst.stat().st_size
    for p in ("vae", "skills", "bc"):  # a part the run lacks must not linger from an older bundle
        if p not in parts and (out / part_file(p)).exists():
            (out / part_file(p)).unlink()
    for name in SIDE_FILES:
        if (run / name).exists():
            data = (run / name).read_bytes()
            atomic_write_bytes(out / name, lambda f, data=data: f.write(data))
        elif (out / name).exists():
            (out / name).unlink()
    if planner:
        text = (json.dumps(planner) + "\n").encode()
        atomic_write_bytes(out / PLANNER_JSON, lambda f: f.write(text))
    elif (out / PLANNER_JSON).exists():
        (out / PLANNER_JSON).unlink()
    new_doc = {**doc, "weights": weights, "extra": {**doc.get("extra", {}), "exported_from": str(run),
                                                    "float16_parts": list(half)}}
    text = json.dumps(new_doc, indent=1, sort_keys=True).encode()
    atomic_write_bytes(out / CHECKPOINT_JSON, lambda f: f.write(text))

    exported = load_skill_models(out, parts=parts)
    a, b = _probe(reference, parts), _probe(exported, parts)
    diffs = {k: float((a[k] - b[k]).abs().max()) for k in a}
    return ExportReport(out, sizes, half, diffs)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m diffskill_ros.models.export",
                                description="Copy a training run's checkpoint into a bundle directory (models/<task>), "
                                            "optionally storing the skills and BC weights as float16 to fit the "
                                            "10 MB budget; checks the copy loads and reports how far the rounded "
                                            "weights move every head's outputs.")
    p.add_argument("--run", required=True, help="training run directory")
    p.add_argument("--out", required=True, help="bundle directory (created; README.md and other files stay)")
    p.add_argument("--half", nargs="*", default=[], choices=HALVABLE, metavar="PART",
                   help=f"parts stored as float16, of {list(HALVABLE)} (default none)")
    p.add_argument("--planner", default=None,
                   help="planner.json content as JSON, e.g. '{\"objective\": \"log\"}' (default: the run's "
                        "planner.json if any; '{}' writes none)")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        planner = None if a.planner is None else json.loads(a.planner)  # checked by export_bundle
        rep = export_bundle(a.run, a.out, a.half, planner)
    except (ValueError, CheckpointError, OSError) as exc:
        print(f"export: {exc}", file=sys.stderr)
        return 2
    sizes = ", ".join(f"{p} {n / 2**20:.2f} MB" for p, n in rep.bytes_by_part.items())
    print(f"{rep.out}: {rep.total_bytes / 2**20:.2f} MB of weights ({sizes}); float16: {list(rep.half) or 'none'}")
    print("largest output change from the rounding: "
          + ", ".join(f"{k} {v:.2e}" for k, v in rep.max_abs_diff.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
