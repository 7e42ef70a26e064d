"""SAC/TD3 baselines (diffskill_ros.rl): features extractor, config, a short training run, loading, bench."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("gymnasium")
pytest.importorskip("stable_baselines3")

import torch  # noqa: E402
from gymnasium import spaces  # noqa: E402

from diffskill_ros.rl import RLConfig, bench_gym, load_rl_policy  # noqa: E402
from diffskill_ros.rl.__main__ import build_parser, main  # noqa: E402
from diffskill_ros.rl.features import DiffSkillCNNExtractor  # noqa: E402
from diffskill_ros.rl.train import train_rl  # noqa: E402

TINY = dict(profile="tiny", task="LiftSpread", learning_starts=50, batch_size=16, buffer_size=400,
            checkpoint_every=100, eval_episodes=1, num_threads=1, tensorboard=False)


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    """A few hundred SAC steps on the tiny profile (one module-wide run)."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("sac")
    summary = train_rl(RLConfig(algo="sac", steps=200, **TINY), out)
    return out, summary


def test_extractor_uses_the_diffskill_encoder_in_both_layouts():
    last = spaces.Dict({k: spaces.Box(0.0, 1.0, (64, 64, 4), np.float32) for k in ("observation", "desired_goal")})
    first = spaces.Dict({k: spaces.Box(0, 255, (4, 64, 64), np.uint8) for k in ("observation", "desired_goal")})
    a, b = DiffSkillCNNExtractor(last), DiffSkillCNNExtractor(first)
    assert a.channels_last and not b.channels_last and a.features_dim == 64
    assert a.encoder[0].in_channels == 8 and isinstance(a.encoder[-1], torch.nn.Tanh)
    x = torch.rand(3, 64, 64, 4)
    fa = a({"observation": x, "desired_goal": x})
    b.load_state_dict(a.state_dict())
    fb = b({"observation": x.permute(0, 3, 1, 2), "desired_goal": x.permute(0, 3, 1, 2)})
    assert fa.shape == (3, 64) and torch.allclose(fa, fb, atol=1e-6)


def test_config_round_trip_and_validation():
    cfg = RLConfig(algo="td3", indices=(0, 1), net_arch=(64, 64))
    assert RLConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    for bad in ({"algo": "ppo"}, {"batch_size": 0}, {"obs_dtype": "f16"}, {"gamma": 1.5}):
        with pytest.raises(ValueError):
            RLConfig(**bad)
    with pytest.raises(ValueError):
        RLConfig.from_dict({"nope": 1})
    args = build_parser().parse_args(["--algo", "td3", "--task", "Spread", "--steps", "5", "--net-arch", "32,32"])
    assert args.algo == "td3" and args.net_arch == (32, 32) and args.steps == 5
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0


def test_sac_run_writes_checkpoints_logs_and_curve(sac_run):
    out, summary = sac_run
    assert (out / "model.zip").is_file() and (out / "checkpoints" / "model_100_steps.zip").is_file()
    assert (out / "learning_curve.png").stat().st_size > 1000
    assert (out / "logs" / "progress.csv").is_file()
    assert len((out / "monitor" / "0.monitor.csv").read_text().splitlines()) == 2 + 4  # 200 steps = 4 episodes
    saved = json.loads((out / "summary.json").read_text())
    assert saved["episodes"] == 4 and saved["steps"] == 200 and saved["env_steps_per_s"] > 0
    assert set(saved["eval"]) == {"sac", "zero_action"}
    assert np.isfinite(saved["eval"]["sac"]["normalized_improvement_mean"])


def test_load_rl_policy_runs_in_the_env(sac_run):
    out, _ = sac_run
    policy = load_rl_policy(out)
    assert policy.algo == "sac" and policy.task_name == "LiftSpread"
    env = policy.make_env()
    obs, _ = env.reset(seed=0)
    full = policy(obs)
    assert full.shape == (env.task.action_dim,) and np.all(np.abs(full) <= 1.0)
    np.testing.assert_array_equal(full, policy(obs))               # deterministic
    rgb, depth = env.dough.render()
    obs2 = policy.observation(rgb, depth, *env.dough.goal_images())
    np.testing.assert_array_equal(policy(obs2), full)             # from DoughEnv renders, same action
    as_float = {k: v.astype(np.float32) / 255.0 for k, v in obs.items()}
    np.testing.assert_allclose(policy(as_float), full, atol=1e-6)  # float32 obs are converted
    _, r, term, trunc, _ = env.step(policy.predict(obs))
    assert np.isfinite(r) and not term
    env.close()
    ckpt = load_rl_policy(out / "checkpoints" / "model_100_steps.zip")
    assert ckpt(obs).shape == full.shape


