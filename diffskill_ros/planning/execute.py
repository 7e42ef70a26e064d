"""Skill execution: run pi_{k_i}(o, G(z_i)) for each skill of a plan, with tool resets between.

:class:`SkillExecutor` is a small state machine that both the in-process evaluation
(:func:`execute_plan`) and ``policy_node`` drive, so the two paths issue the same commands in the
same order. Per skill i (reference compose_skills.execute, with the reset moved before the
settling steps so every skill starts with the tools at their start poses):

1. ``act``: up to T policy steps (``ExecutorConfig.steps_of``) toward the decoded subgoal; the
   skill ends early when the done probability reaches the threshold, never on its first step (the
   done check runs on the current observation, before acting);
2. ``reset_tools``: every tool back to its start pose (teleport, ``DoughEnv.reset_tools`` /
   ``/sim/reset_tools``);
3. ``zero``: ``zero_steps`` zero-action steps (the dough settles);

then ``finished`` after the last skill. ``ExecutorConfig.repeat_last`` runs the last skill again,
toward the same subgoal, that many more times. With a plan monitor
(:mod:`~diffskill_ros.planning.monitor`) each skill after the first starts with a check of the
rest of the plan against stopping there; the plan ends early when ``ExecutorConfig.stop_ratio``
says so.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch

from diffskill_ros.planning.config import ExecutorConfig
from diffskill_ros.planning.monitor import MonitorFn

#: policy(tool id, obs (1, 4, H, W), goal (1, 4, H, W)) -> (full action (A,), done probability).
PolicyFn = Callable[[int, torch.Tensor, torch.Tensor], tuple[np.ndarray, float]]


@dataclass(frozen=True)
class Command:
    """One thing to do next.

    Args:
        kind: 'act' (apply ``action``), 'zero' (one zero-action step), 'reset_tools', 'finished'.
        skill: index of the skill in the plan (-1 for 'finished').
        tool: tool id of the skill (-1 for 'finished').
        action: full action (A,) float64 for 'act' and 'zero' (zeros), else None.
        done_prob: the policy's done probability at this observation ('act' only, else NaN).
        step: step index within the skill's phase.
    """

    kind: str
    skill: int
    tool: int
    action: np.ndarray | None = None
    done_prob: float = float("nan")
    step: int = 0


def models_policy(models) -> PolicyFn:
    """:data:`PolicyFn` of a :class:`~diffskill_ros.models.SkillModels` (its per-tool policies)."""
    def policy(tool: int, obs: torch.Tensor, goal: torch.Tensor) -> tuple[np.ndarray, float]:
        a, done = models.act(tool, obs, goal)
        return a[0].double().numpy(), float(done[0])
    return policy


class SkillExecutor:
    """Commands for executing a plan, one at a time (module docstring).

    Args:
        policy: the per-tool policy (:data:`PolicyFn`).
        tools: the plan's tool ids, one per skill.
        goals: the skills' goal observations, each (1, 4, H, W) (normalised decoded subgoals).
            With ``config.repeat_last`` the last skill runs again (:meth:`ExecutorConfig.skills_of`).
        action_dim: A.
        config: executor settings.
        monitor: the plan monitor (:func:`~diffskill_ros.planning.monitor.models_monitor` of
            ``config.skills_of(tools, goals)``), asked before each skill after the first; None:
            never asked. Its scores are kept in :attr:`monitor_log` whether or not
            ``config.stop_ratio`` acts on them.
    """

    def __init__(self, policy: PolicyFn, tools: Sequence[int], goals: Sequence[torch.Tensor], action_dim: int,
                 config: ExecutorConfig = ExecutorConfig(), monitor: MonitorFn | None = None) -> None:
        if len(tools) != len(goals) or not tools:
            raise ValueError(f"need one goal per skill, got {len(tools)} tools and {len(goals)} goals")
        tools, goals = config.skills_of(tools, goals)
        if config.stop_ratio > 0 and monitor is None:
            raise ValueError(f"stop_ratio {config.stop_ratio} needs a plan monitor")
        self.policy, self.tools, self.goals = policy, [int(t) for t in tools], list(goals)
        self.action_dim, self.config, self.monitor = int(action_dim), config, monitor
        self.skill, self.phase, self.step = 0, "act", 0
        self.inference_ms: list[float] = []
        self.skill_steps: list[int] = []
        #: one {"skill", "stop", "continue"} per monitored boundary
        self.monitor_log: list[dict[str, float]] = []
        #: the skill the plan ended before (the monitor stopped it); None: it ran to the end
        self.stopped_before: int | None = None

    @property
    def finished(self) -> bool:
        """Whether every skill has run."""
        return self.skill >= len(self.tools)

    @property
    def needs_observation(self) -> bool:
        """Whether :meth:`next` will need the current observation (the next command may be 'act')."""
        return not self.finished and self.phase == "act"

    def next(self, obs: torch.Tensor | None = None) -> Command:
        """The next command; ``obs`` (1, 4, H, W) is required when :attr:`needs_observation`."""
        cfg = self.config
        while not self.finished:
            k = self.tools[self.skill]
            if self.phase == "act":
                limit = cfg.steps_of(self.skill, len(self.tools))
                if self.step < limit:
                    if obs is None:
                        raise ValueError("the next command is a policy step: pass the current observation")
                    if self.step == 0 and self._monitor_stops(obs):
                        continue
                    t0 = time.perf_counter()
                    action, done = self.policy(k, obs, self.goals[self.skill])
                    self.inference_ms.append((time.perf_counter() - t0) * 1e3)
                    if not (self.step > 0 and done >= cfg.done_threshold):
                        self.step += 1
                        cmd = Command("act", self.skill, k, np.asarray(action, np.float64), done, self.step - 1)
                        if self.step >= limit:
                            self._end_skill()
                        return cmd
                self._end_skill()
            elif self.phase == "reset":
                self.phase = "zero"
                self._maybe_next_skill()
                return Command("reset_tools", self.skill if self.phase == "zero" else self.skill - 1, k)
            else:
                self.step += 1
                cmd = Command("zero", self.skill, k, np.zeros(self.action_dim), step=self.step - 1)
                self._maybe_next_skill()
                return cmd
        return Command("finished", -1, -1)

    def _monitor_stops(self, obs: torch.Tensor) -> bool:
        """At a skill's first step: ask the monitor (once) and end the plan if stopping scores better."""
        if self.monitor is None or self.skill == 0 or len(self.monitor_log) >= self.skill:
            return False
        stop, cont = self.monitor(self.skill, obs)
        self.monitor_log.append({"skill": self.skill, "stop": stop, "continue": cont})
        if self.config.stop_ratio > 0 and stop > self.config.stop_ratio * cont:
            self.stopped_before, self.skill = self.skill, len(self.tools)
            return True
        return False

    def _end_skill(self) -> None:
        self.skill_steps.append(self.step)
        self.phase, self.step = "reset", 0

    def _maybe_next_skill(self) -> None:
        """After the last zero step (or a reset with none), move on, so needs_observation is exact."""
        if self.phase == "zero" and self.step >= self.config.zero_steps:
            self.skill, self.phase, self.step = self.skill + 1, "act", 0


