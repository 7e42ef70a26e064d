"""Gymnasium environments (diffskill_ros.rl.envs) on the tiny profile: API checks, seeding, actions, divergence."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from diffskill_ros.rl import ENV_IDS, DiffSkillEnv, observation_from_images, resolve_tools  # noqa: E402
from diffskill_ros.tasks import TASK_NAMES, load_task  # noqa: E402

PROFILE = "tiny"


@pytest.fixture(scope="module")
def env():
    """One LiftSpread env shared by the module's tests (each test resets it)."""
    import torch
    torch.set_num_threads(1)
    e = DiffSkillEnv("LiftSpread", profile=PROFILE)
    yield e
    e.close()


def test_ids_registered_on_import():
    assert set(ENV_IDS) == set(TASK_NAMES)
    for env_id in ENV_IDS.values():
        assert env_id in gym.registry
        assert env_id.startswith("DiffSkill/") and env_id.endswith("-v0")


@pytest.mark.parametrize("task", TASK_NAMES)
def test_check_env_every_task(task):
    e = gym.make(ENV_IDS[task], profile=PROFILE)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(e.unwrapped)
    gym_warnings = [str(w.message) for w in caught if "WARN:" in str(w.message)]  # gymnasium.logger.warn
    assert not gym_warnings, gym_warnings
    u = e.unwrapped
    assert u.observation_space["observation"].shape == (64, 64, 4)
    assert u.action_space.shape == (load_task(task).action_dim,)
    e.close()


def test_check_env_uint8_single_tool():
    e = gym.make(ENV_IDS["CutRearrange"], profile=PROFILE, tools="knife", obs_dtype="uint8")
    check_env(e.unwrapped)
    u = e.unwrapped
    assert u.observation_space["desired_goal"].dtype == np.uint8
    assert u.action_space.shape == (load_task("CutRearrange").tool("knife").action.dim,)
    e.close()


def test_observation_layout_and_normalisation(env):
    obs, info = env.reset(seed=0)
    assert set(obs) == {"observation", "desired_goal"}
    for v in obs.values():
        assert v.shape == (64, 64, 4) and v.dtype == np.float32
        assert v.min() >= 0.0 and v.max() <= 1.0
    rgb, depth = env.dough.render()
    np.testing.assert_array_equal(obs["observation"][..., :3], rgb.astype(np.float32) / 255.0)
    d = obs["observation"][..., 3]
    np.testing.assert_allclose(d[np.isfinite(depth)], np.clip(depth[np.isfinite(depth)] / 2.0, 0, 1), atol=1e-6)
    assert np.all(d[~np.isfinite(depth)] == 1.0)
    u8 = observation_from_images(rgb, depth, dtype="uint8")
    np.testing.assert_allclose(u8.astype(np.float32) / 255.0, obs["observation"], atol=0.5 / 255 + 1e-6)
    assert info["normalized_improvement"] == 0.0 and info["distance"] == info["d0"] > 0


def test_seeded_reset_is_reproducible(env):
    o1, i1 = env.reset(seed=7)
    a = env.action_space.sample()
    s1 = env.step(a)
    o2, i2 = env.reset(seed=7)
    s2 = env.step(a)
    for k in o1:
        assert np.array_equal(o1[k], o2[k])
        assert np.array_equal(s1[0][k], s2[0][k])
    assert i1 == i2 and s1[1] == s2[1] and s1[4] == s2[4]
    other = DiffSkillEnv("LiftSpread", profile=PROFILE)  # a second instance: the same episode
    o3, i3 = other.reset(seed=7)
    other.close()
    assert all(np.array_equal(o1[k], o3[k]) for k in o1) and i3 == i1
    indices = {env.reset(seed=s)[1]["config_index"] for s in range(6)}
    assert len(indices) > 1
    _, info = env.reset(options={"index": 3})
    assert info["config_index"] == 3 and info["split"] == "train"


def test_reward_info_and_truncation(env):
    env.reset(seed=1)
    total_steps = 0
    while True:
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        total_steps += 1
        assert not term
        assert r == pytest.approx(-(info["distance"] + info["contact"]))
        assert info["normalized_improvement"] == pytest.approx((info["d0"] - info["distance"]) / info["d0"])
        assert info["is_success"] == (info["normalized_improvement"] >= env.task.success_threshold)
        if trunc:
            break
    assert total_steps == env.task.horizon == 50 and info["step"] == 50


