"""Camera geometry and renderer correctness: analytic depths, colours, occlusion, NaN, validation.

Runs under either precision (DIFFSKILL_PRECISION=f32 or f64); one compiled kernel serves all tests.
"""

import math
import os

import numpy as np
import pytest

from diffskill_ros.config import CameraConfig
from diffskill_ros.render import PALETTE, Camera, ColliderView, Renderer, bench_render, color_for, save_strip
from diffskill_ros.render.renderer import AMBIENT, LIGHT_DIR
from diffskill_ros.sim.backend import init_taichi
from diffskill_ros.sim.sdf import BOX, CAPSULE, KNIFE

FLOOR = 3.0 / 64.0


@pytest.fixture(scope="module", autouse=True)
def _taichi():
    init_taichi()


def _front_camera(**kw):
    """Camera at (0.5, 0.3, 1.0) looking along -z at (0.5, 0.3, 0.5); the centre pixel's ray is the optical axis."""
    return Camera(eye=(0.5, 0.3, 1.0), target=(0.5, 0.3, 0.5), **kw)


def _expected_rgb(albedo, normal):
    light = np.asarray(LIGHT_DIR, float) / np.linalg.norm(LIGHT_DIR)
    return np.asarray(albedo) * (AMBIENT + (1 - AMBIENT) * max(float(np.dot(normal, light)), 0.0)) * 255.0


# ------------------------------------------------------------------------------ camera

def test_camera_liftspread_pose_and_intrinsics():
    cam = Camera.from_config(CameraConfig())
    np.testing.assert_allclose(cam.eye, (0.45, 0.52, 1.16), atol=5e-3)
    r = cam.T_sim_cam[:3, :3]
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    fwd = (cam.target - cam.eye) / np.linalg.norm(cam.target - cam.eye)
    np.testing.assert_allclose(r[:, 2], fwd, atol=1e-12)  # optical z = viewing direction
    np.testing.assert_allclose(r[:, 0], (1, 0, 0), atol=1e-12)  # theta = 0: image right = sim +x
    assert r[1, 1] < 0  # optical y (image down) points down in the y-up simulator frame
    np.testing.assert_allclose(cam.T_sim_cam[3], (0, 0, 0, 1))
    f = 32.0 / math.tan(math.radians(30.0))
    np.testing.assert_allclose(cam.K, [[f, 0, 32], [0, f, 32], [0, 0, 1]])
    uv, z = cam.project(np.array([cam.target]))
    np.testing.assert_allclose(uv[0], (32.0, 32.0), atol=1e-9)
    assert z[0] == pytest.approx(0.8)
    # A point above the target appears above the image centre (smaller v).
    assert cam.project(cam.target + [0, 0.05, 0])[0][0, 1] < 32.0


def test_camera_non_square_straight_down_and_backproject():
    cam = Camera.from_config(CameraConfig(phi=-math.pi / 2, width=48, height=32))
    assert (cam.width, cam.height) == (48, 32)
    np.testing.assert_allclose(cam.K[:2, 2], (24, 16))
    assert cam.K[0, 0] == cam.K[1, 1] == pytest.approx(16.0 / math.tan(math.radians(30.0)))
    np.testing.assert_allclose(cam.T_sim_cam[:3, 2], (0, -1, 0), atol=1e-9)
    np.testing.assert_allclose(cam.T_sim_cam[:3, 1], (0, 0, 1), atol=1e-9)  # image down = +z, as the limit phi -> -pi/2
    depth = np.full((32, 48), 0.4)
    depth[0, 0] = np.nan
    pts = cam.backproject(depth)
    uv, z = cam.project(pts.reshape(-1, 3)[1:])
    u, v = np.meshgrid(np.arange(48), np.arange(32))
    np.testing.assert_allclose(uv, np.stack([u, v], -1).reshape(-1, 2)[1:], atol=1e-9)
    np.testing.assert_allclose(z, 0.4)
    assert np.isnan(pts[0, 0]).all()
    np.testing.assert_allclose(np.linalg.norm(cam.ray_directions(normalize=True), axis=-1), 1.0)


def test_camera_rejects_bad_arguments():
    with pytest.raises(ValueError):
        Camera(eye=(0, 0, 0), target=(0, 0, 0))
    with pytest.raises(ValueError):
        Camera(eye=(0, 0, 1), target=(0, 0, 0), fov_deg=0.0)
    with pytest.raises(ValueError):
        Camera(eye=(0, 0, 1), target=(0, 0, 0), near=1.0, far=0.5)


# ------------------------------------------------------------------------------ renderer

@pytest.mark.parametrize("cfg", [CameraConfig(), CameraConfig(center=(0.55, 0.0, 0.5), phi=-0.85, radius=0.75,
                                                              width=48, height=40)])
