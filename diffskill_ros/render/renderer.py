"""CPU Taichi renderer: RGB + metric depth of dough particles, tool SDFs and the table.

Scene model (simulator frame, y up, metres):

- **Table**: the horizontal plane y = ``floor_height``, limited by default to the square
  x, z in [-0.5, 1.5] (``table_bounds``; ``None`` = infinite). Rays that miss everything see
  the background: RGB ``background`` and depth NaN.
- **Dough**: every particle is a sphere of radius ``particle_radius`` (default 0.012 m, about
  0.6 dx of the cpu profile), splatted into a z-buffer with an exact per-pixel ray-sphere
  intersection and shaded with the sphere normal. A sphere smaller than a pixel is inflated so
  it still covers the pixel it projects into (no see-through holes at low resolution).
- **Colliders**: the same SDFs as the physics (:func:`diffskill_ros.sim.sdf.sd_world`), sphere
  traced inside each collider's bounding sphere; normals from :func:`~diffskill_ros.sim.sdf.normal_world`.
- Shading: Lambert with ambient, one directional light (:data:`LIGHT_DIR`).

Depth is the optical-frame z of the nearest surface, metres (REP 118), NaN where nothing is hit
or the hit lies outside [near, far]. Surfaces nearer than ``near`` are clipped away.

One frame is a single Taichi kernel launch: inputs and outputs are passed as ndarrays (numpy
or Taichi), so one compiled kernel serves every Renderer instance and every resolution (Taichi
fields would be compile-time constants and force a recompile per instance).
"""

# No `from __future__ import annotations`: Taichi reads kernel annotations as live objects.

import math
import time
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import taichi as ti

from diffskill_ros.config import CameraConfig
from diffskill_ros.render.camera import Camera
from diffskill_ros.sim import sdf
from diffskill_ros.sim.backend import init_taichi, real_dtype

#: Albedo (linear RGB in [0, 1]) by collider name prefix; the longest matching prefix wins.
#: Hues are far apart so a classifier (or a person) can tell every object apart at 64x64.
PALETTE: dict[str, tuple[float, float, float]] = {
    "dough": (0.96, 0.74, 0.42),        # light orange
    "spatula": (0.18, 0.42, 0.95),      # blue
    "rolling_pin": (0.88, 0.16, 0.14),  # red
    "gripper": (0.16, 0.78, 0.26),      # green
    "knife": (0.62, 0.92, 0.98),        # pale cyan
    "board": (0.42, 0.25, 0.12),        # dark brown
    "table": (0.55, 0.55, 0.58),        # grey
    "default": (0.72, 0.30, 0.82),      # purple: any collider whose name matches nothing
}
#: RGB of rays that hit nothing (depth NaN there).
BACKGROUND = (0.0, 0.0, 0.0)
#: Towards the light, simulator frame (normalised at use). The original's (0, 1, 1) lights a
#: box's top and front faces identically; tilting it sideways keeps every face distinct.
LIGHT_DIR = (-0.3, 1.0, 0.5)
AMBIENT = 0.3

# Layout of the per-collider rows and of the parameter vector handed to the kernel.
_COL_W = 16  # kind, size(4), pos(3), quat(4), bounding radius, rgb(3)
_P_FX, _P_FY, _P_CX, _P_CY, _P_NEAR, _P_FAR = 0, 1, 2, 3, 4, 5
_P_EYE, _P_R = 6, 9  # eye (3); R_sim_cam row-major (9)
_P_FLOOR, _P_TINF, _P_TB = 18, 19, 20  # floor y; 1 = infinite table; xmin, xmax, zmin, zmax
_P_RAD, _P_MINPX, _P_AMB, _P_LIGHT = 24, 25, 26, 27
_P_BG, _P_TABLE, _P_DOUGH = 30, 33, 36
_P_LEN = 39
_MARCH_STEPS = 64
_HIT_EPS = 5e-5  # metres: sphere-tracing hit threshold (depth error well under 1e-3 relative)


