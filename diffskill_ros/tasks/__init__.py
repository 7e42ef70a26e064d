"""Task configurations (declarative YAML) and their seeded (initial state, goal) generators."""

from __future__ import annotations

from importlib import resources
from typing import Any, Mapping

import yaml

from diffskill_ros.config import TaskConfig, from_dict

#: Task name -> YAML file in diffskill_ros/configs.
TASK_FILES = {
    "LiftSpread": "lift_spread.yaml",
    "GatherTransport": "gather_transport.yaml",
    "CutRearrange": "cut_rearrange.yaml",
    "Lift": "lift.yaml",
    "Spread": "spread.yaml",
}
TASK_NAMES = tuple(TASK_FILES)


def load_task(name: str, overrides: Mapping[str, Any] | None = None) -> TaskConfig:
    """Load a task's frozen config from its YAML, optionally overlaying a nested dict."""
    if name not in TASK_FILES:
        raise KeyError(f"unknown task {name!r}; tasks: {list(TASK_FILES)}")
    text = resources.files("diffskill_ros.configs").joinpath(TASK_FILES[name]).read_text()
    data = yaml.safe_load(text)
    if overrides:
        data = merge_overrides(data, overrides)
    return from_dict(TaskConfig, data)


def merge_overrides(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``over`` overlaid: nested mappings merge key by key, anything else replaces."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge_overrides(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out