def test_single_tool_actions_and_bad_actions():
    task = load_task("LiftSpread")
    e = DiffSkillEnv(task, tools="spatula", profile=PROFILE)
    sl = task.action_slices()["spatula"]
    assert e.action_space.shape == (sl.stop - sl.start,)
    full = e.full_action(np.full(e.action_space.shape, 2.0, np.float32))
    assert np.all(full[sl] == 1.0) and np.all(np.delete(full, np.arange(sl.start, sl.stop)) == 0.0)
    assert resolve_tools(task, "all")[0] == tuple(t.name for t in task.actuated_tools)
    assert resolve_tools(task, "rolling_pin") == (("rolling_pin",), ("rolling_pin",))
    with pytest.raises(ValueError):
        resolve_tools(task, "board")
    with pytest.raises(RuntimeError):
        e.step(e.action_space.sample())               # before reset
    e.reset(seed=0)
    with pytest.raises(ValueError):
        e.step(np.full(e.action_space.shape, np.nan, np.float32))
    with pytest.raises(ValueError):
        e.step(np.zeros(task.action_dim, np.float32))  # full-size action for a one-tool env
    assert e.step_count == 0
    e.close()


def test_contact_term_follows_per_tool_weights():
    """The reward's contact term is on when a contact tool has its own positive weight, even with
    the global weight 0, and off when no contact tool has any."""
    import dataclasses

    from diffskill_ros.config import ContactTerm

    task = load_task("LiftSpread")
    only_pin = dataclasses.replace(task, loss=dataclasses.replace(
        task.loss, contact_weight=0.0, contact_terms=(ContactTerm("rolling_pin", 1.0, 1.0),)))
    for tools, on in (("rolling_pin", True), ("spatula", False)):
        e = DiffSkillEnv(only_pin, tools=tools, profile=PROFILE)
        assert e.use_contact is on, tools
        e.reset(seed=0)
        info = e.step(np.zeros(e.action_space.shape, np.float32))[4]
        assert (info["contact"] > 0) is on, (tools, info["contact"])  # the pin starts above the dough
        e.close()


def test_divergence_terminates_cleanly(env, monkeypatch):
    from diffskill_ros.sim.env import SimulationDiverged
    obs0, _ = env.reset(seed=2)
    env.step(env.action_space.sample())

    def boom(action):
        raise SimulationDiverged("simulation diverged at step 2: test")

    monkeypatch.setattr(env.dough, "step", boom)
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert term and not trunc and info["diverged"] and "diverged" in info["error"]
    assert r == pytest.approx(-(info["distance"] + info["contact"]) * (env.task.horizon - 1))
    assert obs["observation"].shape == (64, 64, 4)
    with pytest.raises(RuntimeError, match="diverged"):
        env.step(env.action_space.sample())
    monkeypatch.undo()
    o, info = env.reset(seed=2)
    assert not info["diverged"] and np.array_equal(o["observation"], obs0["observation"])
    env.step(env.action_space.sample())


def test_envs_sharing_a_solver_keep_their_own_state(env):
    """Two envs of one task in one process (as in SyncVectorEnv) give the same episodes as alone."""
    acts = np.random.default_rng(0).uniform(-1, 1, (3,) + env.action_space.shape).astype(np.float32)

    def alone(seed):
        env.reset(seed=seed)
        return [env.step(a)[0]["observation"] for a in acts]

    ref_a, ref_b = alone(11), alone(12)
    other = DiffSkillEnv("LiftSpread", profile=PROFILE)
    assert other.dough.solver is env.dough.solver
    env.reset(seed=11)
    other.reset(seed=12)
    for i, a in enumerate(acts):
        assert np.array_equal(env.step(a)[0]["observation"], ref_a[i])
        assert np.array_equal(other.step(a)[0]["observation"], ref_b[i])
    other.close()


def test_vector_env_and_render():
    venv = gym.vector.SyncVectorEnv([lambda: DiffSkillEnv("Spread", profile=PROFILE, render_mode="rgb_array")
                                     for _ in range(2)])
    obs, info = venv.reset(seed=0)
    assert obs["observation"].shape == (2, 64, 64, 4)
    obs, r, term, trunc, info = venv.step(venv.action_space.sample())
    assert r.shape == (2,) and "normalized_improvement" in info
    frame = venv.envs[0].render()
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
    venv.close()