def test_table_depth_matches_analytic_plane(cfg):
    cam = Camera.from_config(cfg)
    rgb, depth = Renderer(cam, 16).render(np.zeros((0, 3)), [], FLOOR)
    d = cam.ray_directions()  # optical z of eye + t d is t
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (FLOOR - cam.eye[1]) / d[..., 1]
    hit = cam.eye + t[..., None] * d
    valid = (t > cam.near) & (t < cam.far) & (np.abs(hit[..., 0] - 0.5) <= 1.0) & (np.abs(hit[..., 2] - 0.5) <= 1.0)
    # Pixels whose hit lies within 1 mm of the table edge may round either way.
    edge = np.abs(np.minimum(1.0 - np.abs(hit[..., 0] - 0.5), 1.0 - np.abs(hit[..., 2] - 0.5))) < 1e-3
    assert valid.sum() > 0.5 * valid.size
    np.testing.assert_array_equal(np.isfinite(depth)[~edge], valid[~edge])
    rel = np.abs(depth[valid & ~edge] - t[valid & ~edge]) / t[valid & ~edge]
    assert rel.max() < 0.01 and np.median(rel) < 1e-5
    table = rgb[valid & ~edge].astype(float)
    np.testing.assert_allclose(table, np.broadcast_to(_expected_rgb(PALETTE["table"], (0, 1, 0)), table.shape), atol=1.01)
    assert (rgb[~valid & ~edge] == 0).all()  # background


def test_infinite_table_and_sky_nan():
    cam = Camera.from_config(CameraConfig())
    _, depth = Renderer(cam, 16, table_bounds=None).render(np.zeros((0, 3)), [], FLOOR)
    d = cam.ray_directions()
    t = (FLOOR - cam.eye[1]) / d[..., 1]
    down = (d[..., 1] < 0) & (t < cam.far)
    assert np.isfinite(depth[down]).all() and np.isnan(depth[~down]).all()
    # A camera looking up from below its target sees only sky: all NaN, all background.
    up = Camera.from_config(CameraConfig(center=(0.5, 0.5, 0.5), phi=0.8, radius=0.3))
    rgb, depth = Renderer(up, 16).render(np.zeros((0, 3)), [], FLOOR)
    assert np.isnan(depth).all() and (rgb == 0).all()


S45 = (math.cos(math.pi / 8), 0.0, math.sin(math.pi / 8), 0.0)  # 45 deg about +y
Y90 = (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0)  # 90 deg about +y: local z -> world x


@pytest.mark.parametrize("view,expected_depth,check_colour", [
    (ColliderView("spatula", BOX, (0.05, 0.04, 0.03, 0.0), (0.5, 0.3, 0.5)), 0.47, True),
    (ColliderView("board", BOX, (0.05, 0.04, 0.05, 0.0), (0.5, 0.3, 0.5), S45), 0.5 - 0.05 * math.sqrt(2), False),
    (ColliderView("rolling_pin", CAPSULE, (0.05, 0.03, 0.0, 0.0), (0.5, 0.3, 0.5), Y90), 0.47, True),
    (ColliderView("rolling_pin", CAPSULE, (0.05, 0.03, 0.0, 0.0), (0.5, 0.3, 0.5)), 0.42, True),
    (ColliderView("knife", KNIFE, (0.05, 0.04, 0.01, 0.3), (0.5, 0.3, 0.5)), 0.49, True),
    (ColliderView("gripper_a", BOX, (0.01, 0.04, 0.02, 0.0), (0.5, 0.3, 0.5)), 0.48, True),
])
def test_collider_centre_pixel_depth_and_colour(view, expected_depth, check_colour):
    cam = _front_camera()
    uv, _ = cam.project(np.array([view.pos]))
    np.testing.assert_allclose(uv[0], (32, 32))
    rgb, depth = Renderer(cam, 16).render(np.zeros((0, 3)), [view], FLOOR)
    assert depth[32, 32] == pytest.approx(expected_depth, rel=1e-3)
    if check_colour:  # the face (or cap) seen at the centre has normal +z
        np.testing.assert_allclose(rgb[32, 32], _expected_rgb(color_for(view.name), (0, 0, 1)), atol=3.0)
    assert np.isnan(depth[0, 0])  # the corner sees past the object, above the table's horizon


def test_palette_distinct_and_prefix_lookup():
    names = ["dough", "spatula", "rolling_pin", "gripper", "knife", "board", "table"]
    cols = np.array([PALETTE[n] for n in names])
    dist = np.linalg.norm(cols[:, None] - cols[None], axis=-1) + np.eye(len(names))
    assert dist.min() > 0.25
    assert color_for("gripper_b") == PALETTE["gripper"] == color_for("gripper_a")
    assert color_for("rolling_pin") == PALETTE["rolling_pin"]
    assert color_for("mystery") == PALETTE["default"]


