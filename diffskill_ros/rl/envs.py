"""Goal-conditioned Gymnasium environments over :class:`~diffskill_ros.sim.env.DoughEnv`.

Registration: importing :mod:`diffskill_ros.rl` (or this module) registers one id per task,
``DiffSkill/<Task>-v0`` for every name in :data:`diffskill_ros.tasks.TASK_NAMES`::

    import gymnasium as gym
    import diffskill_ros.rl  # noqa: F401  (registers the ids)
    env = gym.make("DiffSkill/LiftSpread-v0", tools="spatula", profile="tiny")
    # or, without the explicit import: gym.make("diffskill_ros.rl:DiffSkill/LiftSpread-v0")

Observation (``Dict``), both keys the same space, channels last, 64 x 64 from the task camera:

* ``'observation'``: the current RGB-D render, (H, W, 4).
* ``'desired_goal'``: the goal render (goal particles, tools at their start poses), (H, W, 4).

Normalisation (``obs_dtype``), the same as the models package (:class:`~diffskill_ros.data.
normalize.Normalization` with fixed ``depth_near`` = 0 m, ``depth_far`` = 2 m by default):

* ``'float32'`` (default): r, g, b = uint8 / 255 in [0, 1]; d = clip((depth - near) / (far - near),
  0, 1) with NaN (no return) -> 1, i.e. "nothing there" reads as the far bound.
* ``'uint8'``: the same values times 255, rounded (depth resolution (far - near) / 255 = 7.8 mm).
  Four times smaller in a replay buffer; Stable-Baselines3 recognises it as an image and divides
  by 255 itself, so a policy sees the same [0, 1] values either way.

Action: ``Box(-1, 1, (k,), float32)`` over the tools selected by ``tools`` ('all', a skill name
from ``TaskConfig.skills`` or a tool name), in the task's action-vector order; the other tools get
zero actions. Out-of-range values are clipped, NaN/inf raise ``ValueError`` (nothing changes).

Reward: the negative of the trajectory optimiser's per-step cost (reference section 3),
``r_t = -(S(x_t, g) + w_c sum_k m_k max(d_k, 0)^2)``: S is the debiased Sinkhorn distance (metres,
p 1, blur 1e-3) on a subsample of particles and goal points fixed at reset
(:class:`~diffskill_ros.losses.ShapeMetric`, ``task.loss.subsample`` = 500 points unless
``subsample`` says otherwise), d_k the tool-to-dough distance of tool k (metres), m_k the skill's
contact mask and w_c = ``task.loss.contact_weight`` (1e-3; a tool in ``task.loss.contact_terms``
has its own weight and power). The optimiser's terminal velocity term
is not part of the per-step cost and is left out.

Info (reset and step): ``distance`` (S, m), ``contact`` (the weighted contact term), ``d0`` (S at reset),
``normalized_improvement`` ((d0 - S) / d0 on the same subsample), ``is_success``
(``normalized_improvement >= task.success_threshold``), ``diverged``, ``step``, ``split``,
``config_index``, ``stage``.

Episodes: ``reset(seed=...)`` draws a configuration index uniformly from ``indices`` (default: the
whole ``split``) with ``self.np_random`` (``options={'index': i}`` picks one) and the metric's
subsample with the same generator, so the same seed gives a bitwise-identical observation. The
configuration itself is ``make_configuration(task, split, index, config_seed, profile)``. An
episode is truncated after ``task.horizon`` (50) steps. If the simulator diverges
(``SimulationDiverged``), the step returns the last valid observation with ``terminated=True``,
``info['diverged'] = True`` and ``info['error']``, and a reward that charges the current cost for
every remaining step of the horizon (as if the dough froze in its last valid state; so diverging
is never cheaper than carrying on); the env then needs ``reset``.

Several envs of the same task in one process share one Taichi solver (DoughEnv caches it); each env
here snapshots and restores its own particle state when another one used the solver in between,
so ``SyncVectorEnv`` / ``DummyVecEnv`` of one task are safe.
"""

from __future__ import annotations

import dataclasses
import time
import weakref
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from diffskill_ros.config import TaskConfig
from diffskill_ros.data.normalize import Normalization
from diffskill_ros.losses import ShapeMetric, TorchPose, contact_loss, contact_weights, min_sdf_per_tool
from diffskill_ros.tasks import TASK_NAMES, load_task
from diffskill_ros.tasks.generators import make_configuration, split_size

__all__ = ["DiffSkillEnv", "ENV_IDS", "register_envs", "resolve_tools", "observation_from_images"]

#: Task name -> registered Gymnasium id.
ENV_IDS: dict[str, str] = {name: f"DiffSkill/{name}-v0" for name in TASK_NAMES}

