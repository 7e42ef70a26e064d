"""Frozen configuration dataclasses: the one source of truth for every number in the simulator.

Coordinates: the simulator frame is the original PlasticineLab/DiffSkill frame, the unit cube with
**y up**, metres. (The ROS `world` frame is z-up per REP 103; msgs_adapters owns that fixed rotation.)

Task YAML files (``diffskill_ros/configs/*.yaml``) overlay these defaults; unknown keys are
rejected by :func:`from_dict`, so a misspelt key fails loudly.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from typing import Any, Mapping

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]  # w, x, y, z

#: Simulated time per action step in the original (2e-3 s); substeps = round(ACTION_DT / dt).
ACTION_DT = 2e-3


@dataclass(frozen=True)
class MaterialConfig:
    """Elasto-plastic dough: fixed-corotated elasticity + von Mises plasticity on Hencky strain.

    Args:
        youngs_modulus: E in simulator pressure units (original: 5000).
        poisson_ratio: nu (original 0.15; PlasticineLab used 0.2).
        yield_stress: von Mises yield stress tau_Y (original 200 LiftSpread/GatherMove/Lift/Spread,
            150 CutRearrange, 50 default). Set very large for a purely elastic body.
        density: rho, mass per unit volume (original 1).
        min_singular_value: clamp of singular values before the log in the return mapping (0.05).
    """

    youngs_modulus: float = 5000.0
    poisson_ratio: float = 0.15
    yield_stress: float = 200.0
    density: float = 1.0
    min_singular_value: float = 0.05

    def __post_init__(self) -> None:
        if self.youngs_modulus <= 0 or not (0.0 <= self.poisson_ratio < 0.5):
            raise ValueError(f"invalid material E={self.youngs_modulus}, nu={self.poisson_ratio}")
        if self.yield_stress <= 0 or self.density <= 0:
            raise ValueError("yield_stress and density must be positive")

    @property
    def mu(self) -> float:
        """Shear modulus mu = E / (2 (1 + nu))."""
        return self.youngs_modulus / (2.0 * (1.0 + self.poisson_ratio))

    @property
    def lam(self) -> float:
        """First Lame parameter lambda = E nu / ((1 + nu)(1 - 2 nu))."""
        e, nu = self.youngs_modulus, self.poisson_ratio
        return e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))


@dataclass(frozen=True)
class SimProfile:
    """Numerical resolution: grid spacing, time step, particle density, capacities.

    The task's ``quality_multiplier`` refines both: dx = base_dx / qm, dt = base_dt / qm.

    Args:
        name: profile name ('cpu', 'paper', 'tiny').
        base_dx: grid spacing at quality multiplier 1, metres (paper 1/64).
        base_dt: substep at quality multiplier 1, seconds (paper 1e-4, i.e. 0.5e-4 / q).
        particles_per_cell: sampling density of dough shapes, particles per dx^3 (paper ~114).
        restrict_grid: if True the grid covers only the task's scene box; else the unit cube.
        max_particles: particle field capacity; more particles is an error at construction.
        particle_volume: 'physical' (dx^3 / ppc) or 'legacy_2d' (the original's (0.5 dx)^2).
            Dynamics do not depend on it (stress and inertia both scale with p_vol, rho fixed);
            it is kept so the original's per-particle mass can be reproduced.
        substep_rounding: 'round' (ours: 2e-3/1e-4 -> 20) or 'floor' (original: float floor -> 19).
    """

    name: str = "cpu"
    base_dx: float = 1.0 / 48.0
    base_dt: float = 1.0 / 5000.0
    particles_per_cell: float = 6.0
    restrict_grid: bool = True
    max_particles: int = 8192
    particle_volume: str = "physical"
    substep_rounding: str = "round"

    def __post_init__(self) -> None:
        if self.particle_volume not in ("physical", "legacy_2d"):
            raise ValueError(f"particle_volume must be 'physical' or 'legacy_2d', got {self.particle_volume!r}")
        if self.substep_rounding not in ("round", "floor"):
            raise ValueError(f"substep_rounding must be 'round' or 'floor', got {self.substep_rounding!r}")
        if self.base_dx <= 0 or self.base_dt <= 0 or self.particles_per_cell <= 0 or self.max_particles <= 0:
            raise ValueError("profile sizes must be positive")


#: Built-in profiles. 'paper' reproduces the original resolution (n_grid 64, dt 1e-4, ~114 ppc).
PROFILES: dict[str, SimProfile] = {
    "cpu": SimProfile(),
    "paper": SimProfile(
        name="paper", base_dx=1.0 / 64.0, base_dt=1e-4, particles_per_cell=3e7 / 64.0**3,
        restrict_grid=False, max_particles=60000,
    ),
    "tiny": SimProfile(name="tiny", base_dx=1.0 / 32.0, base_dt=1.0 / 5000.0, particles_per_cell=4.0,
                       max_particles=4096),
}


@dataclass(frozen=True)
class PhysicsConfig:
    """Per-task physics: gravity, boundaries, friction, contact softness, scene box.

    Args:
        gravity: gravity vector in config units (original LiftSpread (0, -20, 0)).
        gravity_factor: the original's hidden multiplier applied in the grid update (30), so the
            effective gravity is gravity * gravity_factor (-600 for LiftSpread).
        ground_friction: Coulomb coefficient of the floor; >= 10 means sticky.
        floor_height: y of the table surface, metres. The original's floor is the 3-cell boundary
            band, y = 3/64 = 0.046875 at n_grid 64; we keep that height at every resolution.
        wall_margin: thickness of the slip walls at the grid's x/z faces and top, metres (3/64).
        contact_softness: tool-contact softness (1/m); the same value in optimisation and
            execution (the original used 666 when optimising and 0 when replaying).
        scene_lo, scene_hi: the box the grid covers when the profile restricts the grid, metres.
        quality_multiplier: refines dx and dt (CutRearrange 1.25).
        particle_lower_bound_cells: particles are clamped to y >= this many dx (CutRearrange 1).
        penetration_rate: rate (1/s) at which dough inside a knife is pushed out along the blade
            normal: that fraction of its depth (capped at dx) per second (ours; 0 = the original's
            contact). 187.5 is 2% per substep at CutRearrange's former 1.07e-4 s substep (until
            session 11 it was set per substep, so fewer substeps corrected less).
        particles_per_cell: (profile name, particles per dx^3) pairs that override the profile's
            sampling density for this task (CutRearrange at cpu: 4 on its 1.25x finer grid).
    """

    gravity: Vec3 = (0.0, -20.0, 0.0)
    gravity_factor: float = 30.0
    ground_friction: float = 1.5
    floor_height: float = 3.0 / 64.0
    wall_margin: float = 3.0 / 64.0
    contact_softness: float = 666.0
    scene_lo: Vec3 = (0.0, 0.0, 0.0)
    scene_hi: Vec3 = (1.0, 1.0, 1.0)
    quality_multiplier: float = 1.0
    particle_lower_bound_cells: float = 0.0
    penetration_rate: float = 187.5
    particles_per_cell: tuple[tuple[str, float], ...] = ()
    material: MaterialConfig = field(default_factory=MaterialConfig)

    @property
    def effective_gravity(self) -> Vec3:
        """Gravity actually applied to grid velocities, m/s^2 (gravity * gravity_factor)."""
        return tuple(g * self.gravity_factor for g in self.gravity)  # type: ignore[return-value]


@dataclass(frozen=True)
class ActionSpec:
    """How one tool's normalized action in [-1, 1]^n maps to motion per action step.

    Args:
        names: one name per action dimension (e.g. 'x', 'y', 'z', 'rx', 'ry', 'rz', 'gap').
        scale: world units per action step at action 1 (metres or radians), one per dimension.
            A zero scale marks an unused dimension (kept for the original's layout).
    """

    names: tuple[str, ...] = ()
    scale: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if len(self.names) != len(self.scale):
            raise ValueError(f"action names {self.names} and scale {self.scale} differ in length")

    @property
    def dim(self) -> int:
        """Number of action dimensions of this tool."""
        return len(self.names)


@dataclass(frozen=True)
class ToolSpec:
    """A kinematic tool (SDF primitive) with one-way frictional contact.

    Shapes and their ``size`` (all in the tool's local frame, metres):
      - 'box': half-extents (hx, hy, hz).                              spatula, cutting board
      - 'capsule': (half_length, radius), axis along local z.          rolling pin
      - 'gripper': finger half-extents (hx, hy, hz); two fingers at +-gap/2 along local z.
      - 'knife': (blade_hx, blade_hy, blade_hz, edge_half_angle_rad): a thin box blade whose
        bottom is cut to a wedge edge (the original's prism intersected with a box).

    Motion models: 'rigid' (dims x, y, z, rx, ry, rz; rotations about world axes), 'rolling'
    (dims spin, yaw, dy, slide: travel = spin * radius + slide along the rolling direction,
    rolling without slip), 'gripper' (x, y, z, rx, ry, rz in the local frame, then gap; positive
    gap action closes), 'static' (no action).

    Args:
        name: 'spatula', 'rolling_pin', 'gripper', 'knife' or 'board'.
        shape: see above.
        size: see above.
        motion: see above.
        init_pos: start position of the tool frame in the simulator frame, metres.
        init_quat: start orientation, quaternion (w, x, y, z).
        friction: Coulomb coefficient of tool-dough contact (original: spatula 50, pin 0.9, ...).
        action: the action spec (empty for static tools).
        pos_lower, pos_upper: bounds of the tool position, metres.
        collides_with: names of static tools this tool may not penetrate (tool-board collision).
        gap: (initial, min, max) finger gap for grippers, metres.
    """

    name: str
    shape: str
    size: tuple[float, ...]
    motion: str = "rigid"
    init_pos: Vec3 = (0.5, 0.5, 0.5)
    init_quat: Quat = (1.0, 0.0, 0.0, 0.0)
    friction: float = 1.0
    action: ActionSpec = field(default_factory=ActionSpec)
    pos_lower: Vec3 = (0.0, 0.0, 0.0)
    pos_upper: Vec3 = (1.0, 1.0, 1.0)
    collides_with: tuple[str, ...] = ()
    gap: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        sizes = {"box": 3, "capsule": 2, "gripper": 3, "knife": 4}
        if self.shape not in sizes:
            raise ValueError(f"tool {self.name}: unknown shape {self.shape!r}")
        if len(self.size) != sizes[self.shape]:
            raise ValueError(f"tool {self.name}: shape {self.shape} needs {sizes[self.shape]} sizes, got {self.size}")
        if self.motion not in ("rigid", "rolling", "gripper", "static"):
            raise ValueError(f"tool {self.name}: unknown motion {self.motion!r}")
        if (self.motion == "static") != (self.action.dim == 0):
            raise ValueError(f"tool {self.name}: static tools have no action, others need one")
        expected = {"rigid": 6, "rolling": 4, "gripper": 7}.get(self.motion, 0)
        if self.action.dim not in (expected, 0) and not (self.motion == "rolling" and self.action.dim == 6) \
                and not (self.motion == "rigid" and self.action.dim == 3):
            raise ValueError(f"tool {self.name}: motion {self.motion} expects {expected} action dims")
        if abs(math.sqrt(sum(q * q for q in self.init_quat)) - 1.0) > 1e-3:
            raise ValueError(f"tool {self.name}: init_quat {self.init_quat} is not a unit quaternion")

    @property
    def actuated(self) -> bool:
        """Whether the tool takes actions."""
        return self.motion != "static"


@dataclass(frozen=True)
class CameraConfig:
    """Orbit pinhole camera, as in the original renderer, rendered straight at width x height.

    eye = center + R (0, 0, radius) with elevation ``phi`` (negative looks down) and azimuth
    ``theta``; the camera looks at ``center`` with the simulator's +y as up.

    Args:
        center: look-at point, metres.
        phi: elevation angle, radians (LiftSpread -0.6).
        theta: azimuth angle about +y, radians (0 for all tasks).
        radius: distance eye-centre, metres.
        fov_deg: vertical field of view, degrees (60).
        width, height: image size in pixels (64 x 64).
        near, far: clipping distances along the optical axis, metres.
    """

    center: Vec3 = (0.45, 0.07, 0.5)
    phi: float = -0.6
    theta: float = 0.0
    radius: float = 0.8
    fov_deg: float = 60.0
    width: int = 64
    height: int = 64
    near: float = 0.05
    far: float = 10.0


@dataclass(frozen=True)
class SkillSpec:
    """One skill = one tool: which action dims it drives and where the contact term applies.

    Args:
        name: skill name (usually the tool name).
        tools: names of the tools this skill actuates (one tool; 'all' skills list every tool).
        contact: names of the tools whose tool-to-dough contact term is active.
    """

    name: str
    tools: tuple[str, ...]
    contact: tuple[str, ...] = ()


#: Exponent of the clamped tool-to-dough distance in the original's contact term (non-cut tasks).
DEFAULT_CONTACT_POWER = 2.0


@dataclass(frozen=True)
class ContactTerm:
    """One tool's own tool-to-dough term, ``weight * max(d, 0)^power`` (d in metres).

    Args:
        tool: tool name.
        weight: the term's weight (the original CutRearrange knife: 1).
        power: exponent of the clamped distance (the original CutRearrange knife: 1, unsquared).
    """

    tool: str
    weight: float
    power: float = DEFAULT_CONTACT_POWER

    def __post_init__(self) -> None:
        if not (self.weight >= 0 and self.power > 0):
            raise ValueError(f"contact term of {self.tool!r}: need weight >= 0 and power > 0, "
                             f"got {self.weight}, {self.power}")


@dataclass(frozen=True)
class LossConfig:
    """Shape and contact losses (reference section 3).

    Args:
        sinkhorn_p: exponent of the ground cost (original 1).
        sinkhorn_blur: geomloss blur, metres (original 0.001).
        sinkhorn_scaling: geomloss epsilon-scaling factor (original default 0.5).
        subsample: number of particles in the loss and metric (original 500).
        contact_weight: weight of the tool-to-dough term (original 1e-3 squared distance).
        velocity_weight: weight of ||mean v(T)||^2 (0.02 LiftSpread/CutRearrange, 0 GatherMove).
        contact_terms: tools whose contact term has its own weight and power (the original's
            CutRearrange knife: unsquared, weight 1); every other tool: ``contact_weight``, squared.
    """

    sinkhorn_p: int = 1
    sinkhorn_blur: float = 0.001
    sinkhorn_scaling: float = 0.5
    subsample: int = 500
    contact_weight: float = 1e-3
    velocity_weight: float = 0.02
    contact_terms: tuple[ContactTerm, ...] = ()

    def contact_term(self, tool: str) -> tuple[float, float]:
        """(weight, power) of ``tool``'s contact term."""
        for term in self.contact_terms:
            if term.tool == tool:
                return term.weight, term.power
        return self.contact_weight, DEFAULT_CONTACT_POWER


@dataclass(frozen=True)
class TaskConfig:
    """A task: physics, tools, skills, camera, horizon, losses, success threshold, generator.

    Args:
        name: task name ('LiftSpread', 'GatherTransport', 'CutRearrange', 'Lift', 'Spread').
        physics: the task's physics.
        tools: every tool, actuated ones first, static ones (board) last.
        skills: the skills (one per tool) and an 'all' skill.
        camera: the observation camera.
        horizon: action steps per skill (T = 50).
        num_stages: number of skills a solution needs (plan length).
        success_threshold: normalized-improvement threshold for success (LiftSpread 0.88, ...).
        loss: losses used by the optimizer and the reward.
        generator: task-specific generator parameters (validated by the generator).
    """

    name: str
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    tools: tuple[ToolSpec, ...] = ()
    skills: tuple[SkillSpec, ...] = ()
    camera: CameraConfig = field(default_factory=CameraConfig)
    horizon: int = 50
    num_stages: int = 2
    success_threshold: float = 0.5
    loss: LossConfig = field(default_factory=LossConfig)
    generator: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        names = [t.name for t in self.tools]
        if len(set(names)) != len(names):
            raise ValueError(f"task {self.name}: duplicate tool names {names}")
        for skill in self.skills:
            for n in skill.tools + skill.contact:
                if n not in names:
                    raise ValueError(f"task {self.name}: skill {skill.name} names unknown tool {n!r}")
        for term in self.loss.contact_terms:
            if term.tool not in names:
                raise ValueError(f"task {self.name}: loss.contact_terms names unknown tool {term.tool!r}")
        for t in self.tools:
            for n in t.collides_with:
                if n not in names:
                    raise ValueError(f"task {self.name}: tool {t.name} collides with unknown tool {n!r}")

    @property
    def actuated_tools(self) -> tuple[ToolSpec, ...]:
        """Tools that take actions, in action-vector order."""
        return tuple(t for t in self.tools if t.actuated)

    @property
    def action_dim(self) -> int:
        """Length of the full action vector (all actuated tools concatenated)."""
        return sum(t.action.dim for t in self.actuated_tools)

    def action_slices(self) -> dict[str, slice]:
        """Slice of the full action vector that belongs to each actuated tool."""
        out, i = {}, 0
        for t in self.actuated_tools:
            out[t.name] = slice(i, i + t.action.dim)
            i += t.action.dim
        return out

    def tool(self, name: str) -> ToolSpec:
        """The tool called ``name``."""
        for t in self.tools:
            if t.name == name:
                return t
        raise KeyError(f"task {self.name} has no tool {name!r}; tools: {[t.name for t in self.tools]}")

    def skill(self, name: str) -> SkillSpec:
        """The skill called ``name``."""
        for s in self.skills:
            if s.name == name:
                return s
        raise KeyError(f"task {self.name} has no skill {name!r}; skills: {[s.name for s in self.skills]}")


@dataclass(frozen=True)
class Resolution:
    """The numbers derived from (profile, task physics) that the simulator runs with.

    Args:
        dx: grid spacing, metres.
        dt: substep, seconds.
        substeps: substeps per action step (round(ACTION_DT / dt) unless the profile says floor).
        grid_origin: simulator-frame position of grid node (0, 0, 0), metres.
        grid_shape: number of grid nodes per axis.
        p_vol: particle volume used for mass and stress, m^3.
        particle_density: particles per m^3 when sampling dough shapes.
    """

    dx: float
    dt: float
    substeps: int
    grid_origin: Vec3
    grid_shape: tuple[int, int, int]
    p_vol: float
    particle_density: float


def resolve(profile: SimProfile, physics: PhysicsConfig) -> Resolution:
    """Derive grid, time step and particle volume from a profile and a task's physics."""
    qm = physics.quality_multiplier
    dx = profile.base_dx / qm
    dt = profile.base_dt / qm
    ratio = ACTION_DT / dt
    # The original computes 2e-3 // dt in floating point: 19 at dt = 1e-4 (fmod semantics).
    substeps = int(round(ratio)) if profile.substep_rounding == "round" else int(ACTION_DT // dt)
    substeps = max(1, substeps)
    if profile.restrict_grid:
        lo, hi = physics.scene_lo, physics.scene_hi
    else:
        lo, hi = (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)
    # Snap the origin to the global dx lattice so the same scene gives the same grid.
    origin = tuple(math.floor(v / dx + 1e-9) * dx for v in lo)
    shape = tuple(int(math.ceil((h - o) / dx - 1e-9)) + 1 for o, h in zip(origin, hi))
    ppc = dict(physics.particles_per_cell).get(profile.name, profile.particles_per_cell)
    if not ppc > 0:
        raise ValueError(f"particles per cell must be positive, got {ppc} for profile {profile.name!r}")
    p_vol = dx**3 / ppc if profile.particle_volume == "physical" else (0.5 * dx) ** 2
    return Resolution(dx=dx, dt=dt, substeps=substeps, grid_origin=origin,  # type: ignore[arg-type]
                      grid_shape=shape, p_vol=p_vol,  # type: ignore[arg-type]
                      particle_density=ppc / dx**3)


# --------------------------------------------------------------------------------------------
# Strict dict -> dataclass conversion (YAML overlays)
# --------------------------------------------------------------------------------------------

def from_dict(cls: type, data: Mapping[str, Any], path: str = "") -> Any:
    """Build a frozen dataclass ``cls`` from a nested mapping, rejecting unknown keys.

    Lists become tuples; nested dataclass fields are built recursively; ``tuple[X, ...]`` of
    dataclasses are built element-wise.
    """
    if not isinstance(data, Mapping):
        raise TypeError(f"{path or cls.__name__}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"{path or cls.__name__}: unknown keys {sorted(unknown)}; known: {sorted(known)}")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _convert(hints[name], value, f"{path}.{name}" if path else name)
    return cls(**kwargs)


def _convert(hint: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, path)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"{path}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ValueError(f"{path}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{path}: expected an integer, got {value!r}")
        return value
    return value


def to_dict(obj: Any) -> Any:
    """Inverse of :func:`from_dict`: nested plain dicts and lists (for YAML/JSON and hashing)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Mapping):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj
