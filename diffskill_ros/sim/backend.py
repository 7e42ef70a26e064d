"""The only place that calls ``ti.init``: pick the backend and precision once per process.

Taichi keeps one global runtime; re-initialising destroys every field. So :func:`init_taichi`
is idempotent for the same settings and refuses different ones after the first call.
"""

from __future__ import annotations

import atexit
import multiprocessing.util
import os
import sys
from dataclasses import dataclass

import taichi as ti

ARCHS = {"cpu": "cpu", "cuda": "cuda", "vulkan": "vulkan", "gpu": "gpu"}


@dataclass(frozen=True)
class Backend:
    """Taichi runtime settings.

    Args:
        arch: 'cpu' (default), 'cuda', 'vulkan' or 'gpu' (best available).
        precision: 'f32' (default) or 'f64' (tests of gradients).
        threads: CPU threads; fixed because it is part of Taichi's offline-cache key.
        debug: Taichi debug mode (bounds checks), slow.
        torch_threads: torch intra-op threads in simulator processes. The simulator's torch work
            (tool kinematics, per-step losses) is many tiny tensors; with more than one thread,
            torch's OpenMP workers contend with Taichi's and a tool-kinematics step took 14 ms
            instead of 0.6 ms here. 0 leaves torch's setting alone.
        cfg_optimization: Taichi's control-flow-graph optimisation pass (store forwarding and
            dead-store elimination across the whole kernel). Off by default: on the simulator's
            large fused kernels it made cold compiles 2.5-3.5x slower (LiftSpread 66 -> 27 s,
            CutRearrange 84 -> 24 s, GatherTransport 94 -> 29 s, forward + backward) for no
            runtime gain that stood out of the noise (-4..+5% on 50-step rollouts; session 6).
    """

    arch: str = "cpu"
    precision: str = "f32"
    threads: int = 2
    debug: bool = False
    torch_threads: int = 1
    cfg_optimization: bool = False

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise ValueError(f"unknown Taichi arch {self.arch!r}; choose one of {sorted(ARCHS)}")
        if self.precision not in ("f32", "f64"):
            raise ValueError(f"precision must be 'f32' or 'f64', got {self.precision!r}")


_current: Backend | None = None


def default_backend() -> Backend:
    """Backend from the environment: DIFFSKILL_ARCH, DIFFSKILL_PRECISION, DIFFSKILL_THREADS,
    DIFFSKILL_TAICHI_DEBUG, DIFFSKILL_TORCH_THREADS, DIFFSKILL_TAICHI_CFG_OPT (1 = on)."""
    return Backend(
        arch=os.environ.get("DIFFSKILL_ARCH", "cpu"),
        precision=os.environ.get("DIFFSKILL_PRECISION", "f32"),
        threads=int(os.environ.get("DIFFSKILL_THREADS", "2")),
        debug=os.environ.get("DIFFSKILL_TAICHI_DEBUG", "0") == "1",
        torch_threads=int(os.environ.get("DIFFSKILL_TORCH_THREADS", "1")),
        cfg_optimization=os.environ.get("DIFFSKILL_TAICHI_CFG_OPT", "0") == "1",
    )


def init_taichi(backend: Backend | None = None) -> Backend:
    """Initialise Taichi once; return the active backend.

    Calling again with ``None`` or the same settings is a no-op. Asking for different settings
    after initialisation raises ``RuntimeError`` (it would silently destroy existing fields).
    """
    global _current
    if _current is not None:
        if backend is not None and backend != _current:
            raise RuntimeError(f"Taichi already initialised with {_current}; cannot switch to {backend}")
        return _current
    backend = backend or default_backend()
    arch = getattr(ti, ARCHS[backend.arch])
    kwargs = dict(
        arch=arch,
        default_fp=ti.f64 if backend.precision == "f64" else ti.f32,
        debug=backend.debug,
        offline_cache=True,
        cfg_optimization=backend.cfg_optimization,
        log_level=ti.WARN,
    )
    if backend.arch == "cpu":
        kwargs["cpu_max_num_threads"] = backend.threads
    cache = os.environ.get("DIFFSKILL_TAICHI_CACHE")
    if cache:
        kwargs["offline_cache_file_path"] = cache
    ti.init(**kwargs)
    atexit.register(_write_offline_cache)
    # multiprocessing children (the demo generator's pool) leave through os._exit, which skips
    # atexit; their exit still runs multiprocessing's finalisers.
    multiprocessing.util.Finalize(None, _write_offline_cache, exitpriority=0)
    if backend.torch_threads > 0:
        import torch
        torch.set_num_threads(backend.torch_threads)
    _current = backend
    return backend


def _write_offline_cache() -> None:
    """Finalise Taichi at interpreter exit, which writes its offline cache to disk.

    Taichi 1.7.4 writes the cache only when its program is finalised (``ti.reset()``), and at a
    plain interpreter exit that did not happen once a simulator had rendered: every process then
    recompiled from scratch (a LiftSpread/tiny sim_node start: 36 s cold, 3.8 s cached here).
    Runs on a normal exit and after Ctrl-C (also in multiprocessing workers), not after SIGKILL.
    """
    global _current
    if _current is None:
        return
    try:
        ti.reset()
    except Exception as exc:  # noqa: BLE001 - exiting anyway; a lost cache only costs time
        print(f"diffskill_ros: could not write Taichi's offline cache: {exc}", file=sys.stderr, flush=True)
    _current = None


def current_backend() -> Backend | None:
    """The active backend, or None before :func:`init_taichi`."""
    return _current


def real_dtype():
    """The Taichi float type of the active backend (f32 or f64)."""
    if _current is None:
        raise RuntimeError("call init_taichi() first")
    return ti.f64 if _current.precision == "f64" else ti.f32
