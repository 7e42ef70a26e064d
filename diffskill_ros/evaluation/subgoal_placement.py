"""Where a plan's decoded subgoal puts the dough, against the goal and where the skill put it.

``python -m diffskill_ros.evaluation.subgoal_placement RUN_JSON [--skill-index I] [--axis x]
[--models DIR] [--json]``: for each episode of an ``evaluate`` run of a planning method, the
plan's subgoal of skill I is decoded again (the run's models, its stored ``plan.latents``), the
goal images are rendered again, and the dough's position along one world axis is read off both
depth images (:func:`visible_dough_centroid`): the camera's dough-coloured points above the work
surface.
Printed: three least-squares slopes and correlations,

* subgoal on goal (both from images): does the planner's subgoal say where the goal wants the
  dough? (1 = it follows the goal; 0 = one place whatever the goal);
* placed on subgoal: does the skill's policy put the dough where its subgoal image says? (the
  episode's ``centroid_after_skill``, the particles' centroid);
* placed on goal (as ``evaluation.placement``).

``--vae MODELS [MODELS ...] --task T [--configs N]`` measures the VAE alone: each of the first N
configurations' goal images encoded and decoded again, G(E(goal)), against the goal itself. A
subgoal can say no more about where the dough goes than its VAE keeps: LiftSpread's bundled VAE
(8-d, KL weight 1) decodes every goal near one x (slope 0.10, docs/RESULTS.md session 43). The
table's last column (:func:`latent_readout`) says whether the encoder or the decoder lost it: a
linear map reads the same goals' x off E(goal) within 8 mm (correlation 0.97; session 44), so the
bundle's decoder does; ``train.decoder`` retrains it alone (slope 0.56).

Reading a position off a depth image needs only the camera, so the same measure works on a real
robot's images. It sees the dough's upper, camera-facing surface only: on LiftSpread's 40 test
goals its x against the particles' centroid has slope 0.98 and correlation 1.00 (the
``image_on_particles`` column); its z is ~3.5 cm off, the side the camera sees. Subgoal and goal are both
read off images, so they are compared with each other.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from diffskill_ros.evaluation.placement import AXES, slope_and_corr

#: metres above the surface a point must be to count as dough (the renderer's depth is exact; the
#: decoded images' depth is blurred over about one pixel, ~1 cm at the board).
SURFACE_MARGIN = 0.005


def work_surface(task) -> tuple[float, np.ndarray, np.ndarray]:
    """The surface the dough rests on: the top of the task's static box (the cutting board) or,
    without one, the floor over the whole workspace.

    Returns:
        (height y in m, footprint lower corner (x, z), upper corner (x, z)) in the simulator frame.
    """
    boards = [t for t in task.tools if t.motion == "static" and t.shape == "box"]
    if not boards:
        return float(task.physics.floor_height), np.array([-np.inf, -np.inf]), np.array([np.inf, np.inf])
    top = max(boards, key=lambda t: t.init_pos[1] + t.size[1])
    c, h = np.asarray(top.init_pos, float), np.asarray(top.size, float)
    return float(c[1] + h[1]), c[[0, 2]] - h[[0, 2]], c[[0, 2]] + h[[0, 2]]


def dough_colored(rgb: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels of the dough's hue (light orange: green 55-95% of red, blue under 70%).

    Shading scales all three channels alike, so ratios survive it; the tools' colours (red pin,
    blue spatula, green gripper, cyan knife) all fail the test. The board's brown passes it, which
    is why :func:`visible_dough_centroid` also asks for points above the board.
    """
    c = np.asarray(rgb, np.float64)
    r = np.maximum(c[..., 0], 1.0)
    g, b = c[..., 1] / r, c[..., 2] / r
    return (c[..., 0] > 40) & (g > 0.55) & (g < 0.95) & (b < 0.7)


