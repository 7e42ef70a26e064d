"""Checkpoints of a training run: safetensors weights (no pickle) + JSON, validated on load.

A run directory holds::

    checkpoint.json     format, version, model config, normalisation, dataset manifest SHA-256,
                        and the SHA-256 of each weights file present
    vae.safetensors     part 'vae'     (stage 1)
    skills.safetensors  part 'skills'  (stage 2: policies, feasibility, reward)
    bc.safetensors      part 'bc'      (BC baseline)
    latent_prior.json   the training images' latent distribution, tied to the VAE weights
                        (:mod:`diffskill_ros.models.latent_prior`; optional)

Loading checks, in order, and raises :class:`CheckpointError` with the file and the reason: the
JSON parses and has this format/version; the config builds; each requested part is present;
each weights file's SHA-256 matches; tensor names and shapes match the config; optionally, the
dataset manifest hash matches the caller's.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from diffskill_ros.config import from_dict, to_dict
from diffskill_ros.data.normalize import Normalization
from diffskill_ros.data.trajectory import atomic_write_bytes, file_sha256
from diffskill_ros.models.latent_prior import load_latent_prior
from diffskill_ros.models.skill_set import PARTS, SkillModels, SkillModelsConfig

CHECKPOINT_FORMAT = "diffskill_ros.skill_models"
CHECKPOINT_VERSION = 1
CHECKPOINT_JSON = "checkpoint.json"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, or does not match the expected config or data."""


def part_file(part: str) -> str:
    """File name of a checkpoint part."""
    return f"{part}.safetensors"


def write_part_file(state: Mapping[str, torch.Tensor], path: str | os.PathLike, part: str, **meta: str) -> str:
    """Write one part's tensors to ``path`` atomically, readable by all; return its SHA-256.

    The same tensors and metadata give the same bytes: safetensors writes a metadata map in hash
    order, so the metadata (format, part, ``meta``) goes in as one key holding sorted JSON.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    info = json.dumps({"format": CHECKPOINT_FORMAT, "part": part, **meta}, sort_keys=True)
    save_file(dict(state), str(tmp), metadata={"diffskill_ros": info})
    os.chmod(tmp, 0o644)  # safetensors writes 0600; bundles are shared (git, other users)
    os.replace(tmp, path)
    return file_sha256(path)


#: the skills part's tensors a plan depends on (with the VAE): the heads, not the policies.
PLANNING_PREFIXES = ("feasibility.", "reward.")


#: the files of a run or bundle that a derived run (``train.finetune``, ``models.graft``) starts from.
DERIVED_RUN_FILES = ("checkpoint.json", "vae.safetensors", "skills.safetensors", "bc.safetensors", "latent_prior.json",
                     "planner.json", "metrics.json")
#: ``checkpoint.json`` extras that describe one export, not the models (a derived run drops them).
EXPORT_EXTRAS = ("exported_from", "float16_parts")


def start_derived_run(src: str | os.PathLike, dst: str | os.PathLike) -> dict[str, Any]:
    """Copy ``src``'s :data:`DERIVED_RUN_FILES` into ``dst`` (each atomically; the parts a derived run
    does not rewrite stay byte for byte) and return ``src``'s checkpoint extras less
    :data:`EXPORT_EXTRAS`, for the derived run's own :func:`save_checkpoint`."""
    src, dst = Path(src), Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    for name in DERIVED_RUN_FILES:
        if (src / name).exists():
            tmp = dst / f".{name}.tmp"
            tmp.write_bytes((src / name).read_bytes())
            os.replace(tmp, dst / name)
    extra = read_checkpoint_info(src).get("extra", {})
    return {k: v for k, v in (extra if isinstance(extra, dict) else {}).items() if k not in EXPORT_EXTRAS}


def derived_run_cli(job: Callable[[], Mapping[str, Any]]) -> int:
    """The exit status of a derived-run command (``train.finetune``, ``train.decoder``,
    ``models.graft``): ``job()``'s record printed as JSON and 0, or, on bad input (a
    :class:`CheckpointError`, ValueError or FileNotFoundError raised by ``job``), the message on
    stderr and 2."""
    try:
        record = job()
    except (CheckpointError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(dict(record), indent=1, sort_keys=True))
    return 0


