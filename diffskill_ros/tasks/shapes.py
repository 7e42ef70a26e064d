"""Seeded particle sampling of dough shapes, and rigid transforms of particle sets (numpy only).

Every sampler takes an explicit ``rng: np.random.Generator`` (never the global ``np.random``), so a
shape is a pure function of its arguments and the generator's state.

Particle counts: pass ``n`` (explicit) or ``density`` (particles per m^3, e.g.
``resolve(profile, physics).particle_density``); the count is then ``round(volume * density)``
(at least 1). The original computed ``int(volume / 0.001 * 30000)``, i.e. density 3e7 m^-3.

Sampling methods:
  - ``'jittered'`` (default, ours): a stratified lattice with spacing ``(V / n)^(1/3)`` slightly
    refined, one uniformly jittered point per lattice cell, points outside the shape rejected, then
    exactly ``n`` kept at random. Gives an even particles-per-cell count at the low densities of
    the cpu profile (about 6 per cell), without the holes and clumps of i.i.d. sampling.
  - ``'uniform'`` (the original's): i.i.d. uniform rejection sampling in the shape.
  - ``'mirrored'``: 'jittered' in the half of the shape below its bounding box's middle z-plane,
    and that half mirrored across the plane (antithetic sampling), so the particles' mass is
    exactly symmetric in z. For shapes symmetric about that plane (spheres, boxes, domes). At
    the cpu profile's few hundred particles a jittered sphere's mass is off-centre enough that
    it rolls sideways when carried and dropped: LiftSpread's sphere ended 1.2 cm (mean, up to
    4 cm) off the goal in z, which neither the spatula nor the pin can move it along, and that
    offset explained most of the episodes below the success threshold (docs/RESULTS.md,
    session 46). The original's 35-45x denser (i.i.d.) sampling has ~6x less of that asymmetry.

All samplers return float64 arrays (N, 3) in the simulator frame (metres, y up), in random order
(so the first k particles are a uniform random subset, as the original's "first 1000 particles"
observation assumes).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

#: The original's sampling density, particles per m^3 (30000 per 0.001 m^3).
ORIGINAL_DENSITY = 3e7

InsideFn = Callable[[np.ndarray], np.ndarray]


# ----------------------------------------------------------------------------- volumes and counts

def sphere_volume(radius: float) -> float:
    """Volume of a sphere of ``radius`` metres, m^3."""
    return 4.0 / 3.0 * math.pi * radius**3


def box_volume(size) -> float:
    """Volume of a box with full extents ``size`` (3,) metres, m^3."""
    s = np.asarray(size, np.float64)
    return float(np.prod(s))


def dome_volume(radius: float, height: float) -> float:
    """Volume of a half ellipsoid (dome) with horizontal semi-axis ``radius`` and ``height``, m^3."""
    return 2.0 / 3.0 * math.pi * radius**2 * height


def particle_count(volume: float, n: int | None = None, density: float | None = None) -> int:
    """Number of particles for a shape of ``volume`` m^3.

    Args:
        volume: shape volume, m^3.
        n: explicit count; wins over ``density``.
        density: particles per m^3.

    Returns:
        ``n`` if given, else ``max(1, round(volume * density))``.
    """
    if n is not None:
        if int(n) < 1:
            raise ValueError(f"particle count must be >= 1, got {n}")
        return int(n)
    if density is None or density <= 0:
        raise ValueError("give an explicit particle count n or a positive density")
    return max(1, int(round(volume * density)))


# ----------------------------------------------------------------------------- generic sampler

def sample_inside(rng: np.random.Generator, inside: InsideFn, lo, hi, volume: float, n: int,
                  method: str = "jittered") -> np.ndarray:
    """Sample exactly ``n`` points inside an implicit shape.

    Args:
        rng: the random generator.
        inside: vectorised predicate, points (K, 3) -> bool (K,), True strictly inside the shape.
        lo, hi: axis-aligned bounding box of the shape (3,), metres.
        volume: the shape's volume, m^3 (sets the lattice spacing of 'jittered').
        n: number of points (>= 1).
        method: 'jittered', 'uniform' or 'mirrored' (see module docstring; 'mirrored' assumes the
            shape is symmetric about its bounding box's middle z-plane).

    Returns:
        (n, 3) float64 points in random order.
    """
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if method == "uniform":
        return _rejection(rng, inside, lo, hi, n)
    if method == "mirrored":
        return _mirrored(rng, inside, lo, hi, volume, n)
    if method != "jittered":
        raise ValueError(f"unknown sampling method {method!r}; use 'jittered', 'uniform' or 'mirrored'")
    # Spacing refined by 0.95 so the lattice yields ~17% more candidates than needed; the surplus
    # is dropped at random, and a shortfall (very small shapes) is filled by rejection sampling.
    spacing = (volume / n) ** (1.0 / 3.0) * 0.95
    counts = np.maximum(1, np.ceil((hi - lo) / spacing - 1e-9).astype(np.int64))
    if int(np.prod(counts)) > 50 * n + 10000:
        raise ValueError(f"shape volume {volume} is far smaller than its bounding box; sample uniformly")
    idx = np.stack(np.meshgrid(*[np.arange(c) for c in counts], indexing="ij"), -1).reshape(-1, 3)
    pts = lo + (idx + rng.random(idx.shape)) * spacing
    pts = pts[inside(pts)]
    if len(pts) >= n:
        pts = pts[rng.choice(len(pts), size=n, replace=False)]
    else:
        pts = np.concatenate([pts, _rejection(rng, inside, lo, hi, n - len(pts))])
        pts = pts[rng.permutation(n)]
    return pts


def _mirrored(rng: np.random.Generator, inside: InsideFn, lo: np.ndarray, hi: np.ndarray, volume: float,
              n: int) -> np.ndarray:
    """'jittered' in the half below the middle z-plane, mirrored across it; an odd ``n`` adds one
    point on the plane (a jittered one moved onto it), which keeps the symmetry."""
    mid = 0.5 * (lo[2] + hi[2])
    half_hi = np.array([hi[0], hi[1], mid])

    def in_half(p: np.ndarray) -> np.ndarray:
        return inside(p) & (p[:, 2] < mid)

    half = np.zeros((0, 3)) if n < 2 else sample_inside(rng, in_half, lo, half_hi, 0.5 * volume, n // 2, "jittered")
    mirror = half.copy()
    mirror[:, 2] = 2.0 * mid - mirror[:, 2]
    parts = [half, mirror]
    if n % 2:
        on_plane = sample_inside(rng, in_half, lo, half_hi, 0.5 * volume, 1, "jittered")
        on_plane[:, 2] = mid
        parts.append(on_plane)
    pts = np.concatenate(parts)
    return pts[rng.permutation(len(pts))]


def _rejection(rng: np.random.Generator, inside: InsideFn, lo: np.ndarray, hi: np.ndarray, n: int) -> np.ndarray:
    out: list[np.ndarray] = []
    got = 0
    for _ in range(10000):
        cand = lo + rng.random((max(64, 2 * (n - got)), 3)) * (hi - lo)
        cand = cand[inside(cand)]
        out.append(cand)
        got += len(cand)
        if got >= n:
            return np.concatenate(out)[:n]
    raise RuntimeError("rejection sampling failed: the shape is (nearly) empty")


# ----------------------------------------------------------------------------- shapes

def sample_sphere(rng: np.random.Generator, center, radius: float, n: int | None = None,
                  density: float | None = None, method: str = "jittered") -> np.ndarray:
    """Particles filling a sphere.

    Args:
        rng: the random generator.
        center: sphere centre (3,), metres.
        radius: radius, metres.
        n, density: explicit count or particles per m^3 (see :func:`particle_count`).
        method: 'jittered', 'uniform' or 'mirrored'.

    Returns:
        (n, 3) float64.
    """
    c = np.asarray(center, np.float64)
    vol = sphere_volume(radius)
    count = particle_count(vol, n, density)
    return sample_inside(rng, lambda p: np.sum((p - c) ** 2, -1) < radius**2, c - radius, c + radius,
                         vol, count, method)


def sample_box(rng: np.random.Generator, center, size, n: int | None = None, density: float | None = None,
               method: str = "jittered") -> np.ndarray:
    """Particles filling an axis-aligned box.

    Args:
        rng: the random generator.
        center: box centre (3,), metres.
        size: FULL extents (3,), metres (the original's ``width``, not half-extents).
        n, density: explicit count or particles per m^3.
        method: 'jittered', 'uniform' or 'mirrored'.

    Returns:
        (n, 3) float64.
    """
    c = np.asarray(center, np.float64)
    h = 0.5 * np.asarray(size, np.float64)
    vol = box_volume(size)
    count = particle_count(vol, n, density)
    return sample_inside(rng, lambda p: np.all(np.abs(p - c) < h, -1), c - h, c + h, vol, count, method)


def sample_dome(rng: np.random.Generator, base_center, radius: float, height: float, n: int | None = None,
                density: float | None = None, method: str = "jittered") -> np.ndarray:
    """Particles filling a dome: the upper half of an ellipsoid standing on the plane y = base_y.

    Args:
        rng: the random generator.
        base_center: centre of the flat base (3,), metres.
        radius: horizontal semi-axis (x and z), metres.
        height: vertical semi-axis, metres.
        n, density: explicit count or particles per m^3.
        method: 'jittered', 'uniform' or 'mirrored'.

    Returns:
        (n, 3) float64, all with y > base_y.
    """
    c = np.asarray(base_center, np.float64)
    vol = dome_volume(radius, height)
    count = particle_count(vol, n, density)
    scale = np.array([radius, height, radius])

    def inside(p: np.ndarray) -> np.ndarray:
        return (np.sum(((p - c) / scale) ** 2, -1) < 1.0) & (p[:, 1] > c[1])

    lo = c - np.array([radius, 0.0, radius])
    hi = c + scale
    return sample_inside(rng, inside, lo, hi, vol, count, method)


def sample_scatter(rng: np.random.Generator, seed_lo, seed_hi, n_seeds: int = 40, copies_per_seed: int = 50,
                   sigma: float = 0.004, y_noise_scale: float = 0.2, y_min: float | None = None) -> np.ndarray:
    """The GatherMove 'scatter': clumps of Gaussian-jittered copies around uniform seed points.

    Seeds are uniform in the box [seed_lo, seed_hi]; each seed gets ``copies_per_seed`` copies with
    offsets ~ N(0, sigma^2) in x and z and N(0, (y_noise_scale * sigma)^2) in y. The original then
    lifted the scatter by +0.1 m and let it fall for 10 steps; we sample it already near the floor
    (the caller picks seed_lo/hi) and clamp y to ``y_min`` instead of simulating the drop.

    Args:
        rng: the random generator.
        seed_lo, seed_hi: box of the seed points (3,), metres.
        n_seeds: number of clumps (original 40).
        copies_per_seed: particles per clump (original 50, so 2000 particles).
        sigma: clump standard deviation, metres (original 0.004).
        y_noise_scale: factor on sigma for the y offsets (original 0.2).
        y_min: if given, particles are clamped to y >= y_min (metres).

    Returns:
        (n_seeds * copies_per_seed, 3) float64, in random order.
    """
    lo = np.asarray(seed_lo, np.float64)
    hi = np.asarray(seed_hi, np.float64)
    seeds = lo + rng.random((n_seeds, 3)) * (hi - lo)
    noise = rng.normal(0.0, sigma, (n_seeds, copies_per_seed, 3)) * np.array([1.0, y_noise_scale, 1.0])
    pts = (seeds[:, None, :] + noise).reshape(-1, 3)
    if y_min is not None:
        pts[:, 1] = np.maximum(pts[:, 1], y_min)
    return pts[rng.permutation(len(pts))]


# ----------------------------------------------------------------------------- rigid transforms

def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion (w, x, y, z) (normalised here)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rigid_transform(points: np.ndarray, rotation=None, translation=None, about=None) -> np.ndarray:
    """Apply ``x' = R (x - about) + about + t`` to a particle set.

    Args:
        points: (N, 3) positions, metres.
        rotation: None, a (3, 3) rotation matrix, or a (4,) quaternion (w, x, y, z).
        translation: (3,) metres, or None.
        about: rotation centre (3,), metres; default the points' centroid.

    Returns:
        (N, 3) float64, a new array.
    """
    x = np.asarray(points, np.float64)
    out = x.copy()
    if rotation is not None:
        r = np.asarray(rotation, np.float64)
        r = quat_to_matrix(r) if r.shape == (4,) else r
        if r.shape != (3, 3):
            raise ValueError(f"rotation must be (3, 3) or a quaternion (4,), got shape {r.shape}")
        c = x.mean(0) if about is None else np.asarray(about, np.float64)
        out = (x - c) @ r.T + c
    if translation is not None:
        out = out + np.asarray(translation, np.float64)
    return out


def move_centroid_to(points: np.ndarray, target, axes=(0, 1, 2)) -> np.ndarray:
    """Translate a particle set so its centroid's ``axes`` coordinates equal ``target``'s.

    Args:
        points: (N, 3) positions, metres.
        target: (3,) target centroid, metres; only the listed axes are used.
        axes: which coordinates to move (e.g. (0, 2) keeps the mean height, as the original's
            CutRearrange ``move_cluster``).

    Returns:
        (N, 3) float64.
    """
    x = np.asarray(points, np.float64)
    t = np.zeros(3)
    mean = x.mean(0)
    for a in axes:
        t[a] = float(np.asarray(target, np.float64)[a]) - mean[a]
    return x + t