@dataclass(frozen=True)
class ColliderView:
    """What the renderer needs of one posed SDF collider (a tool, a gripper finger, the board).

    Args:
        name: collider name; its prefix picks the colour (see :data:`PALETTE`), e.g. 'spatula',
            'gripper_a'.
        kind: :data:`diffskill_ros.sim.sdf.BOX`, ``CAPSULE`` or ``KNIFE``.
        size: 4 floats in the collider's local frame, metres (radians for the knife's edge
            half-angle); see :mod:`diffskill_ros.sim.sdf`.
        pos: position in the simulator frame, metres (3).
        quat: orientation (w, x, y, z), unit norm (normalised here if within 1e-3 of unit).
    """

    name: str
    kind: int
    size: tuple[float, float, float, float]
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        # Coerce array-likes to tuples of floats so the view stays hashable and immutable.
        if self.kind not in (sdf.BOX, sdf.CAPSULE, sdf.KNIFE):
            raise ValueError(f"collider {self.name!r}: unknown kind {self.kind!r}")
        for field_name, n in (("size", 4), ("pos", 3), ("quat", 4)):
            v = np.asarray(getattr(self, field_name), dtype=np.float64).reshape(-1)
            if v.shape != (n,) or not np.isfinite(v).all():
                raise ValueError(f"collider {self.name!r}: {field_name} must be {n} finite floats, got {v}")
            if field_name == "quat":
                norm = float(np.linalg.norm(v))
                if abs(norm - 1.0) > 1e-3:
                    raise ValueError(f"collider {self.name!r}: quat {v} is not unit (norm {norm:.4g})")
                v = v / norm
            if field_name == "size" and (v[:3] < 0).any():
                raise ValueError(f"collider {self.name!r}: negative size {v}")
            object.__setattr__(self, field_name, tuple(float(x) for x in v))
        object.__setattr__(self, "kind", int(self.kind))

    @property
    def bounding_radius(self) -> float:
        """Radius of a sphere about ``pos`` that contains the collider, metres."""
        s = self.size
        if self.kind == sdf.CAPSULE:
            return s[0] + s[1]
        return math.sqrt(s[0] ** 2 + s[1] ** 2 + s[2] ** 2)


def color_for(name: str, palette: Mapping[str, Sequence[float]] = PALETTE) -> tuple[float, float, float]:
    """Albedo of an object by the longest palette key that prefixes ``name`` (else 'default')."""
    best = None
    for key in palette:
        if name.startswith(key) and (best is None or len(key) > len(best)):
            best = key
    return tuple(float(c) for c in palette[best if best is not None else "default"])  # type: ignore[return-value]


# ------------------------------------------------------------------------------ the kernel