def _tensors_digest(path: Path, prefixes: tuple[str, ...]) -> str | None:
    """SHA-256 of a safetensors file's tensors whose names start with ``prefixes`` (names, shapes,
    float32 values); None if the file is missing or unreadable."""
    from safetensors import safe_open
    h = hashlib.sha256()
    try:
        with safe_open(str(path), "pt") as f:
            for name in sorted(k for k in f.keys() if k.startswith(prefixes)):
                t = f.get_tensor(name).float().contiguous()
                h.update(f"{name}|{tuple(t.shape)}|".encode())
                h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    except (SafetensorError, OSError, ValueError, RuntimeError):
        return None
    return h.hexdigest()


def planning_weights_digest(run_dir: str | os.PathLike) -> str | None:
    """SHA-256 of the skills part's feasibility and reward tensors (names, shapes, float32 values).

    Plans depend on the VAE and these heads only, so models whose policies were fine-tuned
    (``train.finetune``) plan as the models they started from, and this digest says so where
    the skills file's SHA-256 cannot. The values are hashed as the models compute with them,
    in float32: a float16 bundle's heads and their float32 copy in a fine-tuned run are the
    same heads. None if the file is missing or unreadable.
    """
    return _tensors_digest(Path(run_dir) / part_file("skills"), PLANNING_PREFIXES)


#: the VAE part's tensors that encode (observation and goal -> latent): all a plan needs of the
#: VAE unless the planner re-ranks at encode(decode(z)).
ENCODER_PREFIXES = ("vae.encoder.", "vae.to_stats.")


def encoder_weights_digest(run_dir: str | os.PathLike) -> str | None:
    """SHA-256 of the VAE's encoder tensors (as :func:`planning_weights_digest`): models whose
    decoder alone was retrained (``train.decoder``) encode, and so plan, as the models they
    started from. None if the file is missing or unreadable."""
    return _tensors_digest(Path(run_dir) / part_file("vae"), ENCODER_PREFIXES)


def save_checkpoint(run_dir: str | os.PathLike, models: SkillModels, parts: Iterable[str], manifest_digest: str,
                    extra: Mapping[str, Any] | None = None) -> Path:
    """Write the given parts' weights and (re)write ``checkpoint.json`` atomically.

    Parts already in the run directory and not rewritten stay listed (e.g. stage 2 keeps the VAE).

    Args:
        run_dir: the run directory.
        models: the models (their config and normalisation are stored).
        parts: subset of ('vae', 'skills', 'bc') to write.
        manifest_digest: SHA-256 of the dataset manifest the models were trained on.
        extra: JSON-serialisable extras (training config, metrics).

    Returns:
        Path of ``checkpoint.json``.
    """
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    meta_path = d / CHECKPOINT_JSON
    weights: dict[str, str] = {}
    if meta_path.exists():
        old = _read_json(meta_path)
        old_cfg = old.get("config")
        if old.get("dataset_manifest_sha256") == manifest_digest and isinstance(old_cfg, dict):
            # a part stays listed while what shapes it is unchanged (e.g. skills retrained as
            # another member count or policy architecture keep the VAE)
            new_cfg = to_dict(models.config)
            weights = {k: v for k, v in old.get("weights", {}).items()
                       if k in _PART_SHAPE and _part_shape(old_cfg, k) == _part_shape(new_cfg, k)}
    for part in parts:
        if part not in PARTS:
            raise ValueError(f"unknown part {part!r}; parts: {list(PARTS)}")
        state = {k: v.detach().cpu().contiguous() for k, v in models.part_state(part).items()}
        weights[part] = write_part_file(state, d / part_file(part), part)
    doc = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "config": to_dict(models.config),
           "normalization": models.normalization.to_dict(), "dataset_manifest_sha256": manifest_digest,
           "weights": weights, "extra": dict(extra or {})}
    text = json.dumps(doc, indent=1, sort_keys=True).encode()
    atomic_write_bytes(meta_path, lambda f: f.write(text))
    return meta_path


#: model config keys added after models were saved without them, with the value those models have
#: (one member): readers treat an absent key as this value
CONFIG_DEFAULTS_BEFORE_THEY_EXISTED = {"policy_ensemble": 1, "feasibility_ensemble": 1}


def config_without_old_defaults(config: dict[str, Any]) -> dict[str, Any]:
    """A stored model config less the keys that hold :data:`CONFIG_DEFAULTS_BEFORE_THEY_EXISTED`'s
    value: the config as models saved before those keys would have it, so a config written by
    newer code (which records them) and an older one of the same models compare equal."""
    return {k: v for k, v in config.items()
            if k not in CONFIG_DEFAULTS_BEFORE_THEY_EXISTED or v != CONFIG_DEFAULTS_BEFORE_THEY_EXISTED[k]}

