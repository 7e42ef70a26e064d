"""Seeded, versioned (initial state, goal) generators: one configuration per (task, split, index, seed).

A :class:`Configuration` is a pure function of ``(task, split, index, seed, profile)``: the random
stream is ``np.random.default_rng([seed, task_id, split_id, index])`` with fixed integer ids, so the
same arguments always give bitwise-identical arrays, and the fixed splits (sizes in the task YAML's
``generator.splits``, e.g. train 1000 / val 100 / test 50) draw from disjoint streams. Parameters
are drawn uniformly over the original's ranges (continuous, not its linspace grids), so two
configurations of different splits never coincide.

Each task's YAML ``generator:`` mapping holds every parameter (all keys required, unknown keys
rejected); ``kind`` picks the generator family:

- ``liftspread`` (LiftSpread, Lift, Spread): kinds ``board_sphere``, ``spatula_sphere`` (inits)
  and ``board_sphere``, ``flat_box`` (goals); the rolling pin's start is randomised per
  configuration (``tool_overrides['rolling_pin']``).
- ``gather_transport``: inits ``scatter``, ``gathered``; goals ``gathered``, ``board_sphere``.
  ``gathered`` comes from a registered *gather backend* (:func:`register_gather_backend`); the
  built-in ``'proxy'`` is geometric (see :func:`gather_proxy`). A simulated backend (DoughEnv +
  the original's scripted gripper) can be registered under ``'simulated'`` and selected in the YAML.
- ``cut_rearrange``: one drawn cut gives the stages ``uncut``, ``cut``, ``one_moved``,
  ``both_moved``; a configuration pairs two of them (init earlier than goal).

Every configuration is validated before it is returned: all particles inside the task's grid
domain (the wall bands excluded, above the floor), none inside any tool at its start pose (SDF > 0,
the gripper as its two finger boxes), and at most ``profile.max_particles`` particles (else
``ValueError``). An invalid draw is redrawn from the same stream (deterministic), up to
``MAX_ATTEMPTS`` times.
"""

from __future__ import annotations

import copy
import math
import zlib
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from diffskill_ros.config import PROFILES, Resolution, SimProfile, TaskConfig, ToolSpec, resolve
from diffskill_ros.tasks import shapes

#: Fixed integer ids of the tasks and splits in the seed sequence (never Python's salted hash()).
TASK_IDS = {"LiftSpread": 0, "GatherTransport": 1, "CutRearrange": 2, "Lift": 3, "Spread": 4}
SPLIT_IDS = {"train": 0, "val": 1, "test": 2}
SPLITS = tuple(SPLIT_IDS)
#: Redraws of one configuration before giving up.
MAX_ATTEMPTS = 50

_COMMON_KEYS = {"kind", "version", "clearance", "sampling", "particles_by_profile", "splits", "pairs"}
_KEYS = {
    "liftspread": _COMMON_KEYS | {"same_radius", "sphere_radius", "board_sphere_x", "board_sphere_init_x", "flat_width",
                                  "flat_thickness", "flat_depth", "flat_x", "roller_x_shift", "roller_height"},
    "gather_transport": _COMMON_KEYS | {"scatter_xz_lo", "scatter_xz_hi", "scatter_height", "n_seeds",
                                        "copies_per_seed", "copies_per_seed_by_profile", "sigma", "y_noise_scale",
                                        "seed_volume", "gathered", "mound_aspect", "sphere_radius", "board_sphere_x"},
    "cut_rearrange": _COMMON_KEYS | {"dough_length", "dough_height", "dough_depth", "dough_center_xz", "cut_x",
                                     "slide", "target_x", "target_z_offset", "target_min_separation"},
}
_KINDS = {
    "liftspread": ({"board_sphere", "spatula_sphere"}, {"board_sphere", "flat_box"}),
    "gather_transport": ({"scatter", "gathered"}, {"gathered", "board_sphere"}),
    "cut_rearrange": ({"uncut", "cut", "one_moved"}, {"cut", "one_moved", "both_moved"}),
}
_CR_STAGES = ("uncut", "cut", "one_moved", "both_moved")