def visible_dough_centroid(camera, rgb: np.ndarray, depth: np.ndarray, surface: tuple[float, np.ndarray, np.ndarray],
                           margin: float = SURFACE_MARGIN) -> tuple[np.ndarray, int]:
    """Centroid of the camera's dough-coloured points that lie above the work surface, inside its
    footprint (the tools, e.g. the rolling pin resting above the board, are other colours).

    Args:
        camera: the observation camera (``render.Camera``).
        rgb: (H, W, 3) uint8 image.
        depth: (H, W) metric depth, m (NaN: no return).
        surface: :func:`work_surface`'s (height, footprint low, footprint high).
        margin: metres above the surface a point must be.

    Returns:
        ((3,) centroid in m, NaN when no point qualifies; the number of points).
    """
    height, lo, hi = surface
    pts = camera.backproject(depth).reshape(-1, 3)
    xz = pts[:, [0, 2]]
    keep = np.isfinite(pts).all(1) & (pts[:, 1] > height + margin) & (xz >= lo).all(1) & (xz <= hi).all(1) \
        & dough_colored(rgb).reshape(-1)
    if not keep.any():
        return np.full(3, np.nan), 0
    return pts[keep].mean(0), int(keep.sum())


class _PositionReader:
    """One task's simulator, camera and work surface and one run's VAE: the dough's position along
    an axis in a configuration's goal image and in decoded latents (both via
    :func:`visible_dough_centroid`; NaN where no dough shows)."""

    def __init__(self, task_name: str, models_dir: str | Path, profile: str, axis: str) -> None:
        from diffskill_ros.models import load_skill_models
        from diffskill_ros.sim.env import DoughEnv
        from diffskill_ros.tasks import load_task

        if axis not in AXES:
            raise ValueError(f"axis must be one of {sorted(AXES)}, not {axis!r}")
        self.k, self.task, self.profile = AXES[axis], load_task(task_name), profile
        self.models = load_skill_models(models_dir, parts=("vae",))
        self.env, self.surface = DoughEnv(self.task, profile), work_surface(self.task)

    def _position(self, rgb: np.ndarray, depth: np.ndarray) -> float:
        return float(visible_dough_centroid(self.env.camera, rgb, depth, self.surface)[0][self.k])

    def goal(self, split: str, index: int, seed: int) -> tuple[float, tuple[np.ndarray, np.ndarray]]:
        """(position in the goal image, m; the goal images (rgb, depth)) of one configuration."""
        from diffskill_ros.tasks.generators import make_configuration

        self.env.reset(make_configuration(self.task, split, index, seed, profile=self.profile))
        rgb, depth = self.env.goal_images()
        return self._position(rgb, depth), (rgb, depth)

    def decoded(self, latent) -> float:
        """Position in the decoding of one latent (D,), m."""
        from diffskill_ros.planning.search import subgoal_images

        rgb, depth = subgoal_images(self.models, latent.reshape(1, -1))
        return self._position(rgb[0], depth[0])

    def encoded(self, images: tuple[np.ndarray, np.ndarray]):
        """E(images): the VAE's latent mean (D,) of an (rgb, depth) pair."""
        return self.models.encode(self.models.observation(*images)[None])[0]


def _finite_rows(rows: list[tuple], what: str) -> np.ndarray:
    """The rows' values after their first column, where all are finite: (n, columns) float64."""
    a = np.array([r[1:] for r in rows], dtype=np.float64)
    ok = np.isfinite(a).all(1)
    if not ok.any():
        raise ValueError(f"{what}: no image shows dough above the work surface")
    return a[ok]


