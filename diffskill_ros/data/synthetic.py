"""Structured fake demonstrations for tests and benchmarks (no simulator needed).

A 2-D "dough" blob on a table, seen by a fixed camera, is described by four numbers
(cx, cy, rx, ry) in pixels: centre, half width, half thickness. Tools act on it differently, so
skill models have something real to learn:

* ``spatula``  (dims x, y, ...): translates the blob (cx += 1.5 a_x, cy += 1.0 a_y per step);
* ``rolling_pin`` (dims spin, ...): flattens it at constant area (rx *= 1 + 0.04 a, ry /= same);
* ``gripper`` (dims x, y, z, rx, ry, rz, gap): narrows it (rx /= 1 + 0.04 a_gap, ry *= same);
* ``knife`` (dims x, y, z): shifts it vertically (cy += 1.0 a_y).

Each demo is a noisy proportional controller from a random start to a random goal reachable by
its tool; ``emd`` is the distance in normalised blob parameters, ``rewards`` = -emd after each
step. The tool is drawn as a coloured bar that moves with the actions. Depth is a tilted table
plane (0.6-1.0 m) with NaN ("no return") in the top rows, the blob nearer by its thickness.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from diffskill_ros.data.manifest import Manifest
from diffskill_ros.data.trajectory import (
    TOOL_STATE_DIM, Trajectory, TrajectoryMeta, trajectory_filename, write_trajectory,
)

#: Action layout of each synthetic tool (names as in the task YAMLs).
SYNTHETIC_TOOL_DIMS: dict[str, tuple[str, ...]] = {
    "rolling_pin": ("spin", "yaw", "dy", "slide"),
    "spatula": ("x", "y", "z", "rx", "ry", "rz"),
    "gripper": ("x", "y", "z", "rx", "ry", "rz", "gap"),
    "knife": ("x", "y", "z"),
}
_TOOL_COLOURS = {"rolling_pin": (200, 60, 60), "spatula": (60, 90, 220), "gripper": (60, 180, 80),
                 "knife": (150, 150, 150)}
SYNTHETIC_GENERATOR_VERSION = "synthetic-1"
_SKY_ROWS = 10


def _render(params: np.ndarray, tool_xy: np.ndarray, tools: Sequence[str], size: int) -> tuple[np.ndarray, np.ndarray]:
    """Render blob params (4,) and tool positions (K, 2) px to (rgb uint8 (H,W,3), depth float32 (H,W))."""
    rows, cols = np.mgrid[0:size, 0:size].astype(np.float32)
    rows += 0.5
    cols += 0.5
    s = size / 64.0
    depth = (0.6 + 0.4 * (1.0 - rows / size)).astype(np.float32)
    rgb = np.empty((size, size, 3), np.float32)
    rgb[:] = (170, 150, 120)
    rgb[: int(_SKY_ROWS * s)] = (30, 30, 40)
    depth[: int(_SKY_ROWS * s)] = np.nan
    cx, cy, rx, ry = params * s
    r2 = ((cols - cx) / rx) ** 2 + ((rows - cy) / ry) ** 2
    inside = r2 < 1.0
    bump = np.sqrt(np.clip(1.0 - r2, 0.0, 1.0))
    rgb[inside] = (np.array([235.0, 205.0, 120.0]) * (0.7 + 0.3 * bump[inside, None]))
    depth = np.where(inside, depth - 0.002 * ry / s * bump, depth).astype(np.float32)
    for k, name in enumerate(tools):
        tx, ty = tool_xy[k] * s
        bar = (np.abs(cols - tx) < 6 * s) & (np.abs(rows - ty) < 1.5 * s)
        rgb[bar] = _TOOL_COLOURS.get(name, (255, 0, 255))
        depth = np.where(bar, np.float32(0.55), depth)
    return np.clip(rgb, 0, 255).astype(np.uint8), depth.astype(np.float32)


def _tool_states(tool_xy: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """(K, 8) tool states from pixel positions: pos (x, y, 0) metres, identity quat, gap."""
    k = tool_xy.shape[0]
    out = np.zeros((k, TOOL_STATE_DIM), np.float32)
    out[:, 0:2] = tool_xy / 64.0
    out[:, 3] = 1.0
    out[:, 7] = gap
    return out


def _apply(params: np.ndarray, a: np.ndarray, tool: str) -> np.ndarray:
    """Blob params after one action of ``tool`` (a = that tool's dims)."""
    cx, cy, rx, ry = params
    if tool == "spatula":
        cx, cy = cx + 1.5 * a[0], cy + 1.0 * a[1]
    elif tool == "rolling_pin":
        f = 1.0 + 0.04 * a[0]
        rx, ry = rx * f, ry / f
    elif tool == "gripper":
        f = 1.0 + 0.04 * a[6]
        rx, ry = rx / f, ry * f
    elif tool == "knife":
        cy = cy + 1.0 * a[1]
    return np.array([np.clip(cx, 8, 56), np.clip(cy, 18, 56), np.clip(rx, 3, 24), np.clip(ry, 1.5, 12)],
                    np.float32)


def _controller(params: np.ndarray, goal: np.ndarray, tool: str, dims: int, rng: np.random.Generator) -> np.ndarray:
    """Noisy proportional controller toward the goal, in the tool's dims, clipped to [-1, 1]."""
    a = np.zeros(dims, np.float32)
    if tool == "spatula":
        a[0], a[1] = (goal[0] - params[0]) / 1.5 * 0.12, (goal[1] - params[1]) * 0.12
    elif tool == "rolling_pin":
        a[0] = np.log(goal[2] / params[2]) / 0.04 * 0.12
    elif tool == "gripper":
        a[6] = np.log(params[2] / goal[2]) / 0.04 * 0.12
    elif tool == "knife":
        a[1] = (goal[1] - params[1]) * 0.12
    a += rng.normal(0.0, 0.05, dims).astype(np.float32)
    return np.clip(a, -1.0, 1.0)


def _random_goal(start: np.ndarray, tool: str, rng: np.random.Generator) -> np.ndarray:
    g = start.copy()
    if tool == "spatula":
        g[0] += rng.uniform(-14, 14)
        g[1] += rng.uniform(-6, 6)
    elif tool == "rolling_pin":
        f = rng.uniform(1.1, 1.8)
        g[2], g[3] = g[2] * f, g[3] / f
    elif tool == "gripper":
        f = rng.uniform(1.1, 1.6)
        g[2], g[3] = g[2] / f, g[3] * f
    elif tool == "knife":
        g[1] += rng.uniform(-6, 6)
    return _apply(g, np.zeros(7, np.float32), "none")


def _distance(p: np.ndarray, g: np.ndarray) -> float:
    """Normalised parameter distance, a stand-in for Sinkhorn (~0.05-0.5)."""
    return float(np.linalg.norm((p - g) / np.array([64.0, 64.0, 24.0, 12.0])))


#: Metres per synthetic pixel when the blob is turned into particles.
_PARTICLE_SCALE = 0.005


def blob_particles(params: np.ndarray, n: int = 64) -> np.ndarray:
    """float32 (n, 3) "dough particles" of blob params (4,): fixed points of the unit disk stretched
    to the blob's ellipse, metres (x = column, y = row, z = a fixed 1 cm spread)."""
    u = np.random.default_rng(7).uniform(-1.0, 1.0, (4 * n, 3))
    u = u[(u[:, 0] ** 2 + u[:, 1] ** 2) < 1.0][:n]
    cx, cy, rx, ry = (float(v) for v in params)
    return (np.stack([cx + rx * u[:, 0], cy + ry * u[:, 1], 2.0 * u[:, 2]], 1) * _PARTICLE_SCALE).astype(np.float32)


def make_synthetic_trajectory(tools: Sequence[str], skill: str, config_index: int, T: int, seed: int,
                              image_size: int = 64, split: str = "train", reset_frames: int = 3,
                              particles: bool = False) -> Trajectory:
    """One synthetic demo of ``skill`` (a tool name) on configuration ``config_index``.

    Args:
        tools: actuated tools in action-vector order (keys of :data:`SYNTHETIC_TOOL_DIMS`).
        skill: the tool the demo uses.
        config_index: configuration index (the start state depends only on it and ``seed``).
        T: action steps.
        seed: dataset seed.
        image_size: H = W.
        split: configuration split name.
        reset_frames: length R of the fake reset motion.
        particles: also store per-frame and goal particles (:func:`blob_particles`).
    """
    tools = tuple(tools)
    unknown = [t for t in tools if t not in SYNTHETIC_TOOL_DIMS]
    if unknown or skill not in tools:
        raise ValueError(f"synthetic tools must be in {sorted(SYNTHETIC_TOOL_DIMS)} and include skill {skill!r}")
    slices, i = {}, 0
    for t in tools:
        slices[t] = (i, i + len(SYNTHETIC_TOOL_DIMS[t]))
        i += len(SYNTHETIC_TOOL_DIMS[t])
    A = i
    cfg_rng = np.random.default_rng([seed, config_index])
    start = np.array([cfg_rng.uniform(22, 42), cfg_rng.uniform(32, 46), cfg_rng.uniform(10, 14),
                      cfg_rng.uniform(5, 7)], np.float32)
    rng = np.random.default_rng([seed, config_index, tools.index(skill) + 1])
    goal = _random_goal(start, skill, rng)
    k_skill = tools.index(skill)
    tool_home = np.array([[8.0 + 16 * k, 14.0] for k in range(len(tools))], np.float32)
    tool_xy = tool_home.copy()
    params = start.copy()
    lo, hi = slices[skill]
    rgbs, depths, states, acts, emds, parts = [], [], [], [], [], []
    for t in range(T + 1):
        parts.append(blob_particles(params))
        tool_xy[k_skill] = params[:2] - np.array([0.0, params[3] + 3.0], np.float32) if t > 0 else tool_home[k_skill]
        rgb, depth = _render(params, tool_xy, tools, image_size)
        rgbs.append(rgb)
        depths.append(depth)
        states.append(_tool_states(tool_xy, np.zeros(len(tools), np.float32)))
        emds.append(_distance(params, goal))
        if t == T:
            break
        a_full = np.zeros(A, np.float32)
        a_full[lo:hi] = _controller(params, goal, skill, hi - lo, rng)
        acts.append(a_full)
        params = _apply(params, a_full[lo:hi], skill)
    mask = np.zeros(A, np.float32)
    mask[lo:hi] = 1.0
    goal_rgb, goal_depth = _render(goal, tool_home, tools, image_size)
    reset_rgb, reset_depth, reset_states = [], [], []
    for r in range(reset_frames):
        w = (r + 1) / reset_frames
        tool_xy[k_skill] = (1 - w) * tool_xy[k_skill] + w * tool_home[k_skill]
        rr, rd = _render(params, tool_xy, tools, image_size)
        reset_rgb.append(rr)
        reset_depth.append(rd)
        reset_states.append(_tool_states(tool_xy, np.zeros(len(tools), np.float32)))
    emd = np.asarray(emds, np.float32)
    K = len(tools)
    meta = TrajectoryMeta(
        task="Synthetic", skill=skill, skill_tools=(skill,), action_tools=tools, action_slices=slices,
        tool_names=tools, split=split, config_index=config_index, seed=seed,
        generator_version=SYNTHETIC_GENERATOR_VERSION, sim_profile="synthetic", config_hash="synthetic",
        optimizer_loss=float(emd[1:].sum()), normalized_improvement=float((emd[0] - emd[-1]) / max(emd[0], 1e-6)),
        wall_time_s=0.0)
    H = image_size
    return Trajectory(
        rgb=np.stack(rgbs), depth=np.stack(depths), actions=np.stack(acts).reshape(T, A), action_mask=mask,
        tool_states=np.stack(states), rewards=-emd[1:].copy(), emd=emd, goal_rgb=goal_rgb, goal_depth=goal_depth,
        reset_rgb=np.stack(reset_rgb) if reset_rgb else np.zeros((0, H, H, 3), np.uint8),
        reset_depth=np.stack(reset_depth) if reset_depth else np.zeros((0, H, H), np.float32),
        reset_tool_states=np.stack(reset_states) if reset_states else np.zeros((0, K, TOOL_STATE_DIM), np.float32),
        meta=meta, particles=np.stack(parts) if particles else None,
        goal_particles=blob_particles(goal) if particles else None)


def make_synthetic_dataset(directory: str | os.PathLike, n_traj: int, T: int = 50,
                           tools: Sequence[str] = ("rolling_pin", "spatula"), seed: int = 0,
                           image_size: int = 64, compress: bool = False, particles: bool = False) -> Manifest:
    """Write a synthetic dataset: ``n_traj`` configurations, each demonstrated with every tool.

    Args:
        directory: output dataset directory (created); holds ``n_traj * len(tools)`` files and a
            manifest, exactly as the real generator writes them.
        n_traj: number of configurations.
        T: action steps per demo.
        tools: actuated tools in action-vector order (keys of :data:`SYNTHETIC_TOOL_DIMS`).
        seed: dataset seed (same seed, same bytes).
        image_size: image side H = W.
        compress: write compressed ``.npz`` files.
        particles: store per-frame and goal particles (for the relabelled reward bank).

    Returns:
        The dataset's manifest.
    """
    if n_traj < 1 or T < 1:
        raise ValueError(f"n_traj and T must be >= 1, got {n_traj}, {T}")
    d = Path(directory)
    m = Manifest.open(d, task="Synthetic", generator_version=SYNTHETIC_GENERATOR_VERSION,
                      sim_profile="synthetic", config_hash="synthetic")
    for i in range(n_traj):
        for tool in tools:
            traj = make_synthetic_trajectory(tools, tool, i, T, seed, image_size, particles=particles)
            name = trajectory_filename(traj.meta.split, i, tool)
            sha = write_trajectory(d / name, traj, compress=compress)
            m.add(name, sha, (d / name).stat().st_size, traj.meta, traj.horizon)
    m.save(d)
    return m