#: Separator of a configuration's ``stage``: ``'<init kind>-><goal kind>'``.
STAGE_SEP = "->"


def initial_stage(stage: str) -> str:
    """The init kind of a ``stage`` string (``'uncut->cut'`` -> ``'uncut'``)."""
    return stage.split(STAGE_SEP)[0]


@dataclass(frozen=True, eq=False)
class Configuration:
    """One (initial state, goal) pair.

    Args:
        task: task name.
        split: 'train', 'val' or 'test'.
        index: index within the split.
        seed: the global seed it was drawn with.
        init_particles: (N, 3) float32 initial dough particles, simulator frame, metres (read-only).
        goal_particles: (M, 3) float32 goal dough particles, metres (read-only).
        tool_overrides: tool name -> start position (3,) float64 metres replacing ``init_pos``.
        stage: ``'<init kind>-><goal kind>'``, e.g. ``'spatula_sphere->flat_box'``.
        num_stages: number of skills the pair needs (0 if init and goal are the same kind).
        generator_version: ``'<kind>-<version>'`` of the generator that made it.
        params: the drawn parameters (floats/strings), for provenance.
    """

    task: str
    split: str
    index: int
    seed: int
    init_particles: np.ndarray
    goal_particles: np.ndarray
    tool_overrides: Mapping[str, np.ndarray] = field(default_factory=dict)
    stage: str = ""
    num_stages: int = 0
    generator_version: str = ""
    params: Mapping[str, Any] = field(default_factory=dict)

    def tool_init_pos(self, tool: ToolSpec) -> np.ndarray:
        """Start position (3,) of ``tool`` in this configuration (override or the spec's init_pos)."""
        return np.asarray(self.tool_overrides.get(tool.name, tool.init_pos), np.float64)

    def content_sha256(self) -> str:
        """SHA-256 (16 hex) of what an episode or a demo sees of this configuration: the init and
        goal particles, the tools' start overrides and the stage (``data.trajectory.content_digest``
        of them). Generator parameters that leave these alone leave it alone."""
        from diffskill_ros.data.trajectory import content_digest
        arrays = {"init": self.init_particles, "goal": self.goal_particles,
                  "stage": np.frombuffer(str(self.stage).encode(), np.uint8),
                  **{f"tool/{k}": np.asarray(v, np.float64) for k, v in self.tool_overrides.items()}}
        return content_digest(arrays)[:16]


# ----------------------------------------------------------------------------- public API

def split_size(task: TaskConfig, split: str) -> int:
    """Number of configurations of ``split`` for ``task`` (from the YAML ``generator.splits``)."""
    p = _params(task)
    if split not in SPLIT_IDS:
        raise ValueError(f"unknown split {split!r}; splits: {SPLITS}")
    return int(p["splits"][split])


