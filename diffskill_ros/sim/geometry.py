"""Tool -> collider layout, the one definition shared by physics, losses, generators and rendering.

Plain Python (no Taichi, no torch), so every side imports it cheaply. A tool is one collider,
except the gripper: two BOX fingers at ``pos + finger * R(quat) (0, 0, gap / 2)``, finger -1 / +1
(see ``sdf.py`` for the kinds and their 4-float sizes).
"""

from __future__ import annotations

from typing import NamedTuple

from diffskill_ros.config import ToolSpec

#: Collider kinds (the integers the Taichi kernels switch on).
BOX, CAPSULE, KNIFE = 0, 1, 2
#: ToolSpec.shape -> collider kind (the gripper's fingers are boxes).
KIND_IDS = {"box": BOX, "capsule": CAPSULE, "knife": KNIFE, "gripper": BOX}


class ColliderPart(NamedTuple):
    """One collider of a tool: kind, size (4 floats, metres/radians), finger (0, or -1 / +1)."""

    suffix: str
    kind: int
    size: tuple[float, float, float, float]
    finger: int


def size4(tool: ToolSpec) -> tuple[float, float, float, float]:
    """The tool's shape floats padded to the 4 the SDF kernels take."""
    return tuple(float(s) for s in tool.size) + (0.0,) * (4 - len(tool.size))  # type: ignore[return-value]


def collider_parts(tool: ToolSpec) -> list[ColliderPart]:
    """The colliders of ``tool``, in the fixed order the simulator lays them out."""
    if tool.shape not in KIND_IDS:
        raise ValueError(f"tool {tool.name}: unknown shape {tool.shape!r} (known: {sorted(KIND_IDS)})")
    if tool.shape == "gripper":
        return [ColliderPart("_a", BOX, size4(tool), -1), ColliderPart("_b", BOX, size4(tool), 1)]
    return [ColliderPart("", KIND_IDS[tool.shape], size4(tool), 0)]
