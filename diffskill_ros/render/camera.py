"""Pinhole orbit camera in the simulator frame (y up), in the ROS/OpenCV optical convention.

Conventions (REP 103/118, OpenCV):

- The *optical frame* has x right, y down, z forward along the viewing direction.
- Pixel coordinates (u, v) are continuous with integer values at pixel centres: pixel (row j,
  column i) is centred at (u, v) = (i, j). The principal point is (cx, cy) = (w/2, h/2), so the
  optical axis passes exactly through the centre of pixel (row h//2, column w//2) - half a pixel
  right of and below the geometric image centre for even sizes. The renderer casts its rays
  through exactly these coordinates, so K reported in a CameraInfo back-projects the depth
  image consistently.
- Depth is metric optical z (metres along the optical axis), not the distance along the ray.

Pure numpy; nothing here touches Taichi.
"""

from __future__ import annotations

import math

import numpy as np

from diffskill_ros.config import CameraConfig


def orbit_eye(center, phi: float, theta: float, radius: float) -> np.ndarray:
    """Eye position of the orbit camera, metres (3,).

    eye = center + radius * (sin(theta) cos(phi), -sin(phi), cos(theta) cos(phi)); phi < 0 puts
    the eye above the look-at point (looking down), theta rotates about +y.
    """
    c = np.asarray(center, dtype=np.float64)
    return c + radius * np.array(
        [math.sin(theta) * math.cos(phi), -math.sin(phi), math.cos(theta) * math.cos(phi)])