# The config fields that shape each part's weights (the VAE's KL weight is a training setting).
_PART_SHAPE = {"vae": ("task", "vae"),
               "skills": ("task", "action_tools", "action_slices", "head", "policy", "policy_ensemble",
                          "feasibility_ensemble"),
               "bc": ("task", "action_tools", "action_slices", "policy")}


def _part_shape(config: dict[str, Any], part: str) -> dict[str, Any]:
    """The fields of a stored model config that shape ``part`` (absent ones as
    :data:`CONFIG_DEFAULTS_BEFORE_THEY_EXISTED`)."""
    out = {k: config.get(k, CONFIG_DEFAULTS_BEFORE_THEY_EXISTED.get(k)) for k in _PART_SHAPE[part]}
    if isinstance(out.get("vae"), dict):
        out["vae"] = {k: v for k, v in out["vae"].items() if k != "beta"}
    return out


def _read_json(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise CheckpointError(f"{path} not found: not a training run directory (run diffskill_ros.train)") from e
    except (ValueError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path} is corrupt (invalid JSON: {e})") from e
    if not isinstance(doc, dict) or doc.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    if doc.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint version {doc.get('version')}, this code reads {CHECKPOINT_VERSION}")
    return doc


def read_checkpoint_info(run_dir: str | os.PathLike) -> dict[str, Any]:
    """The validated-format ``checkpoint.json`` document (no weights loaded)."""
    return _read_json(Path(run_dir) / CHECKPOINT_JSON)


def load_skill_models(run_dir: str | os.PathLike, device: str | torch.device = "cpu",
                      parts: Iterable[str] = ("vae", "skills"), expected_manifest_digest: str | None = None,
                      expected_config: SkillModelsConfig | None = None) -> SkillModels:
    """Load a run's models for the planner / policy nodes (eval mode).

    Args:
        run_dir: training run directory.
        device: torch device.
        parts: parts that must be present and are loaded (others keep their initial weights).
        expected_manifest_digest: if given, the checkpoint must come from this dataset.
        expected_config: if given, the stored config must equal it.

    Raises:
        CheckpointError: with the file and the reason (see the module docstring).
    """
    d = Path(run_dir)
    meta_path = d / CHECKPOINT_JSON
    doc = _read_json(meta_path)
    try:
        config = from_dict(SkillModelsConfig, doc["config"])
        norm = Normalization.from_dict(doc["normalization"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{meta_path}: invalid model config or normalization ({e})") from e
    if expected_manifest_digest is not None and doc.get("dataset_manifest_sha256") != expected_manifest_digest:
        raise CheckpointError(f"{meta_path}: trained on dataset manifest {str(doc.get('dataset_manifest_sha256'))[:12]}..., "
                              f"expected {expected_manifest_digest[:12]}...")
    if expected_config is not None and config != expected_config:
        raise CheckpointError(f"{meta_path}: model config differs from the expected one")
    models = SkillModels(config, norm)
    state = models.state_dict()
    for part in parts:
        if part not in PARTS:
            raise CheckpointError(f"unknown part {part!r}; parts: {list(PARTS)}")
        path = d / part_file(part)
        recorded = doc.get("weights", {}).get(part)
        if recorded is None or not path.exists():
            raise CheckpointError(f"{path}: part {part!r} missing from the run (train that stage first)")
        if file_sha256(path) != recorded:
            raise CheckpointError(f"{path}: SHA-256 does not match {CHECKPOINT_JSON} (corrupt or replaced file)")
        try:
            tensors = load_file(str(path))
        except (SafetensorError, OSError, ValueError) as e:
            raise CheckpointError(f"{path}: unreadable safetensors file ({e})") from e
        want = {k for k in state if k.startswith(PARTS[part])}
        if set(tensors) != want:
            missing, unexpected = sorted(want - set(tensors))[:3], sorted(set(tensors) - want)[:3]
            raise CheckpointError(f"{path}: tensor names do not match the config (missing {missing}, unexpected {unexpected})")
        for k, v in tensors.items():
            if v.shape != state[k].shape:
                raise CheckpointError(f"{path}: {k} has shape {tuple(v.shape)}, config expects {tuple(state[k].shape)}")
        state.update(tensors)
    models.load_state_dict(state)
    models.latent_prior, models.latent_prior_error = None, "the VAE was not loaded"
    if "vae" in parts:
        try:
            models.latent_prior = load_latent_prior(d, doc.get("weights", {}).get("vae"), config.vae.latent_dim)
            models.latent_prior_error = None
        except (FileNotFoundError, ValueError) as e:  # only planning with latent_prior='data' needs it
            models.latent_prior_error = str(e)
    return models.to(device).eval()