# id(solver) -> weakref to the DiffSkillEnv whose particle state the shared solver currently holds.
_OWNERS: dict[int, "weakref.ref[DiffSkillEnv]"] = {}


def resolve_tools(task: TaskConfig, tools: str | Sequence[str] | None) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Which tools an env actuates and where its contact term applies.

    Args:
        task: the task.
        tools: 'all' / None (every actuated tool, the 'all' skill's contact tools), a skill name
            (its tools and contact), an actuated tool name (that tool, contact on it) or a sequence
            of tool names (those tools, contact on them).

    Returns:
        (actuated tool names in action-vector order, contact tool names).

    Raises:
        ValueError: unknown or static tool.
    """
    actuated = [t.name for t in task.actuated_tools]
    skills = {s.name: s for s in task.skills}
    if tools is None or tools == "all":
        names = tuple(actuated)
        contact = skills["all"].contact if "all" in skills else names
    elif isinstance(tools, str) and tools in skills:
        names, contact = tuple(skills[tools].tools), tuple(skills[tools].contact)
    else:
        req = (tools,) if isinstance(tools, str) else tuple(tools)
        bad = [n for n in req if n not in actuated]
        if bad or not req:
            raise ValueError(f"{task.name}: unknown tools {bad or req}; choose 'all', a skill "
                             f"{sorted(skills)} or actuated tools {actuated}")
        names, contact = tuple(req), tuple(req)
    order = {n: i for i, n in enumerate(actuated)}
    return tuple(sorted(set(names), key=order.__getitem__)), tuple(sorted(set(contact), key=order.__getitem__))


def observation_from_images(rgb: np.ndarray, depth: np.ndarray, norm: Normalization | None = None,
                            dtype: str = "float32") -> np.ndarray:
    """One RGB-D observation in the env's layout.

    Args:
        rgb: uint8 (H, W, 3) render.
        depth: float32 (H, W) metric depth, metres, NaN = no return.
        norm: depth range (default ``Normalization()``: near 0 m, far 2 m).
        dtype: 'float32' (values in [0, 1]) or 'uint8' (the same times 255, rounded).

    Returns:
        (H, W, 4) array of ``dtype``: r, g, b, normalised depth.
    """
    norm = norm or Normalization()
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.shape[:2] != np.shape(depth):
        raise ValueError(f"rgb {rgb.shape} and depth {np.shape(depth)} must be (H, W, 3) and (H, W)")
    d = norm.normalize_depth(depth)
    if dtype == "uint8":
        return np.concatenate([rgb.astype(np.uint8), np.round(d * 255.0).astype(np.uint8)[..., None]], -1)
    if dtype == "float32":
        return np.concatenate([rgb.astype(np.float32) / 255.0, d[..., None]], -1).astype(np.float32)
    raise ValueError(f"obs_dtype must be 'float32' or 'uint8', got {dtype!r}")


class DiffSkillEnv(gym.Env):
    """Goal-conditioned RGB-D environment of one task (see the module docstring).

    Args:
        task: task name (``TASK_NAMES``) or a TaskConfig.
        tools: 'all', a skill name or a tool name (see :func:`resolve_tools`).
        split: configuration split, 'train' (default), 'val' or 'test'.
        profile: simulation profile name ('cpu' default, 'tiny' for tests, 'paper').
        config_seed: the dataset seed of ``make_configuration`` (not the episode seed).
        indices: configuration indices to draw from (default all of the split), e.g. ``[0]`` to
            train on one configuration.
        obs_dtype: 'float32' or 'uint8' (see the module docstring).
        depth_range: (near, far) metres mapped to 0 and 1 (NaN -> 1).
        subsample: particles in the reward/metric subsample (default ``task.loss.subsample``).
        contact: include the contact term in the reward.
        render_mode: None or 'rgb_array' (``render()`` returns the current uint8 (H, W, 3) view).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task: str | TaskConfig = "LiftSpread", tools: str | Sequence[str] = "all",
                 split: str = "train", profile: str = "cpu", config_seed: int = 0,
                 indices: Sequence[int] | None = None, obs_dtype: str = "float32",
                 depth_range: tuple[float, float] = (0.0, 2.0), subsample: int | None = None,
                 contact: bool = True, render_mode: str | None = None) -> None:
        from diffskill_ros.sim.env import DoughEnv  # Taichi import deferred to construction

        self.task = load_task(task) if isinstance(task, str) else task
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if obs_dtype not in ("float32", "uint8"):
            raise ValueError(f"obs_dtype must be 'float32' or 'uint8', got {obs_dtype!r}")
        self.render_mode = render_mode
        self.split, self.profile, self.config_seed, self.obs_dtype = split, profile, int(config_seed), obs_dtype
        n = split_size(self.task, split)
        self.indices = np.arange(n) if indices is None else np.asarray(list(indices), dtype=np.int64)
        if self.indices.size == 0 or self.indices.min() < 0 or self.indices.max() >= n:
            raise ValueError(f"indices must be non-empty and in [0, {n}) for split {split!r}")
        self.tools, self.contact_tools = resolve_tools(self.task, tools)
        self.tools_arg = tools if isinstance(tools, str) else ",".join(tools)
        slices = self.task.action_slices()
        self.action_index = np.concatenate([np.arange(slices[t].start, slices[t].stop) for t in self.tools])
        self.norm = Normalization(depth_near=float(depth_range[0]), depth_far=float(depth_range[1]))
        self.loss = (self.task.loss if subsample is None
                     else dataclasses.replace(self.task.loss, subsample=int(subsample)))
        self._act_tools = self.task.actuated_tools
        self._contact_mask = torch.tensor([1.0 if t.name in self.contact_tools else 0.0 for t in self._act_tools])
        self._contact_wp = contact_weights(self.loss, self._act_tools)   # per-tool (weights, powers)
        # On when any contact tool has a positive weight (its own term's, or the global one).
        self.use_contact = bool(contact) and bool((self._contact_mask * self._contact_wp[0] > 0).any())

        self.dough = DoughEnv(self.task, profile)
        cam = self.dough.camera
        h, w = int(cam.height), int(cam.width)
        if obs_dtype == "uint8":
            img = spaces.Box(0, 255, (h, w, 4), np.uint8)
        else:
            img = spaces.Box(0.0, 1.0, (h, w, 4), np.float32)
        self.observation_space = spaces.Dict({"observation": img, "desired_goal": img})
        self.action_space = spaces.Box(-1.0, 1.0, (len(self.action_index),), np.float32)

        self.metric = ShapeMetric(self.loss)
        self.configuration = None
        self._goal_obs: np.ndarray | None = None
        self._last_rgb: np.ndarray | None = None
        self._last_obs: np.ndarray | None = None
        self._snapshot = None
        self._needs_reset = True
        self._diverged = False
        self.step_count = 0
        self._info_base: dict[str, Any] = {}
        #: Seconds spent per phase since construction: 'sim', 'render', 'reward' (for bench_gym).
        self.timings = {"sim": 0.0, "render": 0.0, "reward": 0.0}

    # ------------------------------------------------------------------ helpers

    @property
    def full_action_dim(self) -> int:
        """Length A of the simulator's full action vector."""
        return self.task.action_dim

    def full_action(self, action: np.ndarray) -> np.ndarray:
        """Env action (k,) -> full simulator action (A,) float64, clipped, zeros for other tools."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action contains NaN or inf: {a}")
        full = np.zeros(self.full_action_dim, dtype=np.float64)
        full[self.action_index] = np.clip(a, -1.0, 1.0)
        return full

    def _acquire(self) -> None:
        """Make the shared Taichi solver hold this env's particle state."""
        key = id(self.dough.solver)
        ref = _OWNERS.get(key)
        owner = ref() if ref is not None else None
        if owner is self:
            return
        if owner is not None and not owner._needs_reset:
            owner._snapshot = owner.dough.get_state()
        if self._snapshot is not None:
            self.dough.set_state(self._snapshot)
            self._snapshot = None
        _OWNERS[key] = weakref.ref(self)

    def _image(self) -> np.ndarray:
        t = time.perf_counter()
        rgb, depth = self.dough.render()
        self.timings["render"] += time.perf_counter() - t
        self._last_rgb = rgb
        return observation_from_images(rgb, depth, self.norm, self.obs_dtype)

    def _obs(self, image: np.ndarray) -> dict[str, np.ndarray]:
        return {"observation": image.copy(), "desired_goal": self._goal_obs.copy()}

    def _contact(self, x: np.ndarray) -> float:
        if not self.use_contact:
            return 0.0
        states = self.dough.tool_states()
        poses = {t.name: TorchPose(torch.as_tensor(states[t.name].pos, dtype=torch.float32),
                                   torch.as_tensor(states[t.name].quat, dtype=torch.float32),
                                   torch.tensor(states[t.name].gap, dtype=torch.float32)
                                   if t.motion == "gripper" else None) for t in self._act_tools}
        with torch.no_grad():
            d = min_sdf_per_tool(torch.from_numpy(x), self._act_tools, poses)
            return float(contact_loss(d, self._contact_mask, *self._contact_wp))

    def _cost(self) -> tuple[float, float, float]:
        """(distance S (m), contact term, normalized improvement) of the current state."""
        t = time.perf_counter()
        x = self.dough.particles()
        dist = self.metric.distance(x)
        con = self._contact(x)
        self.timings["reward"] += time.perf_counter() - t
        return dist, con, (self.metric.d0 - dist) / self.metric.d0

    def _info(self, dist: float, con: float, ni: float, diverged: bool = False) -> dict[str, Any]:
        return {**self._info_base, "distance": float(dist), "contact": float(con), "d0": float(self.metric.d0),
                "normalized_improvement": float(ni), "is_success": bool(ni >= self.task.success_threshold),
                "diverged": bool(diverged), "step": int(self.step_count)}

    # ------------------------------------------------------------------ gymnasium API

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode on a configuration of the split.

        Args:
            seed: episode seed (seeds ``self.np_random``).
            options: ``{'index': i}`` picks configuration i of the split instead of drawing one.

        Returns:
            (observation dict, info).
        """
        super().reset(seed=seed)
        options = options or {}
        if options.get("index") is not None:
            index = int(options["index"])
        else:
            index = int(self.indices[int(self.np_random.integers(len(self.indices)))])
        cfg = make_configuration(self.task, self.split, index, self.config_seed, self.profile)
        self._acquire()
        self._snapshot = None
        self.dough.reset(cfg)
        self.configuration = cfg
        self.metric.reset(np.array(cfg.init_particles), np.array(cfg.goal_particles), self.np_random)
        t = time.perf_counter()
        g_rgb, g_depth = self.dough.goal_images()
        self.timings["render"] += time.perf_counter() - t
        self._goal_obs = observation_from_images(g_rgb, g_depth, self.norm, self.obs_dtype)
        self.step_count = 0
        self._needs_reset = False
        self._diverged = False
        self._info_base = {"split": self.split, "config_index": index, "stage": cfg.stage}
        self._last_obs = self._image()
        dist, con, ni = self._cost()
        return self._obs(self._last_obs), self._info(dist, con, ni)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply one action step (2 ms of dough time).

        Args:
            action: (k,) in [-1, 1] (clipped) for the selected tools.

        Returns:
            (observation, reward, terminated, truncated, info); terminated only on divergence,
            truncated at ``task.horizon`` steps.

        Raises:
            RuntimeError: before ``reset`` or after the episode ended by divergence.
            ValueError: wrong shape or non-finite action (the state is unchanged).
        """
        if self._needs_reset:
            raise RuntimeError("call reset() first" if not self._diverged else
                               "the simulation diverged; call reset() before stepping again")
        full = self.full_action(action)
        self._acquire()
        from diffskill_ros.sim.env import SimulationDiverged
        t = time.perf_counter()
        try:
            self.dough.step(full)
        except SimulationDiverged as e:
            self.timings["sim"] += time.perf_counter() - t
            self._needs_reset = self._diverged = True
            dist, con, ni = self._cost()
            remaining = max(self.task.horizon - self.step_count, 1)
            info = self._info(dist, con, ni, diverged=True)
            info["error"] = str(e)
            return self._obs(self._last_obs), -float(dist + con) * remaining, True, False, info
        self.timings["sim"] += time.perf_counter() - t
        self.step_count += 1
        self._last_obs = self._image()
        dist, con, ni = self._cost()
        truncated = self.step_count >= self.task.horizon
        return self._obs(self._last_obs), -float(dist + con), False, bool(truncated), self._info(dist, con, ni)

    def render(self) -> np.ndarray | None:
        """The current view, uint8 (H, W, 3), in 'rgb_array' mode (None otherwise)."""
        if self.render_mode != "rgb_array":
            return None
        if self._last_rgb is None:
            return np.zeros((*self.observation_space["observation"].shape[:2], 3), np.uint8)
        return self._last_rgb.copy()

    def close(self) -> None:
        """Release the shared solver (idempotent)."""
        key = id(self.dough.solver)
        ref = _OWNERS.get(key)
        if ref is not None and ref() is self:
            del _OWNERS[key]
        self._snapshot = None
        self._needs_reset = True


def register_envs() -> list[str]:
    """Register ``DiffSkill/<Task>-v0`` for every task (idempotent); returns the ids.

    Keyword arguments of :class:`DiffSkillEnv` pass through ``gymnasium.make(id, **kwargs)``.
    Episodes truncate themselves at the task horizon, so no ``TimeLimit`` is added.
    """
    for name, env_id in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="diffskill_ros.rl.envs:DiffSkillEnv", kwargs={"task": name})
    return list(ENV_IDS.values())


register_envs()