@ti.kernel
def _render_kernel(pts: ti.types.ndarray(ndim=2), n_pts: ti.i32,
                   cols: ti.types.ndarray(ndim=2), n_cols: ti.i32,
                   prm: ti.types.ndarray(ndim=1),
                   zbuf: ti.types.ndarray(dtype=ti.i64, ndim=2),
                   rgb: ti.types.ndarray(dtype=ti.u8, ndim=3),
                   depth: ti.types.ndarray(dtype=ti.f32, ndim=2)):
    h = zbuf.shape[0]
    w = zbuf.shape[1]
    fx, fy, cx, cy = prm[_P_FX], prm[_P_FY], prm[_P_CX], prm[_P_CY]
    near, far = prm[_P_NEAR], prm[_P_FAR]
    eye = ti.Vector([prm[_P_EYE], prm[_P_EYE + 1], prm[_P_EYE + 2]])
    R = ti.Matrix([[prm[_P_R + 3 * i + j] for j in ti.static(range(3))] for i in ti.static(range(3))])
    # z-buffer key: float bits of the (positive) depth in the high word, particle id in the low
    # word, so one integer atomic_min resolves both the nearest depth and who is there.
    empty = ti.cast(0x7F800000, ti.i64) << 32  # +inf

    for v, u in ti.ndrange(h, w):
        zbuf[v, u] = empty

    for p in range(n_pts):
        cw = ti.Vector([pts[p, 0], pts[p, 1], pts[p, 2]])
        c = R.transpose() @ (cw - eye)  # centre in the optical frame
        rad = ti.max(prm[_P_RAD], prm[_P_MINPX] * c[2] / fx)
        if c[2] > near + rad:
            uc = fx * c[0] / c[2] + cx
            vc = fy * c[1] / c[2] + cy
            rpx = 1.5 * fx * rad / c[2] + 1.0  # margin: off-axis spheres project to larger ellipses
            u0 = ti.max(uc - rpx, 0.0)
            u1 = ti.min(uc + rpx, w - 1.0)
            v0 = ti.max(vc - rpx, 0.0)
            v1 = ti.min(vc + rpx, h - 1.0)
            if u0 <= u1 and v0 <= v1:
                for vv in range(ti.cast(ti.ceil(v0), ti.i32), ti.cast(ti.floor(v1), ti.i32) + 1):
                    for uu in range(ti.cast(ti.ceil(u0), ti.i32), ti.cast(ti.floor(u1), ti.i32) + 1):
                        d = ti.Vector([(uu - cx) / fx, (vv - cy) / fy, 1.0])
                        a = d.dot(d)
                        b = d.dot(c)
                        disc = b * b - a * (c.dot(c) - rad * rad)
                        if disc >= 0.0:
                            t = (b - ti.sqrt(disc)) / a  # = optical z, since d.z = 1
                            if t > near and t < far:
                                bits = ti.cast(ti.bit_cast(ti.cast(t, ti.f32), ti.i32), ti.i64)
                                ti.atomic_min(zbuf[vv, uu], (bits << 32) | ti.cast(p, ti.i64))

    for v, u in ti.ndrange(h, w):
        dw = R @ ti.Vector([(u - cx) / fx, (v - cy) / fy, 1.0])  # optical z of eye + t dw is t
        dn = dw.norm()
        best = far
        what = 0  # 0 nothing, 1 particle, 2 table, 3 collider
        pid = 0
        cid = 0
        key = zbuf[v, u]
        if key != empty:
            hi = key >> 32
            tz = ti.bit_cast(ti.cast(hi, ti.i32), ti.f32)
            best = tz
            pid = ti.cast(key - (hi << 32), ti.i32)
            what = 1
        if ti.abs(dw[1]) > 1e-12:
            t = (prm[_P_FLOOR] - eye[1]) / dw[1]
            if t > near and t < best:
                x = eye + t * dw
                inside = 1
                if prm[_P_TINF] < 0.5:
                    if x[0] < prm[_P_TB] or x[0] > prm[_P_TB + 1] or x[2] < prm[_P_TB + 2] or x[2] > prm[_P_TB + 3]:
                        inside = 0
                if inside == 1:
                    best = t
                    what = 2
        for k in range(n_cols):
            kind = ti.cast(cols[k, 0], ti.i32)
            size = ti.Vector([cols[k, 1], cols[k, 2], cols[k, 3], cols[k, 4]])
            pos = ti.Vector([cols[k, 5], cols[k, 6], cols[k, 7]])
            quat = ti.Vector([cols[k, 8], cols[k, 9], cols[k, 10], cols[k, 11]])
            rb = cols[k, 12]
            oc = pos - eye
            a = dw.dot(dw)
            b = dw.dot(oc)
            disc = b * b - a * (oc.dot(oc) - rb * rb)
            if disc > 0.0:
                sq = ti.sqrt(disc)
                t = ti.max((b - sq) / a, near)
                t1 = ti.min((b + sq) / a, best)
                # Sphere tracing inside the bounding sphere only: most rays skip most colliders.
                for _ in range(_MARCH_STEPS):
                    if t >= t1:
                        break
                    sd = sdf.sd_world(kind, size, pos, quat, eye + t * dw)
                    if sd < _HIT_EPS:
                        best = t
                        what = 3
                        cid = k
                        break
                    t += sd / dn

        col = ti.Vector([prm[_P_BG], prm[_P_BG + 1], prm[_P_BG + 2]])
        z = -1.0  # miss; the host turns it into NaN
        if what != 0:
            x = eye + best * dw
            nrm = ti.Vector([0.0, 1.0, 0.0])
            albedo = ti.Vector([prm[_P_TABLE], prm[_P_TABLE + 1], prm[_P_TABLE + 2]])
            if what == 1:
                nrm = (x - ti.Vector([pts[pid, 0], pts[pid, 1], pts[pid, 2]])).normalized(1e-20)
                albedo = ti.Vector([prm[_P_DOUGH], prm[_P_DOUGH + 1], prm[_P_DOUGH + 2]])
            elif what == 3:
                size = ti.Vector([cols[cid, 1], cols[cid, 2], cols[cid, 3], cols[cid, 4]])
                pos = ti.Vector([cols[cid, 5], cols[cid, 6], cols[cid, 7]])
                quat = ti.Vector([cols[cid, 8], cols[cid, 9], cols[cid, 10], cols[cid, 11]])
                nrm = sdf.normal_world(ti.cast(cols[cid, 0], ti.i32), size, pos, quat, x)
                albedo = ti.Vector([cols[cid, 13], cols[cid, 14], cols[cid, 15]])
            if nrm.dot(dw) > 0.0:
                nrm = -nrm  # two-sided: seen from below, the table is lit like its underside
            light = ti.Vector([prm[_P_LIGHT], prm[_P_LIGHT + 1], prm[_P_LIGHT + 2]])
            amb = prm[_P_AMB]
            col = albedo * (amb + (1.0 - amb) * ti.max(nrm.dot(light), 0.0))  # Lambert + ambient
            z = best
        for ch in ti.static(range(3)):
            rgb[v, u, ch] = ti.cast(ti.min(ti.max(col[ch], 0.0), 1.0) * 255.0 + 0.5, ti.u8)
        depth[v, u] = ti.cast(z, ti.f32)