def make_configuration(task: TaskConfig, split: str, index: int, seed: int = 0,
                       profile: str | SimProfile = "cpu", goal_stage: str | None = None) -> Configuration:
    """Generate configuration ``index`` of ``split`` for ``task``.

    Args:
        task: the task config (its ``generator`` mapping holds the parameters).
        split: 'train', 'val' or 'test'.
        index: 0 <= index < split_size(task, split).
        seed: global seed (different seeds give different datasets).
        profile: simulation profile (name or object): sets the particle density and capacity.
        goal_stage: a later stage of the same drawn scene as the goal instead of the drawn one
            (CutRearrange only, whose generator draws every stage of a scene whatever the pair, so
            the init is the configuration's own): e.g. the cut dough of an uncut -> cut
            configuration toward its one_moved goal, where a plan's first gripper skill aims
            after the knife. None = the drawn pair.

    Returns:
        A validated :class:`Configuration`.

    Raises:
        ValueError: unknown split, index out of range, bad generator parameters, or more particles
            than ``profile.max_particles``.
        RuntimeError: no valid draw within MAX_ATTEMPTS.
    """
    prof = PROFILES[profile] if isinstance(profile, str) else profile
    p = _params(task)
    n = split_size(task, split)
    if not (0 <= int(index) < n):
        raise ValueError(f"index {index} out of range for split {split!r} of size {n}")
    res = resolve(prof, task.physics)
    ctx = _Context(task, prof, res, p)
    rng = np.random.default_rng([int(seed), _task_id(task.name), SPLIT_IDS[split], int(index)])
    pairs = p["pairs"][split]
    if goal_stage is not None and p["kind"] != "cut_rearrange":
        raise ValueError(f"goal_stage: {task.name}'s generator draws its goal by the pair; only CutRearrange's "
                         f"draws every stage of one scene")
    if goal_stage is not None and goal_stage not in _CR_STAGES:
        raise ValueError(f"goal_stage {goal_stage!r} is not a stage of {task.name} ({list(_CR_STAGES)})")
    problems: list[str] = []
    for _ in range(MAX_ATTEMPTS):
        init_kind, goal_kind = pairs[int(rng.integers(len(pairs)))]
        if goal_stage is not None:
            if _CR_STAGES.index(goal_stage) <= _CR_STAGES.index(init_kind):
                raise ValueError(f"{task.name} {split}[{index}] starts at {init_kind!r}: goal_stage "
                                 f"{goal_stage!r} is not a later stage")
            goal_kind = goal_stage
        draw = _GENERATORS[p["kind"]](ctx, rng, init_kind, goal_kind)
        for name, arr in (("init", draw.init), ("goal", draw.goal)):
            if len(arr) > prof.max_particles:
                raise ValueError(f"{task.name} {split}[{index}]: {name} has {len(arr)} particles > "
                                 f"profile {prof.name!r} max_particles {prof.max_particles}")
        init = np.ascontiguousarray(draw.init, dtype=np.float32)
        goal = np.ascontiguousarray(draw.goal, dtype=np.float32)
        overrides = {k: np.asarray(v, np.float64) for k, v in draw.overrides.items()}
        problems = validate_particles(task, init, prof, overrides, label="init") + \
            validate_particles(task, goal, prof, overrides, label="goal")
        if not problems:
            for a in (init, goal, *overrides.values()):
                a.setflags(write=False)
            return Configuration(
                task=task.name, split=split, index=int(index), seed=int(seed), init_particles=init,
                goal_particles=goal, tool_overrides=overrides, stage=f"{init_kind}{STAGE_SEP}{goal_kind}",
                num_stages=draw.num_stages, generator_version=f"{p['kind']}-{p['version']}", params=draw.params)
    raise RuntimeError(f"{task.name} {split}[{index}]: no valid configuration in {MAX_ATTEMPTS} draws; "
                       f"last problems: {problems}")


def split_stages(task: TaskConfig, split: str) -> list[str]:
    """The stages (``'<init kind>-><goal kind>'``) that ``split``'s configurations are drawn from."""
    split_size(task, split)  # checks the split's name
    return [f"{a}{STAGE_SEP}{b}" for a, b in _params(task)["pairs"][split]]


def stage_matches(stage: str, pattern: str) -> bool:
    """Whether ``stage`` is ``pattern``, or starts at it when ``pattern`` is an init kind alone."""
    return stage == pattern or (STAGE_SEP not in pattern and initial_stage(stage) == pattern)