def test_a_run_resumes_from_its_latest_checkpoint_and_refuses_other_settings(tmp_path):
    """The state a kill leaves (checkpoint at 100 steps, no final model): the same command continues."""
    torch.set_num_threads(1)
    cfg = RLConfig(algo="td3", steps=100, **{**TINY, "eval_episodes": 0})
    train_rl(cfg, tmp_path)
    latest = json.loads((tmp_path / "checkpoints" / "latest.json").read_text())
    assert latest == {"steps": 100, "model": "model_100_steps.zip", "replay_buffer": "replay_buffer.pkl"}
    for f in ("model.zip", "summary.json"):
        (tmp_path / f).unlink()
    with pytest.raises(ValueError, match="other settings.*learning_rate"):
        train_rl(RLConfig(algo="td3", steps=200, **{**TINY, "eval_episodes": 0, "learning_rate": 1e-3}), tmp_path)
    summary = train_rl(RLConfig(algo="td3", steps=200, **{**TINY, "eval_episodes": 0}), tmp_path)
    assert summary["resumed_from_steps"] == 100 and summary["segments"] == 2 and summary["episodes"] == 4
    assert (tmp_path / "monitor" / "0-r1.monitor.csv").is_file() and (tmp_path / "logs" / "progress.0.csv").is_file()
    from stable_baselines3 import TD3
    model = TD3.load(str(tmp_path / "model.zip"))
    assert model.num_timesteps == 200 and model.action_noise is not None
    assert json.loads((tmp_path / "checkpoints" / "latest.json").read_text())["steps"] == 200
    (tmp_path / "checkpoints" / "latest.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        train_rl(cfg, tmp_path)


def test_the_evaluation_harness_runs_a_trained_sac_run(sac_run, tmp_path):
    from diffskill_ros.evaluate import run_evaluation
    from diffskill_ros.evaluation import EvalConfig
    from diffskill_ros.planning import ExecutorConfig
    out, _ = sac_run
    cfg = EvalConfig(task="LiftSpread", method="sac", profile="tiny", configs=1, out=str(tmp_path), rl_run=str(out),
                     executor=ExecutorConfig(max_steps=3, zero_steps=1), ni_every=100, figure=False, video=False)
    doc = run_evaluation(cfg, log=lambda s: None)
    ep = doc["episodes"][0]
    assert doc["n"] == 1 and np.isfinite(ep["normalized_improvement"]) and ep["steps"] == 3 * 2
    assert "| sac |" in (tmp_path / "table.md").read_text()
    logs = []
    again = run_evaluation(cfg, log=logs.append)
    assert "finished earlier" in logs[0] and again["episodes"][0] == ep


def test_td3_single_tool_short_run(tmp_path):
    torch.set_num_threads(1)
    cfg = RLConfig(algo="td3", steps=100, tools="rolling_pin", **{**TINY, "eval_episodes": 0, "checkpoint_every": 0})
    summary = train_rl(cfg, tmp_path)
    assert summary["eval"] == {} and (tmp_path / "model.zip").is_file()
    policy = load_rl_policy(tmp_path)
    assert policy.algo == "td3" and policy.tools == ("rolling_pin",)
    env = policy.make_env()
    obs, _ = env.reset(seed=1)
    a = policy(obs)
    sl = env.task.action_slices()["rolling_pin"]
    assert np.all(np.delete(a, np.arange(sl.start, sl.stop)) == 0.0)
    env.close()


def test_bench_gym_reports_steps_per_second():
    r = bench_gym("LiftSpread", profile="tiny", steps=6, n_envs=2, vector="sync", warmup=1)
    assert r["single"]["steps_per_s"] > 0 and r["vectorized"]["env_steps"] == 6
    assert r["single"]["ms_sim"] > 0 and r["single"]["ms_render"] > 0 and r["single"]["ms_reward"] > 0
    d = bench_gym("LiftSpread", profile="tiny", steps=4, n_envs=2, vector="dummy", warmup=0)
    assert d["vectorized"]["kind"] == "dummy" and d["vectorized"]["env_steps_per_s"] > 0