# ------------------------------------------------------------------------------ host class

class Renderer:
    """Renders particles + colliders + table seen by ``camera``.

    Args:
        camera: the :class:`Camera` (its width/height set the resolution).
        max_particles: largest particle count :meth:`render` accepts (also bounds the z-buffer's
            32-bit particle ids).
        particle_radius: dough sphere radius, metres (default 0.012 ~ 0.6 dx at dx = 1/48).
        table_bounds: (xmin, xmax, zmin, zmax) of the table, metres; ``None`` = infinite plane.
        palette: albedo by name prefix; defaults to :data:`PALETTE` (keys 'dough', 'table',
            'default' must be present).
        background: RGB in [0, 1] where nothing is hit.
        ambient: ambient fraction of the Lambert shading in [0, 1].
        min_pixel_radius: spheres are inflated to at least this many pixels of radius (0.75 px
            covers the pixel the centre falls into).

    Calls :func:`init_taichi` (idempotent) and allocates the z-buffer as a Taichi ndarray.
    Not thread-safe: one instance owns one z-buffer, so concurrent :meth:`render` calls on the
    same instance race (separate instances are fine).
    """

    def __init__(self, camera: Camera, max_particles: int, particle_radius: float = 0.012,
                 table_bounds: tuple[float, float, float, float] | None = (-0.5, 1.5, -0.5, 1.5),
                 palette: Mapping[str, Sequence[float]] | None = None,
                 background: Sequence[float] = BACKGROUND, ambient: float = AMBIENT,
                 min_pixel_radius: float = 0.75) -> None:
        if not isinstance(camera, Camera):
            raise TypeError(f"camera must be a Camera, got {type(camera).__name__}")
        if int(max_particles) != max_particles or not (1 <= max_particles < 2**31):
            raise ValueError(f"max_particles must be an integer in [1, 2^31), got {max_particles}")
        if not (particle_radius > 0 and math.isfinite(particle_radius)):
            raise ValueError(f"particle_radius must be positive, got {particle_radius}")
        if not (0.0 <= ambient <= 1.0) or not (min_pixel_radius >= 0):
            raise ValueError("ambient must be in [0, 1] and min_pixel_radius >= 0")
        self.palette = dict(PALETTE if palette is None else palette)
        for key in ("dough", "table", "default"):
            if key not in self.palette:
                raise ValueError(f"palette needs a {key!r} entry")
        init_taichi()
        self.camera = camera
        self.max_particles = int(max_particles)
        self.particle_radius = float(particle_radius)
        self.table_bounds = None if table_bounds is None else tuple(float(b) for b in table_bounds)
        self._np_dtype = np.float64 if real_dtype() == ti.f64 else np.float32

        p = np.zeros(_P_LEN, dtype=np.float64)
        k = camera.K
        p[[_P_FX, _P_FY, _P_CX, _P_CY]] = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
        p[_P_NEAR], p[_P_FAR] = camera.near, camera.far
        p[_P_EYE:_P_EYE + 3] = camera.eye
        p[_P_R:_P_R + 9] = camera.R_sim_cam.reshape(-1)
        if self.table_bounds is None:
            p[_P_TINF] = 1.0
        else:
            if len(self.table_bounds) != 4 or not (self.table_bounds[0] < self.table_bounds[1]
                                                   and self.table_bounds[2] < self.table_bounds[3]):
                raise ValueError(f"table_bounds must be (xmin, xmax, zmin, zmax), got {table_bounds}")
            p[_P_TB:_P_TB + 4] = self.table_bounds
        p[_P_RAD], p[_P_MINPX], p[_P_AMB] = particle_radius, min_pixel_radius, ambient
        light = np.asarray(LIGHT_DIR, dtype=np.float64)
        p[_P_LIGHT:_P_LIGHT + 3] = light / np.linalg.norm(light)
        p[_P_BG:_P_BG + 3] = np.clip(np.asarray(background, dtype=np.float64), 0, 1)
        p[_P_TABLE:_P_TABLE + 3] = color_for("table", self.palette)
        p[_P_DOUGH:_P_DOUGH + 3] = color_for("dough", self.palette)
        self._params = p.astype(self._np_dtype)
        self._zbuf = ti.ndarray(ti.i64, shape=(camera.height, camera.width))
        # Taichi cannot take zero-length arrays; empty inputs use these one-row placeholders.
        self._no_pts = np.zeros((1, 3), dtype=self._np_dtype)
        self._no_cols = np.zeros((1, _COL_W), dtype=self._np_dtype)
        self._color_cache: dict[str, tuple[float, float, float]] = {}

    @property
    def width(self) -> int:
        """Image width, pixels."""
        return self.camera.width

    @property
    def height(self) -> int:
        """Image height, pixels."""
        return self.camera.height

    def _particles(self, particles) -> np.ndarray:
        x = np.asarray(particles)
        if x.ndim != 2 or x.shape[1] != 3:
            raise ValueError(f"particles must have shape (N, 3), got {x.shape}")
        if x.shape[0] > self.max_particles:
            raise ValueError(f"{x.shape[0]} particles exceed max_particles={self.max_particles}")
        if not np.issubdtype(x.dtype, np.number):
            raise ValueError(f"particles must be numeric, got dtype {x.dtype}")
        x = np.ascontiguousarray(x, dtype=self._np_dtype)  # no copy for env.particles() in f32
        if not np.isfinite(x).all():
            bad = np.flatnonzero(~np.isfinite(x).all(axis=1))
            raise ValueError(f"particles contain non-finite values (first bad index {bad[0]}, {bad.size} rows)")
        return x

    def _colliders(self, colliders: list) -> np.ndarray:
        rows = np.zeros((max(len(colliders), 1), _COL_W), dtype=np.float64)
        for i, c in enumerate(colliders):
            if not isinstance(c, ColliderView):
                raise ValueError(f"colliders[{i}] must be a ColliderView, got {type(c).__name__}")
            color = self._color_cache.get(c.name)
            if color is None:
                color = self._color_cache.setdefault(c.name, color_for(c.name, self.palette))
            rows[i, 0] = c.kind
            rows[i, 1:5] = c.size
            rows[i, 5:8] = c.pos
            rows[i, 8:12] = c.quat
            rows[i, 12] = c.bounding_radius * 1.001 + 1e-4  # never clip a surface at the bound
            rows[i, 13:16] = color
        return rows.astype(self._np_dtype)

    def render(self, particles: np.ndarray, colliders: Sequence[ColliderView] = (),
               floor_height: float = 3.0 / 64.0) -> tuple[np.ndarray, np.ndarray]:
        """Render one frame.

        Args:
            particles: (N, 3) dough particle positions in the simulator frame, metres; N may be 0.
            colliders: posed tool / board colliders.
            floor_height: y of the table plane, metres.

        Returns:
            rgb: (H, W, 3) uint8.
            depth: (H, W) float32 optical-frame z, metres; NaN where nothing is hit.

        Raises:
            ValueError: wrong shapes, non-finite values, too many particles, bad colliders.
        """
        x = self._particles(particles)
        colliders = list(colliders or ())
        cols = self._colliders(colliders)
        if not (isinstance(floor_height, (int, float, np.floating, np.integer)) and math.isfinite(floor_height)):
            raise ValueError(f"floor_height must be a finite number, got {floor_height!r}")
        prm = self._params.copy()
        prm[_P_FLOOR] = floor_height
        h, w = self.height, self.width
        rgb = np.empty((h, w, 3), dtype=np.uint8)
        depth = np.empty((h, w), dtype=np.float32)
        n = x.shape[0]
        _render_kernel(x if n else self._no_pts, n, cols, len(colliders),
                       prm, self._zbuf, rgb, depth)
        depth[depth < 0.0] = np.nan
        return rgb, depth