def indices_with_stages(task: TaskConfig, split: str, stages, n: int, start: int = 0, seed: int = 0,
                        profile: str | SimProfile = "cpu") -> list[int]:
    """The first ``n`` indices from ``start`` of ``split`` whose configuration's stage matches one of
    ``stages`` (:func:`stage_matches`; e.g. ``['board_sphere->flat_box']`` or ``['spatula_sphere']``).

    Each candidate configuration is generated to read its stage (~5 ms each for LiftSpread).

    Raises:
        ValueError: a pattern matches none of the split's stages, or the split ends before ``n``.
    """
    stages = list(stages)
    known = split_stages(task, split)
    bad = [s for s in stages if not any(stage_matches(k, s) for k in known)]
    if bad:
        raise ValueError(f"{task.name} {split}: no configuration has stage {bad}; its stages: {known} "
                         f"(or an init kind alone)")
    out: list[int] = []
    for i in range(int(start), split_size(task, split)):
        if len(out) >= n:
            break
        if any(stage_matches(make_configuration(task, split, i, seed, profile).stage, s) for s in stages):
            out.append(i)
    if len(out) < n:
        raise ValueError(f"{task.name} {split}: only {len(out)} configurations from index {start} have stage "
                         f"{stages}; asked for {n}")
    return out


def eval_configurations(task: TaskConfig, n: int | None = None, seed: int = 0,
                        profile: str | SimProfile = "cpu") -> list[Configuration]:
    """The first ``n`` configurations of the fixed test split (all of it if ``n`` is None)."""
    size = split_size(task, "test")
    n = size if n is None else int(n)
    if n > size:
        raise ValueError(f"asked for {n} eval configurations; the test split of {task.name} has {size}")
    return [make_configuration(task, "test", i, seed, profile) for i in range(n)]


