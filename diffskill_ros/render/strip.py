"""Contact-sheet PNG of rendered frames: RGB on the top row, colour-mapped depth below."""

from __future__ import annotations

import os
import tempfile
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw


def _colormap(t: np.ndarray) -> np.ndarray:
    """(...,) values in [0, 1] -> (..., 3) uint8 via viridis (grey ramp if matplotlib is absent)."""
    try:
        from matplotlib import colormaps  # lazy: matplotlib costs ~0.3 s to import

        return (colormaps["viridis"](t)[..., :3] * 255.0 + 0.5).astype(np.uint8)
    except ImportError:  # pragma: no cover - matplotlib is a dependency, this is a safety net
        g = (t * 255.0 + 0.5).astype(np.uint8)
        return np.stack([g, g, g], axis=-1)


def depth_to_rgb(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Colour-map a depth image (H, W) metres over [lo, hi] (near = dark); NaN -> black (H, W, 3) uint8."""
    d = np.asarray(depth, dtype=np.float64)
    finite = np.isfinite(d)
    t = np.clip((np.where(finite, d, lo) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    out = _colormap(t)
    out[~finite] = 0
    return out


def save_strip(path: str | os.PathLike, frames: Sequence[tuple[np.ndarray, np.ndarray]],
               labels: Sequence[str] | None = None, scale: int = 2) -> str:
    """Write a PNG strip: one column per frame, RGB on top, depth (shared range) below.

    Args:
        path: output file (PNG). Written atomically: a temp file in the same folder, then
            ``os.replace``, so readers never see a half-written image.
        frames: list of (rgb (H, W, 3) uint8, depth (H, W) float metres, NaN = no return); all
            frames must share H and W.
        labels: optional caption per frame, drawn above its column.
        scale: integer nearest-neighbour upscaling of each frame (64 px frames are tiny).

    Returns:
        The path written, as a string.

    Raises:
        ValueError: empty ``frames``, mismatched shapes, wrong dtypes or label count.
    """
    if len(frames) == 0:
        raise ValueError("save_strip needs at least one frame")
    if labels is not None and len(labels) != len(frames):
        raise ValueError(f"{len(labels)} labels for {len(frames)} frames")
    if int(scale) != scale or scale < 1:
        raise ValueError(f"scale must be a positive integer, got {scale}")
    h, w = np.shape(frames[0][0])[:2]
    for i, (rgb, depth) in enumerate(frames):
        rgb = np.asarray(rgb)
        if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"frame {i}: rgb must be ({h}, {w}, 3) uint8, got {rgb.shape} {rgb.dtype}")
        if np.shape(depth) != (h, w):
            raise ValueError(f"frame {i}: depth must be ({h}, {w}), got {np.shape(depth)}")
    all_depth = np.concatenate([np.asarray(d, np.float64).reshape(-1) for _, d in frames])
    all_depth = all_depth[np.isfinite(all_depth)]
    lo, hi = (float(all_depth.min()), float(all_depth.max())) if all_depth.size else (0.0, 1.0)

    top = np.concatenate([np.asarray(rgb) for rgb, _ in frames], axis=1)
    bottom = np.concatenate([depth_to_rgb(d, lo, hi) for _, d in frames], axis=1)
    sheet = np.concatenate([top, bottom], axis=0)
    sheet = np.repeat(np.repeat(sheet, scale, axis=0), scale, axis=1)
    img = Image.fromarray(sheet)
    if labels is not None:
        band = 12
        canvas = Image.new("RGB", (img.width, img.height + band), (255, 255, 255))
        canvas.paste(img, (0, band))
        draw = ImageDraw.Draw(canvas)
        for i, text in enumerate(labels):
            draw.text((i * w * scale + 2, 0), str(text), fill=(0, 0, 0))
        img = canvas

    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".strip-", suffix=".png.tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            img.save(f, format="PNG")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path