def test_particles_occlude_table_and_depth_order():
    cam = Camera.from_config(CameraConfig())
    r = Renderer(cam, 4096, particle_radius=0.012)
    # One particle on the optical axis: the centre pixel sees its near pole, at distance - radius.
    rgb, depth = r.render(np.array([cam.target]), [], FLOOR)
    assert depth[32, 32] == pytest.approx(0.8 - 0.012, abs=2e-4)
    assert np.isfinite(depth).sum() > 0
    # A block of dough on the table: where it projects, it is nearer than the bare table.
    g = np.stack(np.meshgrid(np.linspace(0.40, 0.50, 10), np.linspace(FLOOR + 0.01, FLOOR + 0.03, 3),
                             np.linspace(0.45, 0.55, 10), indexing="ij"), -1).reshape(-1, 3)
    _, bare = r.render(np.zeros((0, 3)), [], FLOOR)
    rgb, depth = r.render(g, [], FLOOR)
    uv, z = cam.project(g)
    px = np.round(uv).astype(int)
    assert (depth[px[:, 1], px[:, 0]] < bare[px[:, 1], px[:, 0]] - 1e-3).all()
    assert (depth[px[:, 1], px[:, 0]] <= z + 1e-4).all()  # front surface, never behind the centre
    seen = rgb[px[:, 1], px[:, 0]].astype(int)
    assert (seen[:, 0] > seen[:, 2] + 40).all()  # dough orange, not table grey
    changed = ~np.isclose(depth, bare, equal_nan=True)
    assert (depth[changed] < bare[changed]).all()  # dough only ever occludes
    # A box in front of the dough hides it.
    box = ColliderView("spatula", BOX, (0.2, 0.2, 0.01, 0.0), (0.45, 0.07, 0.7))
    _, front = r.render(g, [box], FLOOR)
    assert (front[px[:, 1], px[:, 0]] < z - 0.05).all()


def test_shapes_dtypes_and_empty_inputs():
    cam = Camera(eye=(0.5, 0.5, 1.2), target=(0.5, 0.05, 0.5), width=40, height=24)
    r = Renderer(cam, 100)
    for pts in (np.zeros((0, 3)), np.full((5, 3), 0.5, np.float64), np.full((5, 3), 0.5, np.float32)):
        for cols in ([], None, [ColliderView("board", BOX, (0.1, 0.02, 0.1, 0), (0.5, 0.05, 0.5))]):
            rgb, depth = r.render(pts, cols, FLOOR)
            assert rgb.shape == (24, 40, 3) and rgb.dtype == np.uint8
            assert depth.shape == (24, 40) and depth.dtype == np.float32
            assert np.isfinite(depth).any()
            assert (depth[np.isfinite(depth)] > 0).all()


def test_invalid_inputs_raise():
    r = Renderer(_front_camera(), 10)
    bad = np.full((3, 3), 0.5)
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        r.render(bad, [], FLOOR)
    with pytest.raises(ValueError, match="shape"):
        r.render(np.zeros((4, 2)), [], FLOOR)
    with pytest.raises(ValueError, match="max_particles"):
        r.render(np.zeros((11, 3)), [], FLOOR)
    with pytest.raises(ValueError, match="floor_height"):
        r.render(np.zeros((1, 3)), [], float("inf"))
    with pytest.raises(ValueError):
        r.render(np.zeros((1, 3)), ["spatula"], FLOOR)
    with pytest.raises(ValueError, match="unit"):
        ColliderView("spatula", BOX, (0.1, 0.1, 0.1, 0), (0.5, 0.5, 0.5), (2.0, 0, 0, 0))
    with pytest.raises(ValueError, match="kind"):
        ColliderView("spatula", 7, (0.1, 0.1, 0.1, 0), (0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match="size"):
        ColliderView("spatula", BOX, (0.1, np.nan, 0.1, 0), (0.5, 0.5, 0.5))
    v = ColliderView("spatula", BOX, np.array([0.1, 0.1, 0.1, 0]), np.array([0.5, 0.5, 0.5]))
    assert isinstance(v.pos, tuple) and hash(v)


def test_save_strip(tmp_path):
    depth = np.full((8, 6), 0.5, np.float32)
    depth[0, :] = np.nan
    frames = [(np.full((8, 6, 3), 200, np.uint8), depth), (np.zeros((8, 6, 3), np.uint8), depth + 0.25)]
    out = tmp_path / "sub" / "strip.png"
    assert save_strip(out, frames, labels=["a", "b"], scale=2) == str(out)
    from PIL import Image

    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape == (12 + 16 * 2, 6 * 2 * 2, 3)
    assert (img[12 + 16, :] == 0).all()  # depth row 0 is NaN -> black
    assert (img[12:12 + 16, :12] == 200).all()  # first frame's RGB
    assert not (img[12 + 18, :12] == img[12 + 18, 12:]).all()  # shared range: 0.5 and 0.75 differ
    assert sorted(os.listdir(out.parent)) == ["strip.png"]  # no temp file left behind
    with pytest.raises(ValueError):
        save_strip(out, [])


def test_bench_render_smoke():
    res = bench_render(n_particles=500, frames=3, warmup=1)
    assert res["render_ms_per_frame"] > 0 and res["n_colliders"] == 4
    assert (res["width"], res["height"]) == (64, 64)
