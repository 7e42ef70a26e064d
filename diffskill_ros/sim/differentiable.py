"""Bridge from the Taichi MPM solver to torch autograd, checkpointed per action step.

:class:`MPMStep` is one action step (S substeps) as a ``torch.autograd.Function``. Autograd
saves only its inputs (the particle state at the step's start and the collider poses), so a
T-step rollout holds T checkpoints: memory O(T x N), not O(T x S x N). Backward reloads the
checkpoint, recomputes the S substeps into the solver's substep tape, and runs the adjoints.

The solver is single-tape: run the backward of one rollout before starting the next forward
that needs gradients (the usual optimize loop does exactly that).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from diffskill_ros.sim.mpm import MPMSolver, SimulationDiverged


def _np(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().numpy())


class MPMStep(torch.autograd.Function):
    """(x, v, C, F, col_pos, col_quat) at a step's start -> (x, v, C, F) at its end.

    Shapes: x, v (N, 3); C, F (N, 3, 3); col_pos (S+1, K, 3); col_quat (S+1, K, 4).
    """

    @staticmethod
    def forward(ctx, solver: MPMSolver, x, v, C, F, col_pos, col_quat):  # noqa: D102
        # The solver may be shared with other envs: use our particle count, then restore theirs.
        n_owner, solver.n = solver.n, x.shape[0]
        try:
            solver.write_frame(0, _np(x), _np(v), _np(C), _np(F))
            bad, vmax = solver.advance(_np(col_pos), _np(col_quat))
            # The same test as DoughEnv.step: an optimiser must not find actions that replay fails on.
            if bad or vmax > solver.speed_limit:
                raise SimulationDiverged(f"a differentiable step diverged: {bad} non-finite particles, max speed "
                                         f"{vmax:.3g} m/s (limit {solver.speed_limit:.3g})")
            out = solver.read_frame(solver.S)
        finally:
            solver.n = n_owner
        ctx.solver = solver
        ctx.save_for_backward(x, v, C, F, col_pos, col_quat)
        return tuple(torch.from_numpy(a).to(x.dtype) for a in out)

    @staticmethod
    def backward(ctx, gx, gv, gC, gF):  # noqa: D102
        solver: MPMSolver = ctx.solver
        x, v, C, F, col_pos, col_quat = ctx.saved_tensors
        n_owner, solver.n = solver.n, x.shape[0]
        try:
            solver.write_frame(0, _np(x), _np(v), _np(C), _np(F))
            solver.advance(_np(col_pos), _np(col_quat))  # recompute the substep tape of this action step
            solver.zero_grads()
            zeros = lambda g, like: torch.zeros_like(like) if g is None else g  # noqa: E731
            solver.write_grad(solver.S, _np(zeros(gx, x)), _np(zeros(gv, v)), _np(zeros(gC, C)), _np(zeros(gF, F)))
            solver.run_grad()
            g0 = solver.read_grad(0)
            gpos, gquat = solver.collider_grads()
        finally:
            solver.n = n_owner
        out = [torch.from_numpy(a).to(x.dtype) for a in g0]
        return (None, *out, torch.from_numpy(np.ascontiguousarray(gpos)).to(col_pos.dtype),
                torch.from_numpy(np.ascontiguousarray(gquat)).to(col_quat.dtype))


@dataclass
class ParticleState:
    """Differentiable particle state: x, v (N, 3), C, F (N, 3, 3) torch tensors."""

    x: torch.Tensor
    v: torch.Tensor
    C: torch.Tensor
    F: torch.Tensor


def mpm_step(solver: MPMSolver, state: ParticleState, col_pos: torch.Tensor, col_quat: torch.Tensor) -> ParticleState:
    """One differentiable action step; see :class:`MPMStep`."""
    dtype = state.x.dtype
    out = MPMStep.apply(solver, state.x, state.v, state.C, state.F, col_pos.to(dtype), col_quat.to(dtype))
    return ParticleState(*out)