def subgoal_placement(run_json: str | Path, skill_index: int = 0, axis: str = "x",
                      models_dir: str | Path | None = None) -> dict:
    """Subgoal, goal and placement positions of an evaluate run's episodes (see the module doc).

    Args:
        run_json: ``<out>/<task>_<method>.json`` of a planning method (rows with ``plan.latents``).
        skill_index: which skill of the plan (0 = the first).
        axis: world axis 'x', 'y' or 'z'.
        models_dir: the models that made the plans (default: the run's own, ``meta.models``).

    Returns:
        dict with n, the three (slope, corr) pairs ``subgoal_on_goal``, ``placed_on_subgoal``,
        ``placed_on_goal``, the means, and per-episode rows (index, goal image, subgoal image,
        placed, goal particles), m.

    Raises:
        ValueError: unreadable JSON, unknown axis, or no episode with a plan and centroids.
    """
    if axis not in AXES:
        raise ValueError(f"axis must be one of {sorted(AXES)}, not {axis!r}")
    k = AXES[axis]
    try:
        doc = json.loads(Path(run_json).read_text())
        cfg, episodes = doc["meta"]["config"], doc["episodes"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{run_json}: not an evaluate run ({e})") from e
    episodes = [ep for ep in episodes if (ep.get("plan") or {}).get("latents")
                and skill_index < len(ep["plan"]["latents"]) and ep.get("centroid_after_skill")
                and skill_index < len(ep["centroid_after_skill"]) and ep.get("goal_centroid")]
    if not episodes:
        raise ValueError(f"{run_json}: no episode with plan latents and centroids for skill {skill_index}")

    import torch

    reader = _PositionReader(cfg["task"], models_dir or doc["meta"]["models"], cfg["profile"], axis)
    rows = []
    for ep in episodes:
        goal_x, _ = reader.goal(cfg["split"], int(ep["index"]), cfg["seed"])
        sub_x = reader.decoded(torch.tensor(ep["plan"]["latents"][skill_index], dtype=torch.float32))
        rows.append((int(ep["index"]), goal_x, sub_x, float(ep["centroid_after_skill"][skill_index][k]),
                     float(ep["goal_centroid"][k])))
    kept = _finite_rows(rows, str(run_json))
    goal_img, sub_img, placed, goal_p = kept.T
    return {"run": str(run_json), "skill_index": skill_index, "axis": axis, "n": len(kept),
            "n_without_dough": len(rows) - len(kept),
            "goal_image_mean": float(goal_img.mean()), "subgoal_image_mean": float(sub_img.mean()),
            "placed_mean": float(placed.mean()), "goal_mean": float(goal_p.mean()),
            "subgoal_on_goal": slope_and_corr(goal_img, sub_img),
            "placed_on_subgoal": slope_and_corr(sub_img, placed),
            "placed_on_goal": slope_and_corr(goal_p, placed),
            "image_on_particles": slope_and_corr(goal_p, goal_img), "rows": rows}


def reconstruction_placement(models_dir: str | Path, task_name: str, configs: int = 20, split: str = "test",
                             axis: str = "x", seed: int = 0, profile: str = "cpu") -> dict:
    """How well a VAE keeps the dough's position: G(E(goal)) against the goal, both from images.

    Args:
        models_dir: run directory or bundle (its VAE).
        task_name: the task whose configurations' goals are encoded.
        configs: the first this many configurations of ``split``.
        axis: world axis 'x', 'y' or 'z'.
        seed, profile: the configurations' generator seed and simulator profile.

    Returns:
        dict with n, ``recon_on_goal`` (slope, corr), the means and per-configuration rows
        (index, goal image, reconstruction), m.

    Raises:
        ValueError: unknown axis, or no reconstruction shows dough above the work surface.
    """
    reader = _PositionReader(task_name, models_dir, profile, axis)
    rows, latents = [], []
    for i in range(configs):
        goal_x, images = reader.goal(split, i, seed)
        z = reader.encoded(images)
        latents.append(np.asarray(z, np.float64))
        rows.append((i, goal_x, reader.decoded(z)))
    goal, rec = _finite_rows(rows, str(models_dir)).T
    readout = latent_readout(np.array(latents), np.array([r[1] for r in rows], np.float64))
    return {"models": str(models_dir), "task": task_name, "axis": axis, "n": len(goal),
            "goal_image_mean": float(goal.mean()), "recon_mean": float(rec.mean()),
            "median_abs_diff": float(np.median(np.abs(rec - goal))), "recon_on_goal": slope_and_corr(goal, rec),
            "latent_readout": readout, "rows": rows}


def latent_readout(latents: np.ndarray, positions: np.ndarray, ridge: float = 1e-3) -> dict[str, float]:
    """How well the position can be read off the latents by a linear map (leave-one-out).

    Separates the encoder from the decoder: a latent that keeps the position, decoded to an image
    that does not show it, is the decoder's loss (LiftSpread's bundled VAE: read-out within 8 mm,
    correlation 0.97, where G(E(goal)) has slope 0.10; docs/RESULTS.md, session 44).

    Args:
        latents: (n, D) latent means.
        positions: (n,) the positions they should say, m (NaN rows are left out).
        ridge: L2 weight of the least-squares fit (for n near D).

    Returns:
        {'rmse': m, 'corr': of the held-out predictions with the positions, 'std': of the positions};
        NaNs when fewer than D + 2 rows are finite.
    """
    ok = np.isfinite(positions) & np.isfinite(latents).all(1)
    z, y = latents[ok], positions[ok]
    n, d = z.shape
    if n < d + 2:
        return {"rmse": float("nan"), "corr": float("nan"), "std": float(np.std(y)) if n else float("nan")}
    a = np.c_[z, np.ones(n)]
    pred = np.empty(n)
    for i in range(n):
        m = np.arange(n) != i
        w = np.linalg.solve(a[m].T @ a[m] + ridge * np.eye(d + 1), a[m].T @ y[m])
        pred[i] = a[i] @ w
    corr = float(np.corrcoef(pred, y)[0, 1]) if np.std(y) > 0 and np.std(pred) > 0 else float("nan")
    return {"rmse": float(np.sqrt(np.mean((pred - y) ** 2))), "corr": corr, "std": float(np.std(y))}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m diffskill_ros.evaluation.subgoal_placement",
                                description="Does a plan's decoded subgoal say where the goal wants the dough, and "
                                            "does the skill put it there? Slopes and correlations of positions read "
                                            "off the subgoal and goal depth images, and of the dough's centroid "
                                            "after the skill, over an evaluate run's episodes.")
    p.add_argument("runs", nargs="*", help="evaluate JSONs of a planning method (<out>/<task>_<method>.json)")
    p.add_argument("--vae", nargs="+", default=None, metavar="MODELS",
                   help="instead: how well these models' VAEs keep the dough's position, G(E(goal)) against the "
                        "goal over --configs configurations of --task")
    p.add_argument("--task", default="LiftSpread", help="--vae: the task (default LiftSpread)")
    p.add_argument("--configs", type=int, default=20, help="--vae: configurations (default 20)")
    p.add_argument("--split", default="test", help="--vae: configuration split (default test)")
    p.add_argument("--skill-index", type=int, default=0, help="which skill of the plan (0 = the first; default 0)")
    p.add_argument("--axis", choices=sorted(AXES), default="x", help="world axis (default x)")
    p.add_argument("--models", default=None, help="the models that made the plans (default: each run's own)")
    p.add_argument("--json", action="store_true", help="one JSON line per run, no table")
    args = p.parse_args(argv)
    if bool(args.runs) == bool(args.vae):
        p.error("give evaluate JSONs or --vae MODELS, not both or neither")
    try:
        if args.vae:
            stats = [reconstruction_placement(m, args.task, args.configs, args.split, args.axis) for m in args.vae]
        else:
            stats = [subgoal_placement(r, args.skill_index, args.axis, args.models) for r in args.runs]
    except (ValueError, FileNotFoundError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        for s in stats:
            print(json.dumps({k: v for k, v in s.items() if k != "rows"}))
        return 0
    if args.vae:
        print(f"dough {args.axis} (m) of {args.task}'s goals ({args.split}) and their VAE reconstructions")
        print("| models | n | goal mean | reconstruction mean | median abs diff | slope / corr | "
              "latent read-out rmse / corr |")
        print("|---|---|---|---|---|---|---|")
        for s in stats:
            lr = s["latent_readout"]
            print(f"| {s['models']} | {s['n']} | {s['goal_image_mean']:.3f} | {s['recon_mean']:.3f} | "
                  f"{s['median_abs_diff']:.3f} | {s['recon_on_goal'][0]:.2f} / {s['recon_on_goal'][1]:.2f} | "
                  f"{lr['rmse']:.3f} / {lr['corr']:.2f} |")
        return 0
    print(f"dough {args.axis} (m) of skill {args.skill_index}: slope / correlation")
    print("| run | n | subgoal on goal (images) | placed on subgoal | placed on goal | goal image on particles |")
    print("|---|---|---|---|---|---|")
    for s in stats:
        cells = " | ".join(f"{s[key][0]:.2f} / {s[key][1]:.2f}" for key in
                           ("subgoal_on_goal", "placed_on_subgoal", "placed_on_goal", "image_on_particles"))
        print(f"| {s['run']} | {s['n']} | {cells} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
