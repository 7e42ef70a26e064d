"""DoughEnv: the simulator's front class (reset, step, observe, differentiable rollouts).

One env = one task at one profile. The Taichi solver (fields + compiled kernels) is cached per
(task physics, tools, profile), so creating a second env of the same task costs nothing.
"""

from __future__ import annotations

import dataclasses
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from diffskill_ros.config import PROFILES, SimProfile, TaskConfig, resolve
from diffskill_ros.sim.differentiable import ParticleState, mpm_step
from diffskill_ros.sim.kinematics import ToolRig
from diffskill_ros.sim.mpm import ColliderParams, MPMSolver, SimulationDiverged

__all__ = ["DoughEnv", "SimState", "ToolState", "SimulationDiverged"]

_SOLVERS: dict[Any, MPMSolver] = {}


@dataclass(frozen=True)
class ToolState:
    """A tool's state: pos (3,) m, quat (4,) (w, x, y, z), gripper gap (m), rolling-pin spin (rad)."""

    pos: np.ndarray
    quat: np.ndarray
    gap: float = 0.0
    spin: float = 0.0

    def as_vector(self) -> np.ndarray:
        """The original's 8-dim tool state: pos (3), quat (4), gap or spin (1)."""
        return np.concatenate([self.pos, self.quat, [self.gap or self.spin]]).astype(np.float32)


@dataclass(frozen=True)
class SimState:
    """A full snapshot: particles x, v (N,3), C, F (N,3,3); tool states; step counter."""

    x: np.ndarray
    v: np.ndarray
    C: np.ndarray
    F: np.ndarray
    tools: dict[str, ToolState]
    step: int = 0