def domain_bounds(task: TaskConfig, profile: str | SimProfile = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Box (lo, hi) (3,) metres where particles may be: the grid minus its wall bands, above the floor."""
    prof = PROFILES[profile] if isinstance(profile, str) else profile
    res = resolve(prof, task.physics)
    ph = task.physics
    origin = np.asarray(res.grid_origin, np.float64)
    top = origin + (np.asarray(res.grid_shape) - 1) * res.dx
    m = ph.wall_margin
    lo = origin + m
    hi = top - m
    lo[1] = max(ph.floor_height, origin[1] + ph.particle_lower_bound_cells * res.dx)
    return lo, hi


def tool_colliders_numpy(tool: ToolSpec, pos=None, quat=None, gap: float | None = None) -> list[tuple[int, tuple, np.ndarray, np.ndarray]]:
    """Colliders (kind, size4, pos (3,), quat (4,)) of a tool at a pose (default: its start pose).

    The gripper is two BOX fingers at ``pos +- R(quat) (0, 0, gap / 2)``; the others are one collider.
    """
    from diffskill_ros.sim.geometry import collider_parts
    from diffskill_ros.sim.sdf import quat_to_matrix

    pos = np.asarray(tool.init_pos if pos is None else pos, np.float64)
    quat = np.asarray(tool.init_quat if quat is None else quat, np.float64)
    half_gap = 0.5 * (tool.gap[0] if gap is None else gap) if tool.shape == "gripper" else 0.0
    axis = quat_to_matrix(quat)[:, 2]
    return [(c.kind, c.size, pos + c.finger * half_gap * axis, quat) for c in collider_parts(tool)]


def validate_particles(task: TaskConfig, x: np.ndarray, profile: str | SimProfile = "cpu",
                       tool_overrides: Mapping[str, Any] | None = None, label: str = "particles") -> list[str]:
    """Problems of a particle set (empty list if valid): domain, tool penetration, capacity, finiteness.

    Args:
        task: the task.
        x: (N, 3) particles, metres.
        profile: the simulation profile.
        tool_overrides: tool name -> start position replacing ``init_pos``.
        label: prefix of the messages.
    """
    from diffskill_ros.sim.sdf import sdf_numpy

    prof = PROFILES[profile] if isinstance(profile, str) else profile
    x = np.asarray(x, np.float64)
    out: list[str] = []
    if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
        return [f"{label}: expected a non-empty (N, 3) array, got shape {x.shape}"]
    if not np.all(np.isfinite(x)):
        return [f"{label}: non-finite positions"]
    if len(x) > prof.max_particles:
        out.append(f"{label}: {len(x)} particles > max_particles {prof.max_particles}")
    lo, hi = domain_bounds(task, prof)
    bad = np.any((x < lo) | (x > hi), axis=1)
    if bad.any():
        out.append(f"{label}: {int(bad.sum())} particles outside the domain [{lo.round(4)}, {hi.round(4)}] "
                   f"(min {x.min(0).round(4)}, max {x.max(0).round(4)})")
    overrides = tool_overrides or {}
    for tool in task.tools:
        for kind, size, pos, quat in tool_colliders_numpy(tool, overrides.get(tool.name)):
            d = sdf_numpy(kind, size, pos, quat, x)
            if (d <= 0).any():
                out.append(f"{label}: {int((d <= 0).sum())} particles inside tool {tool.name!r} (min sdf {d.min():.4f})")
                break
    return out


# ----------------------------------------------------------------------------- gather backends

GatherFn = Callable[["_Context", np.random.Generator, np.ndarray, float], np.ndarray]
_GATHER_BACKENDS: dict[str, GatherFn] = {}


def register_gather_backend(name: str, fn: GatherFn) -> None:
    """Register how GatherTransport's 'gathered' state is made from a scatter.

    ``fn(ctx, rng, scatter (N, 3), volume_m3) -> (N', 3)``; ``ctx`` exposes ``task``, ``profile``,
    ``res`` (Resolution), ``params`` (the YAML generator mapping), ``floor`` and ``clearance``. A
    simulated backend would reset a DoughEnv to the scatter and replay the original's scripted
    gripper (gap action +1 for 15 steps then -1 for 10 (even i), or +1 for 10 steps (odd i);
    re-pose it rotated 90 degrees about y; +1 for 15 steps then -1 for 10), returning the particles. Select it with
    ``generator.gathered: <name>`` in the YAML (which also bumps the configurations it produces).
    """
    _GATHER_BACKENDS[name] = fn


def gather_proxy(ctx: "_Context", rng: np.random.Generator, scatter: np.ndarray, volume: float) -> np.ndarray:
    """Geometric proxy of the gathered dough: a compact dome with the scatter's volume and particles.

    The dome (half ellipsoid, height / radius = ``mound_aspect``) stands ``clearance`` above the
    floor (which lies above GatherTransport's spatula top), centred under the gripper's start (x, z)
    about which the scripted gripper closes. It holds as many particles as the scatter, so the
    'gathered' init has the scatter's mass.
    """
    p = ctx.params
    grip = ctx.task.tool("gripper")
    aspect = float(p["mound_aspect"])
    radius = (volume / (2.0 / 3.0 * math.pi * aspect)) ** (1.0 / 3.0)
    base = np.array([grip.init_pos[0], ctx.rest_height(grip.init_pos[0], grip.init_pos[2]) + ctx.clearance,
                     grip.init_pos[2]])
    return shapes.sample_dome(rng, base, radius, aspect * radius, n=len(scatter), method=p["sampling"])


register_gather_backend("proxy", gather_proxy)


# ----------------------------------------------------------------------------- internals

@dataclass
class _Draw:
    init: np.ndarray
    goal: np.ndarray
    overrides: dict[str, np.ndarray]
    num_stages: int
    params: dict[str, Any]


class _Context:
    """Per-call geometry: floor, resting surfaces, density, sampling settings."""

    def __init__(self, task: TaskConfig, profile: SimProfile, res: Resolution, params: Mapping[str, Any]):
        self.task, self.profile, self.res, self.params = task, profile, res, params
        self.floor = float(task.physics.floor_height)
        self.clearance = float(params["clearance"])
        self.method = str(params["sampling"])
        explicit = params["particles_by_profile"].get(profile.name)
        self.n_explicit = None if explicit is None else int(explicit)

    def top(self, name: str) -> float:
        """y of the top face of a (box) tool at its start pose, metres."""
        t = self.task.tool(name)
        return float(t.init_pos[1] + t.size[1])

    def rest_height(self, x: float, z: float) -> float:
        """y of the highest resting surface (floor, or a static/box tool top covering (x, z)), metres."""
        y = self.floor
        for t in self.task.tools:
            if t.shape == "box" and abs(x - t.init_pos[0]) <= t.size[0] and abs(z - t.init_pos[2]) <= t.size[2]:
                y = max(y, float(t.init_pos[1] + t.size[1]))
        return y

    def sample(self, rng: np.random.Generator, sampler: Callable[..., np.ndarray], *args) -> np.ndarray:
        """``sampler(rng, *args, n=..., density=..., method=...)`` at this task's count and method.

        'mirrored' samples from a copy of ``rng`` and advances ``rng`` itself by the jittered draw
        it replaces, so every later draw (goal positions, the pin's start) is the jittered
        version's: the configurations differ from version 2's in their particles' sampling only.
        """
        kw = dict(n=self.n_explicit, density=self.res.particle_density)
        if self.method != "mirrored":
            return sampler(rng, *args, method=self.method, **kw)
        twin = copy.deepcopy(rng)
        sampler(rng, *args, method="jittered", **kw)
        return sampler(twin, *args, method="mirrored", **kw)

    def sphere_on(self, rng: np.random.Generator, x: float, z: float, r: float) -> np.ndarray:
        y = self.rest_height(x, z) + self.clearance + r
        return self.sample(rng, shapes.sample_sphere, (x, y, z), r)


def _u(rng: np.random.Generator, lo_hi) -> float:
    lo, hi = (float(v) for v in lo_hi)
    return float(lo + (hi - lo) * rng.random())


def _task_id(name: str) -> int:
    return TASK_IDS.get(name, zlib.crc32(name.encode()) + len(TASK_IDS))


def _params(task: TaskConfig) -> Mapping[str, Any]:
    p = task.generator
    kind = p.get("kind")
    if kind not in _KEYS:
        raise ValueError(f"task {task.name}: generator.kind must be one of {sorted(_KEYS)}, got {kind!r}")
    missing, unknown = _KEYS[kind] - set(p), set(p) - _KEYS[kind]
    if missing or unknown:
        raise ValueError(f"task {task.name}: generator keys missing {sorted(missing)}, unknown {sorted(unknown)}")
    if set(p["splits"]) != set(SPLITS) or set(p["pairs"]) != set(SPLITS):
        raise ValueError(f"task {task.name}: generator.splits and .pairs need exactly {SPLITS}")
    inits, goals = _KINDS[kind]
    for split, pairs in p["pairs"].items():
        if not pairs:
            raise ValueError(f"task {task.name}: no pairs for split {split}")
        for pair in pairs:
            if len(pair) != 2 or pair[0] not in inits or pair[1] not in goals:
                raise ValueError(f"task {task.name}: bad {split} pair {pair}; inits {sorted(inits)}, goals {sorted(goals)}")
            if kind == "cut_rearrange" and _CR_STAGES.index(pair[0]) >= _CR_STAGES.index(pair[1]):
                raise ValueError(f"task {task.name}: pair {pair} goes backwards")
    if p["sampling"] not in ("jittered", "uniform", "mirrored"):
        raise ValueError(f"task {task.name}: sampling must be 'jittered', 'uniform' or 'mirrored'")
    if p["sampling"] == "mirrored" and kind != "liftspread":
        raise ValueError(f"task {task.name}: sampling 'mirrored' needs shapes symmetric in z (the liftspread "
                         f"generator's spheres and boxes), not {kind!r}'s")
    if kind == "gather_transport" and p["gathered"] == "simulated" and "simulated" not in _GATHER_BACKENDS:
        import diffskill_ros.tasks.gather_sim  # noqa: F401  (registers itself; needs the simulator)
    if kind == "gather_transport" and p["gathered"] not in _GATHER_BACKENDS:
        raise ValueError(f"task {task.name}: gather backend {p['gathered']!r} not registered; "
                         f"registered: {sorted(_GATHER_BACKENDS)}")
    return p


# ------------------------------------------------------------------ liftspread (LiftSpread, Lift, Spread)

def _gen_liftspread(ctx: _Context, rng: np.random.Generator, init_kind: str, goal_kind: str) -> _Draw:
    p, task = ctx.params, ctx.task
    board, spatula, pin = task.tool("board"), task.tool("spatula"), task.tool("rolling_pin")
    board_top = ctx.top("board")
    r0 = _u(rng, p["sphere_radius"])
    params: dict[str, Any] = {"r_init": r0}
    if init_kind == "board_sphere":
        # Its own range: the pin's demos start here, and the spatula deposits the dough wider
        # than its board_sphere goals (lift_spread.yaml).
        x0 = _u(rng, p["board_sphere_init_x"])
        init = ctx.sphere_on(rng, x0, board.init_pos[2], r0)
    else:  # spatula_sphere: centred on the spatula
        x0 = float(spatula.init_pos[0])
        init = ctx.sphere_on(rng, x0, spatula.init_pos[2], r0)
    params["x_init"] = x0
    if goal_kind == "board_sphere":
        r1 = r0 if p["same_radius"] else _u(rng, p["sphere_radius"])
        x1 = _u(rng, p["board_sphere_x"])
        goal = ctx.sphere_on(rng, x1, board.init_pos[2], r1)
        params.update(r_goal=r1, x_goal=x1)
    else:  # flat_box on the board
        w, h = _u(rng, p["flat_width"]), _u(rng, p["flat_thickness"])
        x1 = _u(rng, p["flat_x"])
        size = (w, h, float(p["flat_depth"]))
        centre = (x1, board_top + ctx.clearance + 0.5 * h, board.init_pos[2])
        goal = ctx.sample(rng, shapes.sample_box, centre, size)
        params.update(flat_size=size, x_goal=x1)
    # Rolling-pin start: the original's x shift and height above min_y = 2 r + 0.1 (the top of the
    # init sphere had it been on the board, in the original's placement). Ours: the same in our
    # placement, raised to the goal's top if that is higher, so the pin at its start pose clears
    # the goal too (goal images are rendered with the tools at their start poses).
    goal_height = 2.0 * params["r_goal"] if goal_kind == "board_sphere" else params["flat_size"][1]
    min_y = max(2.0 * r0, goal_height) + board_top + ctx.clearance
    pin_pos = np.array([pin.init_pos[0] + _u(rng, p["roller_x_shift"]), min_y + _u(rng, p["roller_height"]),
                        pin.init_pos[2]])
    params["pin_pos"] = tuple(float(v) for v in pin_pos)
    stages = {("board_sphere", "board_sphere"): 0, ("board_sphere", "flat_box"): 1,
              ("spatula_sphere", "board_sphere"): 1, ("spatula_sphere", "flat_box"): 2}[(init_kind, goal_kind)]
    return _Draw(init, goal, {"rolling_pin": pin_pos}, stages, params)


# ------------------------------------------------------------------ gather_transport

def _gen_gather_transport(ctx: _Context, rng: np.random.Generator, init_kind: str, goal_kind: str) -> _Draw:
    p, task = ctx.params, ctx.task
    board = task.tool("board")
    y0 = ctx.floor + ctx.clearance
    hy = p["scatter_height"]
    lo = (p["scatter_xz_lo"][0], y0 + hy[0], p["scatter_xz_lo"][1])
    hi = (p["scatter_xz_hi"][0], y0 + hy[1], p["scatter_xz_hi"][1])
    copies = int(p["copies_per_seed_by_profile"].get(ctx.profile.name, p["copies_per_seed"]))
    scatter = shapes.sample_scatter(rng, lo, hi, n_seeds=int(p["n_seeds"]), copies_per_seed=copies,
                                    sigma=float(p["sigma"]), y_noise_scale=float(p["y_noise_scale"]),
                                    y_min=y0 + 0.5 * ctx.clearance)
    volume = int(p["n_seeds"]) * float(p["seed_volume"])
    gather = _GATHER_BACKENDS[p["gathered"]]
    gathered = None
    params: dict[str, Any] = {"scatter_volume": volume}
    if init_kind == "scatter":
        init = scatter
    else:
        init = gathered = gather(ctx, rng, scatter, volume)
    if goal_kind == "gathered":
        goal = gathered if gathered is not None else gather(ctx, rng, scatter, volume)
        stages = 1
    else:
        r = _u(rng, p["sphere_radius"])
        x = _u(rng, p["board_sphere_x"])
        goal = ctx.sphere_on(rng, x, board.init_pos[2], r)
        params.update(r_goal=r, x_goal=x)
        stages = 2 if init_kind == "scatter" else 1
    return _Draw(init, goal, {}, stages, params)


# ------------------------------------------------------------------ cut_rearrange

def _gen_cut_rearrange(ctx: _Context, rng: np.random.Generator, init_kind: str, goal_kind: str) -> _Draw:
    p = ctx.params
    size = (_u(rng, p["dough_length"]), float(p["dough_height"]), _u(rng, p["dough_depth"]))
    cx, cz = (float(v) for v in p["dough_center_xz"])
    centre = (cx, ctx.rest_height(cx, cz) + ctx.clearance + 0.5 * size[1], cz)
    uncut = ctx.sample(rng, shapes.sample_box, centre, size)
    # Cut at x = cut_x; one side (random) slides away in x (original `cut`).
    cut_x = _u(rng, p["cut_x"])
    slide = _u(rng, p["slide"])
    left = uncut[:, 0] <= cut_x
    cut = uncut.copy()
    if rng.integers(2):
        cut[left, 0] -= slide
        slid = "left"
    else:
        cut[~left, 0] += slide
        slid = "right"

    def target() -> np.ndarray:
        sign = 2 * int(rng.integers(2)) - 1
        return np.array([_u(rng, p["target_x"]), 0.5 + sign * _u(rng, p["target_z_offset"])])

    for _ in range(1000):  # two (x, z) targets at least target_min_separation apart
        a, b = target(), target()
        if np.linalg.norm(a - b) >= float(p["target_min_separation"]):
            break
    one = cut.copy()
    one[left] = shapes.move_centroid_to(cut[left], (a[0], 0.0, a[1]), axes=(0, 2))
    both = one.copy()
    both[~left] = shapes.move_centroid_to(one[~left], (b[0], 0.0, b[1]), axes=(0, 2))
    states = {"uncut": uncut, "cut": cut, "one_moved": one, "both_moved": both}
    params = {"dough_size": size, "cut_x": cut_x, "slide": slide, "slid": slid,
              "target_a": tuple(float(v) for v in a), "target_b": tuple(float(v) for v in b)}
    stages = _CR_STAGES.index(goal_kind) - _CR_STAGES.index(init_kind)
    return _Draw(states[init_kind], states[goal_kind], {}, stages, params)


_GENERATORS: dict[str, Callable[[_Context, np.random.Generator, str, str], _Draw]] = {
    "liftspread": _gen_liftspread,
    "gather_transport": _gen_gather_transport,
    "cut_rearrange": _gen_cut_rearrange,
}

__all__ = ["Configuration", "make_configuration", "eval_configurations", "split_size", "validate_particles",
           "domain_bounds", "tool_colliders_numpy", "register_gather_backend", "gather_proxy", "TASK_IDS",
           "SPLIT_IDS", "SPLITS"]