# ------------------------------------------------------------------------------ benchmark

def _bench_scene(floor: float, n_particles: int, seed: int = 0):
    """A LiftSpread-like scene: a dough block on the table and 4 colliders, one of each kind."""
    rng = np.random.default_rng(seed)
    lo = np.array([0.36, floor, 0.42])
    hi = np.array([0.54, floor + 0.07, 0.58])
    x = (lo + (hi - lo) * rng.random((n_particles, 3))).astype(np.float32)
    s = math.sqrt(0.5)
    cols = [
        ColliderView("board", sdf.BOX, (0.2, 0.07, 0.28, 0.0), (0.3, 0.05, 0.5)),
        ColliderView("spatula", sdf.BOX, (0.1, 0.02, 0.1, 0.0), (0.65, 0.07, 0.5)),
        ColliderView("rolling_pin", sdf.CAPSULE, (0.15, 0.03, 0.0, 0.0), (0.3, 0.25, 0.5)),
        ColliderView("knife", sdf.KNIFE, (0.003, 0.05, 0.1, 0.2), (0.6, 0.2, 0.45), (s, 0.0, s, 0.0)),
    ]
    return x, cols


def bench_render(task_camera_cfg: CameraConfig | None = None, n_particles: int = 3000,
                 frames: int = 200, warmup: int = 5) -> dict:
    """Time :meth:`Renderer.render` on a LiftSpread-like scene (after warm-up and compilation).

    Args:
        task_camera_cfg: camera (default :class:`CameraConfig`, the LiftSpread camera, 64x64).
        n_particles: dough particles.
        frames: timed frames.
        warmup: untimed frames first (the first one compiles or loads the kernel).

    Returns:
        dict with render_ms_per_frame (mean), render_ms_p50, render_ms_min, compile_s (first
        call), n_particles, n_colliders, width, height, frames, precision.
    """
    cam = Camera.from_config(task_camera_cfg or CameraConfig())
    floor = 3.0 / 64.0
    x, cols = _bench_scene(floor, n_particles)
    r = Renderer(cam, max_particles=max(n_particles, 1))
    t0 = time.perf_counter()
    r.render(x, cols, floor)
    compile_s = time.perf_counter() - t0
    for _ in range(max(warmup - 1, 0)):
        r.render(x, cols, floor)
    times = np.empty(max(frames, 1))
    for i in range(times.size):
        t = time.perf_counter()
        r.render(x, cols, floor)
        times[i] = time.perf_counter() - t
    return {
        "render_ms_per_frame": float(times.mean() * 1e3),
        "render_ms_p50": float(np.median(times) * 1e3),
        "render_ms_min": float(times.min() * 1e3),
        "compile_s": float(compile_s),
        "n_particles": int(n_particles),
        "n_colliders": len(cols),
        "width": cam.width,
        "height": cam.height,
        "frames": int(times.size),
        "precision": "f64" if real_dtype() == ti.f64 else "f32",
    }