class DoughEnv:
    """Differentiable dough simulator for one task.

    Args:
        task: the task config.
        profile: 'cpu' (default), 'paper', 'tiny' or a SimProfile.
        serial: run Taichi loops on one thread (default: True unless the profile is 'paper').
    """

    def __init__(self, task: TaskConfig, profile: str | SimProfile = "cpu", serial: bool | None = None):
        self.task = task
        self.profile = PROFILES[profile] if isinstance(profile, str) else profile
        self.res = resolve(self.profile, task.physics)
        self.rig = ToolRig(task, self.res.substeps)
        serial = self.profile.name != "paper" if serial is None else serial
        key = (dataclasses.astuple(task.physics), tuple(c for c in self.rig.colliders), self.profile, serial)
        if key not in _SOLVERS:
            params = [ColliderParams(c.kind, c.size, c.friction) for c in self.rig.colliders]
            _SOLVERS[key] = MPMSolver(self.res, task.physics, params, self.profile.max_particles, serial=serial)
        self._solver = _SOLVERS[key]
        self._stash: tuple | None = None  # this env's particle state while another env holds the solver
        self._tool_overrides: dict[str, np.ndarray] = {}
        self._tools = self.rig.initial_states(numpy=True)  # numpy float64: the fast step path
        self._goal: np.ndarray | None = None
        self.configuration = None
        self.step_count = 0
        self._renderer = None
        self._camera = None
        self._metric = None
        self._initial_distance: float | None = None

    # ------------------------------------------------------------------ solver ownership

    @property
    def solver(self) -> MPMSolver:
        """The (shared, cached) Taichi solver, holding this env's particle state.

        Envs of the same task and profile share one solver (one compile). The solver's persistent
        frame holds the state of whichever env used it last; taking it over stashes the previous
        owner's state in numpy and restores ours, so envs never see each other's dough.
        """
        s = self._solver
        owner = s.owner() if s.owner is not None else None
        if owner is not self:
            if owner is not None and s.n > 0:
                owner._stash = s.read_frame(s.HOME)
            if self._stash is not None:
                s.load(*self._stash, frame=s.HOME)
                self._stash = None
            else:
                s.n = 0
            s.owner = weakref.ref(self)
        return s

    # ------------------------------------------------------------------ episode control

    @property
    def n_particles(self) -> int:
        """Number of dough particles in the current episode."""
        return self.solver.n

    @property
    def action_dim(self) -> int:
        """Length of the full action vector."""
        return self.task.action_dim

    def reset(self, configuration) -> None:
        """Start an episode from a generated configuration (``tasks.generators.Configuration``)."""
        self.configuration = configuration
        overrides = {k: np.asarray(v, np.float64) for k, v in dict(configuration.tool_overrides).items()}
        self.reset_particles(configuration.init_particles, goal=configuration.goal_particles,
                             tool_overrides=overrides)

    def reset_particles(self, x: np.ndarray, goal: np.ndarray | None = None,
                        tool_overrides: dict[str, np.ndarray] | None = None) -> None:
        """Start an episode from particle positions x (N, 3) at rest, tools at their start poses."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 3 or not np.isfinite(x).all():
            raise ValueError(f"particles must be a finite (N, 3) array, got shape {x.shape}")
        self.solver.load(x, frame=self.solver.HOME)
        self._tool_overrides = dict(tool_overrides or {})
        self._tools = self.rig.initial_states(self._tool_overrides, numpy=True)
        self._goal = None if goal is None else np.asarray(goal, np.float32)
        self.step_count = 0
        self._metric = None
        self._initial_distance = None

    def reset_tools(self) -> None:
        """Teleport every tool back to its start pose (the episode's start, incl. overrides)."""
        self._tools = self.rig.initial_states(self._tool_overrides, numpy=True)

    def set_tool_state(self, name: str, state: ToolState) -> None:
        """Teleport one tool."""
        spec = self.task.tool(name)
        aux = state.gap if spec.motion == "gripper" else state.spin
        self._tools[name] = (np.array(state.pos, np.float64), np.array(state.quat, np.float64),
                             np.array([aux], np.float64))

    def step(self, action: np.ndarray) -> None:
        """Advance one action step (S substeps).

        Args:
            action: (A,) normalized action; values outside [-1, 1] are clipped per the action spec.

        Raises:
            ValueError: wrong shape or non-finite values (nothing changes).
            SimulationDiverged: particles went non-finite or ran away (the state is left as it
                was before this step).
        """
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action contains NaN or inf: {a}")
        a = np.clip(a, -1.0, 1.0)
        col_pos, col_quat, new_tools = self.rig.step(self._tools, a)
        s = self.solver
        limit = s.speed_limit
        # HOME -> substeps -> HOME, the copy back only if healthy: a diverged step changes nothing.
        bad, vmax = s.advance(col_pos, col_quat, src=s.HOME, dst=s.HOME, max_speed=limit)
        if bad or vmax > limit:
            raise SimulationDiverged(
                f"simulation diverged at step {self.step_count + 1}: {bad} non-finite particles, "
                f"max speed {vmax:.3g} m/s (limit {limit:.3g}); reset the episode")
        self._tools = new_tools
        self.step_count += 1

    # ------------------------------------------------------------------ observation

    def particles(self) -> np.ndarray:
        """Dough particle positions (N, 3), metres, simulator frame."""
        return self.solver.read_frame(self.solver.HOME)[0].astype(np.float32)

    def goal_particles(self) -> np.ndarray | None:
        """The goal particle set (M, 3) of the current episode, if any."""
        return self._goal

    def tool_states(self) -> dict[str, ToolState]:
        """Every tool's current state."""
        out = {}
        for t in self.task.tools:
            pos, quat, aux = (np.array(a, np.float64) for a in self._tools[t.name])
            out[t.name] = ToolState(pos, quat, gap=float(aux[0]) if t.motion == "gripper" else 0.0,
                                    spin=float(aux[0]) if t.motion == "rolling" else 0.0)
        return out

    def tool_state_array(self) -> np.ndarray:
        """(n_tools, 8) float32: each tool's pos, quat, gap-or-spin (the original's layout)."""
        return np.stack([s.as_vector() for s in self.tool_states().values()])

    def collider_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Current collider poses: pos (K, 3), quat (K, 4)."""
        pos, quat, _ = self.rig.step(self._tools, np.zeros(self.action_dim))
        return pos[0], quat[0]

    def get_state(self) -> SimState:
        """A full snapshot (numpy copies) of particles and tools."""
        x, v, C, F = self.solver.read_frame(self.solver.HOME)
        return SimState(x, v, C, F, self.tool_states(), self.step_count)

    def set_state(self, state: SimState) -> None:
        """Restore a snapshot taken with :meth:`get_state` (same particle count or a fresh load)."""
        self.solver.load(state.x, state.v, state.C, state.F, frame=self.solver.HOME)
        for name, ts in state.tools.items():
            self.set_tool_state(name, ts)
        self.step_count = state.step

    # ------------------------------------------------------------------ differentiable rollout

    def particle_state(self, requires_grad: bool = False) -> ParticleState:
        """The current particle state as torch tensors (in the solver's precision)."""
        dtype = torch.float64 if self.solver.real.to_string() == "f64" else torch.float32
        arrs = [torch.from_numpy(a).to(dtype) for a in self.solver.read_frame(self.solver.HOME)]
        if requires_grad:
            arrs = [a.requires_grad_() for a in arrs]
        return ParticleState(*arrs)

    def rollout(self, actions: torch.Tensor, tools: dict | None = None, state: ParticleState | None = None,
                still: frozenset[str] = frozenset()) -> tuple[list[ParticleState], list[dict]]:
        """Differentiable open-loop rollout from the current state (the env itself does not move).

        Args:
            actions: (T, A) normalized actions (clipped to [-1, 1] inside, with straight-through
                gradients only inside the box).
            tools: start tool states name -> (pos (3,), quat (4,), aux (1,)) tensors; default the
                env's current tools (pass tensors with requires_grad for gradients w.r.t. them).
            state: start particle state; default the env's current state.
            still: tools whose actions are zero throughout (a skill's unused tools, as the
                trajectory optimiser passes them): while their start state needs no gradient,
                their poses skip autograd and their action entries get none; see
                :meth:`ToolRig.step`.

        Returns:
            states: T+1 ParticleStates (index 0 = start); tool_states: T+1 dicts like ``tools``.
        """
        if actions.ndim != 2 or actions.shape[1] != self.action_dim:
            raise ValueError(f"actions must be (T, {self.action_dim}), got {tuple(actions.shape)}")
        if not torch.isfinite(actions).all():
            raise ValueError("actions contain NaN or inf")
        if tools is None:
            tools = {k: tuple(torch.from_numpy(np.array(a)) for a in v) for k, v in self._tools.items()}
        tools = dict(tools)
        st = self.particle_state() if state is None else state
        states, tool_traj = [st], [tools]
        for t in range(actions.shape[0]):
            a = actions[t].to(torch.float64).clamp(-1.0, 1.0)
            col_pos, col_quat, tools = self.rig.step(tools, a, still)
            st = mpm_step(self.solver, st, col_pos, col_quat)
            states.append(st)
            tool_traj.append(tools)
        return states, tool_traj

    # ------------------------------------------------------------------ rendering

    @property
    def camera(self):
        """The task's observation camera (``render.Camera``)."""
        if self._camera is None:
            from diffskill_ros.render import Camera
            self._camera = Camera.from_config(self.task.camera)
        return self._camera

    def collider_views(self, pos: np.ndarray | None = None, quat: np.ndarray | None = None) -> list:
        """Colliders in the renderer's format (``render.ColliderView``), current poses by default."""
        from diffskill_ros.render import ColliderView
        if pos is None:
            pos, quat = self.collider_poses()
        return [ColliderView(c.name, c.kind, tuple(c.size), tuple(map(float, pos[i])), tuple(map(float, quat[i])))
                for i, c in enumerate(self.rig.colliders)]

    def render_snapshot(self, particles: np.ndarray, collider_pos: np.ndarray, collider_quat: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
        """Render stored particles (N, 3) with stored collider poses (K, 3), (K, 4) (e.g. a replay)."""
        return self._render(particles, self.collider_views(collider_pos, collider_quat))

    def _render(self, particles: np.ndarray, colliders: list) -> tuple[np.ndarray, np.ndarray]:
        if self._renderer is None:
            from diffskill_ros.render import Renderer
            self._renderer = Renderer(self.camera, self.profile.max_particles)
        return self._renderer.render(particles, colliders, self.task.physics.floor_height)

    def render(self) -> tuple[np.ndarray, np.ndarray]:
        """Observation: rgb uint8 (H, W, 3) and metric depth float32 (H, W) (NaN = no return)."""
        return self._render(self.particles(), self.collider_views())

    def goal_images(self) -> tuple[np.ndarray, np.ndarray]:
        """Render of the goal particles with the tools at their start poses."""
        if self._goal is None:
            raise RuntimeError("this episode has no goal")
        saved = self._tools
        self._tools = self.rig.initial_states(self._tool_overrides, numpy=True)
        try:
            views = self.collider_views()
        finally:
            self._tools = saved
        return self._render(self._goal, views)
