"""Launch compiled Taichi kernels without Taichi's per-call Python argument handling.

Taichi 1.7.4 spends 30-170 us of Python on every kernel launch on this 2-core CPU: it rebuilds
the template key of every argument (for a ``data_oriented`` method, ``self`` too), marshals each
argument through several dispatch layers and looks the kernel up in its compile cache. The
simulator's own kernels are small: a backward action step launches 2S+1 adjoint kernels
(S = 10-19 substeps) plus the state and gradient transfers, and that Python overhead was 10-15% of
the backward. :class:`FastLaunch` takes the normal path on its first call (which compiles, or
loads from the offline cache), keeps the compiled kernel, and afterwards fills the launch context
directly: ~5 us a launch (measured: 63-169 us normal, 5-9 us this way, empty kernel).

It relies on Taichi internals (``Kernel.ensure_compiled``, ``compiled_kernels``,
``make_launch_context``, ``Program.compile_kernel`` / ``launch_kernel``), stable within the pinned
taichi==1.7.4. Anything it does not recognise at the first call (another Taichi, an argument kind
other than int/float scalars and numpy arrays) makes it fall back to the normal call for good, and
a numpy argument whose dtype, rank or layout differs from the first call's takes the normal call
for that launch. ``DIFFSKILL_FAST_LAUNCH=0`` (or :data:`ENABLED` = False) turns it off; the tests
check that both paths give bitwise-equal results.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from taichi.lang import impl
from taichi.lang.matrix import MatrixType
from taichi.types import ndarray_type, primitive_types
from taichi.types.annotations import template

#: Global switch (read on every call, so tests can flip it).
ENABLED = os.environ.get("DIFFSKILL_FAST_LAUNCH", "1") != "0"

_INT, _FLOAT, _ARRAY = 0, 1, 2


class FastLaunch:
    """A Taichi kernel (plain or ``data_oriented`` method) with its template arguments bound.

    Args:
        kernel: the kernel, e.g. ``solver.particle_grad`` (a bound class kernel) or a module kernel.
        *templates: ``ti.template()`` arguments that follow ``self``, fixed for every call (fields).

    Calling it with the remaining (runtime) arguments launches the kernel and returns its result.
    """

    def __init__(self, kernel, *templates):
        self._kernel = kernel
        self._templates = templates
        self._prepared = False
        self._fast = False
        self._ret_floats = 0

    def __call__(self, *args):
        if not (ENABLED and self._fast):
            out = self._kernel(*self._templates, *args)
            if ENABLED and not self._prepared:
                self._prepare(args)
            return out
        ctx = self._t_kernel.make_launch_context()
        for i, (kind, spec, a) in enumerate(zip(self._kinds, self._specs, args)):
            if kind == _INT:
                ctx.set_arg_int((i,), int(a))
            elif kind == _FLOAT:
                ctx.set_arg_float((i,), float(a))
            else:
                if not (isinstance(a, np.ndarray) and (a.dtype, a.ndim) == spec and a.flags.c_contiguous):
                    return self._kernel(*self._templates, *args)  # another specialisation
                ctx.set_arg_external_array_with_shape((i,), int(a.ctypes.data), a.nbytes, a.shape, 0)
        self._prog.launch_kernel(self._ckd, ctx)
        if self._ret is None:
            return None
        impl.get_runtime().sync()
        if self._ret_floats:
            # A float vector, read entry by entry: Taichi's Matrix construction costs ~25 us here.
            return tuple(ctx.get_struct_ret_float((0, i)) for i in range(self._ret_floats))
        return self._primal.construct_kernel_ret(ctx, self._ret, (0,))

    def _prepare(self, args: tuple[Any, ...]) -> None:
        """After the first (normal) call: keep the compiled kernel, or stay on the normal path."""
        self._prepared = True
        try:
            primal = self._kernel._primal
            owner = getattr(self._kernel, "_kernel_owner", None)
            lead = () if owner is None or getattr(self._kernel, "_is_staticmethod", False) else (owner,)
            full = lead + tuple(self._templates) + tuple(args)
            annotations = [a.annotation for a in primal.arguments]
            if len(annotations) != len(full):
                return
            n_lead = len(lead) + len(self._templates)
            if not all(isinstance(a, template) for a in annotations[:n_lead]):
                return
            kinds, specs = [], []
            for anno, a in zip(annotations[n_lead:], args):
                if isinstance(anno, ndarray_type.NdarrayType):
                    # Only scalar-element arrays: vector/matrix elements change the shape passed.
                    if not isinstance(a, np.ndarray) or (anno.dtype is not None and
                                                         id(anno.dtype) not in primitive_types.type_ids):
                        return
                    kinds.append(_ARRAY)
                    specs.append((a.dtype, a.ndim))  # what the compiled specialisation expects
                elif anno in primitive_types.integer_types and isinstance(a, (int, np.integer)):
                    kinds.append(_INT)
                    specs.append(None)
                elif anno in primitive_types.real_types and isinstance(a, (float, int, np.floating)):
                    kinds.append(_FLOAT)
                    specs.append(None)
                else:
                    return
            ret = primal.return_type
            if ret is not None and len(ret) != 1:
                return
            key = primal.ensure_compiled(*full)
            self._t_kernel = primal.compiled_kernels[key]
            prog = impl.get_runtime().prog
            self._ckd = prog.compile_kernel(prog.config(), prog.get_device_caps(), self._t_kernel)
            self._prog, self._primal = prog, primal
            self._kinds, self._specs = tuple(kinds), tuple(specs)
            self._ret = None if ret is None else ret[0]
            # Entries of a float vector return (MPMSolver.advance's diagnostics), else 0.
            self._ret_floats = (self._ret.n if isinstance(self._ret, MatrixType) and self._ret.ndim == 1
                                and self._ret.dtype in primitive_types.real_types else 0)
            self._fast = True
        except (AttributeError, TypeError, KeyError):  # another Taichi version: keep the normal path
            self._fast = False
