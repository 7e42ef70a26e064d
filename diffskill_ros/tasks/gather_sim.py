"""GatherTransport's 'gathered' dough made the original's way: a scripted gripper in the simulator.

Registered as the gather backend ``'simulated'`` (select it with ``generator.gathered: simulated``
in gather_transport.yaml). The scatter settles for 10 steps; the gripper (at its start pose,
centred on the scatter) closes along z for 15 steps and opens for 10; it is re-posed rotated
90 degrees about y with its start gap and closes along x for 15 steps and opens for 10; the dough
settles for 10 steps. The result keeps the scatter's particles (same mass).
"""

from __future__ import annotations

import numpy as np

from diffskill_ros.tasks.generators import register_gather_backend

#: (gap action, steps) of each closing pass.
PASS = ((1.0, 15), (-1.0, 10))
SETTLE = 10


def gather_simulated(ctx, rng: np.random.Generator, scatter: np.ndarray, volume: float) -> np.ndarray:
    """Simulate the scripted gripper on ``scatter`` (N, 3); return the gathered particles (N, 3)."""
    from diffskill_ros.sim.env import DoughEnv, ToolState

    env = DoughEnv(ctx.task, ctx.profile)
    env.reset_particles(scatter)
    spec = ctx.task.tool("gripper")
    a = np.zeros(env.action_dim)
    gap = ctx.task.action_slices()["gripper"].start + spec.action.names.index("gap")
    for _ in range(SETTLE):
        env.step(a)
    half = np.sqrt(0.5)
    for quat in ((1.0, 0.0, 0.0, 0.0), (half, 0.0, half, 0.0)):
        env.set_tool_state("gripper", ToolState(np.asarray(spec.init_pos, float), np.asarray(quat), gap=spec.gap[0]))
        for u, n in PASS:
            a[gap] = u
            for _ in range(n):
                env.step(a)
    a[gap] = 0.0
    env.reset_tools()
    for _ in range(SETTLE):
        env.step(a)
    return env.particles().astype(np.float64)


register_gather_backend("simulated", gather_simulated)