@dataclass
class Frame:
    """One recorded observation.

    Args:
        rgb: (H, W, 3) uint8; depth: (H, W) float32 metres.
        particles: (N, 3) float32 dough particles (simulator frame), for the metric.
        skill: skill index it was taken in (-1 before the first action); kind: the command that led to it.
    """

    rgb: np.ndarray
    depth: np.ndarray
    particles: np.ndarray
    skill: int
    kind: str


@dataclass
class ExecutionTrace:
    """What :func:`execute_plan` did: frames (index 0 = start), commands, per-skill step counts, the
    monitor's scores and the skill the plan stopped before (:class:`SkillExecutor`'s)."""

    frames: list[Frame] = field(default_factory=list)
    commands: list[Command] = field(default_factory=list)
    skill_steps: list[int] = field(default_factory=list)
    inference_ms: list[float] = field(default_factory=list)
    monitor_log: list[dict[str, float]] = field(default_factory=list)
    stopped_before: int | None = None

    @property
    def actions(self) -> np.ndarray:
        """(n_steps, A) every applied action (policy and zero steps)."""
        acts = [c.action for c in self.commands if c.kind in ("act", "zero")]
        return np.stack(acts) if acts else np.zeros((0, 0))


def execute_plan(env, executor: SkillExecutor, observe: Callable[[np.ndarray, np.ndarray], torch.Tensor],
                 record: bool = True) -> ExecutionTrace:
    """Run an executor against a ``DoughEnv`` in process.

    Args:
        env: the env at the episode start.
        executor: the commands' source.
        observe: (rgb uint8 (H, W, 3), depth (H, W) m) -> normalised observation (1, 4, H, W).
        record: keep a :class:`Frame` after every step (else only the last).

    Returns:
        :class:`ExecutionTrace`.
    """
    trace = ExecutionTrace()
    rgb, depth = env.render()
    trace.frames.append(Frame(rgb, depth, env.particles(), -1, "start"))
    while True:
        cmd = executor.next(observe(rgb, depth) if executor.needs_observation else None)
        if cmd.kind == "finished":
            break
        trace.commands.append(cmd)
        if cmd.kind == "reset_tools":
            env.reset_tools()
        else:
            env.step(cmd.action)
        rgb, depth = env.render()
        frame = Frame(rgb, depth, env.particles(), cmd.skill, cmd.kind)
        if record or len(trace.frames) == 1:
            trace.frames.append(frame)
        else:
            trace.frames[-1] = frame
    trace.skill_steps, trace.inference_ms = list(executor.skill_steps), list(executor.inference_ms)
    trace.monitor_log, trace.stopped_before = list(executor.monitor_log), executor.stopped_before
    return trace