class Camera:
    """Pinhole camera looking from ``eye`` at ``target`` with the simulator's +y as up.

    Args:
        eye: camera centre in the simulator frame, metres (3,).
        target: look-at point, metres (3,); must differ from ``eye``.
        fov_deg: vertical field of view, degrees, in (0, 180).
        width, height: image size, pixels (>= 1).
        near, far: clipping distances along the optical axis, metres (0 < near < far).
        up: world up hint (3,), default +y. When the view direction is (anti)parallel to it
            (looking straight down or up), ``up_fallback`` is used instead.
        up_fallback: second up hint for that degenerate case; default -z (image top towards -z).

    Attributes:
        K: (3, 3) intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixels; fx = fy.
        T_sim_cam: (4, 4) pose of the optical frame in the simulator frame:
            p_sim = T_sim_cam[:3, :3] @ p_cam + T_sim_cam[:3, 3].
        width, height, near, far, fov_deg: as given.
    """

    def __init__(self, eye, target, fov_deg: float = 60.0, width: int = 64, height: int = 64,
                 near: float = 0.05, far: float = 10.0, up=(0.0, 1.0, 0.0),
                 up_fallback=(0.0, 0.0, -1.0)) -> None:
        eye = np.asarray(eye, dtype=np.float64).reshape(-1)
        target = np.asarray(target, dtype=np.float64).reshape(-1)
        if eye.shape != (3,) or target.shape != (3,):
            raise ValueError(f"eye and target must be 3-vectors, got {eye.shape} and {target.shape}")
        if not (np.isfinite(eye).all() and np.isfinite(target).all()):
            raise ValueError(f"eye {eye} / target {target} must be finite")
        if not (0.0 < fov_deg < 180.0):
            raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
        if int(width) != width or int(height) != height or width < 1 or height < 1:
            raise ValueError(f"width and height must be positive integers, got {width}x{height}")
        if not (0.0 < near < far and math.isfinite(far)):
            raise ValueError(f"need 0 < near < far < inf, got near={near}, far={far}")
        forward = target - eye
        dist = float(np.linalg.norm(forward))
        if dist < 1e-9:
            raise ValueError("eye and target coincide")
        forward /= dist
        # right = forward x up gives x right, y = forward x right down (right-handed optical frame).
        right = np.cross(forward, np.asarray(up, dtype=np.float64))
        if np.linalg.norm(right) < 1e-6:
            right = np.cross(forward, np.asarray(up_fallback, dtype=np.float64))
            if np.linalg.norm(right) < 1e-6:
                raise ValueError("up and up_fallback are both parallel to the view direction")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)

        self.width, self.height = int(width), int(height)
        self.fov_deg, self.near, self.far = float(fov_deg), float(near), float(far)
        f = 0.5 * self.height / math.tan(math.radians(self.fov_deg) / 2.0)
        self.K = np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])
        self.T_sim_cam = np.eye(4)
        self.T_sim_cam[:3, :3] = np.stack([right, down, forward], axis=1)
        self.T_sim_cam[:3, 3] = eye
        self.target = target
        for a in (self.K, self.T_sim_cam, self.target):
            a.setflags(write=False)  # shared with callers; a mutated pose would desync the renderer

    @classmethod
    def from_config(cls, cfg: CameraConfig | None = None, width: int | None = None,
                    height: int | None = None) -> "Camera":
        """Orbit camera of a task's :class:`CameraConfig` (optionally at another resolution).

        The up fallback for phi = -pi/2 (straight down) is -(sin theta, 0, cos theta), the limit of
        the orbit's own up vector, so the image does not flip as phi approaches the pole.
        """
        cfg = cfg or CameraConfig()
        eye = orbit_eye(cfg.center, cfg.phi, cfg.theta, cfg.radius)
        fallback = (-math.sin(cfg.theta) * math.copysign(1.0, -cfg.phi), 0.0,
                    -math.cos(cfg.theta) * math.copysign(1.0, -cfg.phi))
        return cls(eye, cfg.center, fov_deg=cfg.fov_deg, width=width or cfg.width,
                   height=height or cfg.height, near=cfg.near, far=cfg.far, up_fallback=fallback)

    # ------------------------------------------------------------------ derived quantities
    @property
    def eye(self) -> np.ndarray:
        """Camera centre in the simulator frame, metres (3,)."""
        return self.T_sim_cam[:3, 3]

    @property
    def R_sim_cam(self) -> np.ndarray:
        """Rotation optical -> simulator (3, 3); columns are the optical x, y, z axes."""
        return self.T_sim_cam[:3, :3]

    @property
    def fx(self) -> float:
        """Focal length in pixels (fx = fy)."""
        return float(self.K[0, 0])

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project simulator-frame points into the image.

        Args:
            points: (N, 3) or (3,) points in the simulator frame, metres.

        Returns:
            uv: (N, 2) pixel coordinates (u right, v down; integers at pixel centres), NaN for
                points with z <= 0 (behind the camera).
            z: (N,) optical-frame depth, metres (negative behind the camera).
        """
        p = np.asarray(points, dtype=np.float64)
        p = p.reshape(1, 3) if p.shape == (3,) else p
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {np.shape(points)}")
        pc = (p - self.eye) @ self.R_sim_cam  # = R^T (p - eye), row-wise
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = pc[:, :2] / z[:, None] * np.array([self.K[0, 0], self.K[1, 1]]) + self.K[:2, 2]
        uv[z <= 0] = np.nan
        return uv, z

    def ray_directions(self, normalize: bool = False) -> np.ndarray:
        """Per-pixel ray directions in the simulator frame, (H, W, 3).

        Args:
            normalize: False (default): scaled so the optical-z component is 1, i.e. the point at
                metric depth z of pixel (j, i) is ``eye + z * dirs[j, i]``. True: unit vectors.
        """
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64),
                           np.arange(self.height, dtype=np.float64))
        d = np.stack([(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1],
                      np.ones_like(u)], axis=-1)
        d = d @ self.R_sim_cam.T
        if normalize:
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return d

    def backproject(self, depth: np.ndarray) -> np.ndarray:
        """Simulator-frame points (H, W, 3) of a metric depth image (H, W); NaN stays NaN."""
        depth = np.asarray(depth, dtype=np.float64)
        if depth.shape != (self.height, self.width):
            raise ValueError(f"depth must be ({self.height}, {self.width}), got {depth.shape}")
        return self.eye + depth[..., None] * self.ray_directions()

    def __repr__(self) -> str:
        e = np.round(self.eye, 4).tolist()
        return (f"Camera(eye={e}, target={np.round(self.target, 4).tolist()}, fov_deg={self.fov_deg}, "
                f"{self.width}x{self.height}, near={self.near}, far={self.far})")
