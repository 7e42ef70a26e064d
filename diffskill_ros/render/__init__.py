"""Observation renderer: orbit pinhole camera + CPU Taichi renderer (RGB + metric depth).

Public API::

    cam = Camera.from_config(task.camera)          # K (3,3), T_sim_cam (4,4), width, height
    r = Renderer(cam, max_particles)               # calls init_taichi()
    rgb, depth = r.render(particles, colliders, floor_height)
    save_strip("frames.png", [(rgb, depth), ...])
"""

from diffskill_ros.render.camera import Camera, orbit_eye
from diffskill_ros.render.renderer import PALETTE, ColliderView, Renderer, bench_render, color_for
from diffskill_ros.render.strip import save_strip

__all__ = ["Camera", "ColliderView", "PALETTE", "Renderer", "bench_render", "color_for", "orbit_eye",
           "save_strip"]
