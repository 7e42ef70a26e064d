"""Planner on hand-built feasibility / reward functions, projection, executor state machine."""

import numpy as np
import pytest
import torch

from diffskill_ros.planning import (Command, ExecutorConfig, PlannerConfig, SkillExecutor, adam_optimize,
                                    project_ball, score_terms, search_plans, tool_sequences)

torch.set_num_threads(1)

GOAL = torch.tensor([1.5, 1.5])


def feasibility(tool, a, b):
    """Tool 0 moves along x only; tool 1 along y only, and only once x >= 1 (so order matters)."""
    if tool == 0:
        return torch.exp(-((b[:, 1] - a[:, 1]) ** 2) / 0.01)
    return torch.exp(-((b[:, 0] - a[:, 0]) ** 2) / 0.01) * torch.sigmoid(10 * (a[:, 0] - 1.0))


def reward(z, g):
    return -(z - g).norm(dim=-1)


def test_tool_sequences():
    assert tool_sequences(2, 2) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert len(tool_sequences(2, 3)) == 8 and len(tool_sequences(3, 2)) == 9


def test_score_terms_match_the_reference_form():
    f = torch.tensor([[0.5, 0.001], [1.0, 0.8]])
    r = torch.tensor([-0.1, 0.3])
    score, loss = score_terms(f, r, PlannerConfig())
    want = torch.tensor([0.5 * 0.01 * np.exp(-1.0), 0.8 * 1.0])
    torch.testing.assert_close(score, want.float())
    torch.testing.assert_close(loss, -want.float() - 0.01 * f.sum(-1))


@pytest.mark.parametrize("batch", [True, False])
def test_planner_finds_the_known_best_sequence_and_subgoals(batch):
    cfg = PlannerConfig(horizon=2, n_seeds=200, iterations=300, lr=0.05, batch_sequences=batch, dtype="float32")
    res = search_plans(feasibility, reward, torch.zeros(2), GOAL, 2, cfg)
    assert res.tools == (0, 1)
    torch.testing.assert_close(res.latents[0], torch.tensor([1.5, 0.0]), atol=0.08, rtol=0)
    torch.testing.assert_close(res.latents[1], GOAL, atol=0.08, rtol=0)
    assert res.score > 0.9 and res.feasibility.min() > 0.9
    by_seq = {s.tools: s.score for s in res.sequences}
    assert set(by_seq) == {(0, 0), (0, 1), (1, 0), (1, 1)}
    assert by_seq[(0, 1)] == max(by_seq.values()) and max(by_seq[(0, 0)], by_seq[(1, 0)], by_seq[(1, 1)]) < 0.3
    assert all(s.planning_time_s > 0 for s in res.sequences) and res.planning_time_s > 0
    assert all(len(s.top_scores) == cfg.top_k and np.all(np.diff(s.top_scores) <= 0) for s in res.sequences)


def test_batched_and_per_sequence_search_agree():
    kw = dict(horizon=2, n_seeds=32, iterations=20, lr=0.05, dtype="float32")
    a = search_plans(feasibility, reward, torch.zeros(2), GOAL, 2, PlannerConfig(batch_sequences=True, **kw))
    b = search_plans(feasibility, reward, torch.zeros(2), GOAL, 2, PlannerConfig(batch_sequences=False, **kw))
    assert a.tools == b.tools
    torch.testing.assert_close(a.latents, b.latents, atol=1e-5, rtol=0)
    c = search_plans(feasibility, reward, torch.zeros(2), GOAL, 2, PlannerConfig(batch_sequences=True, **kw))
    assert torch.equal(a.latents, c.latents), "planning is not deterministic"


def test_sequence_restriction():
    cfg = PlannerConfig(horizon=2, n_seeds=16, iterations=5, dtype="float32")
    res = search_plans(feasibility, reward, torch.zeros(2), GOAL, 2, cfg, sequences=[(1, 1)])
    assert res.tools == (1, 1) and len(res.sequences) == 1
    with pytest.raises(ValueError):
        search_plans(feasibility, reward, torch.zeros(2), GOAL, 2, cfg, sequences=[(0, 2)])


def test_projection_keeps_every_latent_inside_the_ball():
    M = 2.0
    seen = []

    def outward(z):  # pulls every latent away from the origin
        seen.append(float((z.detach() ** 2).sum(-1).max()))
        return -(z ** 2).sum(dim=(1, 2))
    z0 = 3.0 * torch.randn(64, 3, 5, generator=torch.Generator().manual_seed(0))
    assert float((z0 ** 2).sum(-1).max()) > M
    res = adam_optimize(outward, z0, lambda z: project_ball(z, M), lr=0.5, iterations=50)
    assert len(seen) == 51 and max(seen) <= M * (1 + 1e-5)
    sq = (res.z ** 2).sum(-1)
    assert float(sq.max()) <= M * (1 + 1e-5) and float(sq.min()) > 0.99 * M  # pushed onto the sphere
    inner = torch.full((4, 5), 0.1)
    assert torch.equal(project_ball(inner, M), inner)


def test_bfloat16_planning_agrees():
    cfg = PlannerConfig(horizon=2, n_seeds=100, iterations=150, lr=0.05, dtype="bfloat16")
    res = search_plans(feasibility, reward, torch.zeros(2), GOAL, 2, cfg)
    assert res.tools == (0, 1) and res.dtype == "bfloat16"
    torch.testing.assert_close(res.latents[1], GOAL, atol=0.15, rtol=0)


def test_executor_commands():
    # done probability from the observation's first value; it says "done" from observation 2 on
    calls = []

    def policy(tool, obs, goal):
        calls.append((tool, float(obs.flatten()[0]), float(goal.flatten()[0])))
        return np.full(4, tool + 1.0), 1.0 if obs.flatten()[0] >= 2 else 0.0
    goals = [torch.full((1, 4, 2, 2), 10.0), torch.full((1, 4, 2, 2), 20.0)]
    ex = SkillExecutor(policy, [1, 0], goals, 4, ExecutorConfig(max_steps=3, zero_steps=2))
    kinds, n = [], 0
    while True:
        obs = torch.full((1, 4, 2, 2), float(n)) if ex.needs_observation else None
        c = ex.next(obs)
        kinds.append((c.kind, c.skill, c.tool))
        if c.kind == "finished":
            break
        if c.kind in ("act", "zero"):
            n += 1
            assert c.action.shape == (4,)
        if c.kind == "zero":
            assert not c.action.any()
    # skill 0: obs 0, 1 act; obs 2 says done -> stop; reset; 2 zero steps (obs 3, 4)
    # skill 1: obs 4 is "done" but never on the first step -> act; obs 5 done -> stop
    assert kinds == [("act", 0, 1), ("act", 0, 1), ("reset_tools", 0, 1), ("zero", 0, 1), ("zero", 0, 1),
                     ("act", 1, 0), ("reset_tools", 1, 0), ("zero", 1, 0), ("zero", 1, 0), ("finished", -1, -1)]
    assert ex.skill_steps == [2, 1] and ex.finished
    assert [c[2] for c in calls] == [10, 10, 10, 20, 20]
    with pytest.raises(ValueError):
        SkillExecutor(policy, [0], [], 4).next(None)
    fresh = SkillExecutor(policy, [0], goals[:1], 4)
    with pytest.raises(ValueError, match="observation"):
        fresh.next(None)
    assert isinstance(Command("finished", -1, -1), Command)
    # a threshold above 1: the done head never ends a skill, each runs max_steps
    never = SkillExecutor(lambda tool, obs, goal: (np.zeros(4), 1.0), [1, 0], goals, 4,
                          ExecutorConfig(max_steps=3, zero_steps=0, done_threshold=1.5))
    while not never.finished:
        never.next(torch.zeros((1, 4, 2, 2)) if never.needs_observation else None)
    assert never.skill_steps == [3, 3]
    with pytest.raises(ValueError, match="done_threshold"):
        ExecutorConfig(done_threshold=0.0)
    # a budget of its own for the last skill; the earlier ones keep max_steps
    last = SkillExecutor(lambda tool, obs, goal: (np.zeros(4), 0.0), [1, 0, 1], goals + goals[:1], 4,
                         ExecutorConfig(max_steps=3, zero_steps=0, last_max_steps=5))
    while not last.finished:
        last.next(torch.zeros((1, 4, 2, 2)) if last.needs_observation else None)
    assert last.skill_steps == [3, 3, 5]
    with pytest.raises(ValueError, match="last_max_steps"):
        ExecutorConfig(last_max_steps=-1)


def test_benches_smoke():
    from diffskill_ros.planning import bench_planner, bench_policy
    r = bench_planner(n_seeds=4, iterations=2, dtype="float32")
    assert r["sequences"] == 4 and r["planning_s_per_sequence"] > 0 and r["dtype"] == "float32"
    p = bench_policy(steps=3)
    assert p["policy_ms_per_step_median"] > 0


def test_configs_round_trip_through_parameter_names():
    from msgs_adapters import AdapterError
    from msgs_adapters.params import dataclass_to_parameters, parameters_to_dataclass
    flat = dataclass_to_parameters(PlannerConfig(n_seeds=7, dtype="float32"), "planner.")
    assert flat["planner.n_seeds"] == 7 and flat["planner.lr"] == 0.5
    back = parameters_to_dataclass(PlannerConfig, {**flat, "planner.lr": 1}, "planner.")  # int -> float
    assert back == PlannerConfig(n_seeds=7, dtype="float32", lr=1.0)
    with pytest.raises(AdapterError):
        parameters_to_dataclass(PlannerConfig, {"n_seeds": "many"})
    with pytest.raises(ValueError):
        parameters_to_dataclass(ExecutorConfig, {"max_steps": 0})


def test_auto_objective_is_the_run_directorys_planner_json(tmp_path):
    from dataclasses import dataclass, field

    from diffskill_ros.planning import resolve_for_run, score_terms
    from msgs_adapters.params import parameters_to_dataclass
    auto = PlannerConfig(objective="auto")
    assert resolve_for_run(auto, tmp_path).objective == "product"  # no planner.json: the reference
    (tmp_path / "planner.json").write_text('{"objective": "log"}')
    assert resolve_for_run(auto, tmp_path) == PlannerConfig(objective="log")
    assert resolve_for_run(PlannerConfig(objective="product"), tmp_path).objective == "product"  # explicit wins
    for bad, match in (('{"objective": "sum"}', "objective"), ('{"lr": 1}', "keys"), ("{oops", "JSON")):
        (tmp_path / "planner.json").write_text(bad)
        with pytest.raises(ValueError, match=match):
            resolve_for_run(auto, tmp_path)
    with pytest.raises(ValueError, match="resolved"):  # never planned with unresolved
        score_terms(torch.ones(2, 2), torch.zeros(2), auto)

    @dataclass(frozen=True)
    class NodeCfg:
        threads: int = 1
        planner: PlannerConfig = field(default_factory=lambda: PlannerConfig(objective="auto"))
    # A nested default instance's own values survive parameters the user did not set.
    got = parameters_to_dataclass(NodeCfg, {"planner.n_seeds": 5})
    assert got.planner.objective == "auto" and got.planner.n_seeds == 5


def test_auto_rerank_is_the_run_directorys_planner_json(tmp_path):
    from diffskill_ros.evaluate import build_parser, config_from_args
    from diffskill_ros.planning import resolve_for_run
    from diffskill_ros.planning.config import RERANK_AUTO
    auto = PlannerConfig(rerank=RERANK_AUTO)
    assert resolve_for_run(auto, tmp_path).rerank == 0  # no planner.json: the reference
    (tmp_path / "planner.json").write_text('{"rerank": 10, "objective": "log"}')
    r = resolve_for_run(auto, tmp_path)
    assert (r.rerank, r.objective) == (10, "product")  # only the 'auto' settings are taken
    assert resolve_for_run(PlannerConfig(rerank=0), tmp_path).rerank == 0  # explicit wins
    for bad in ('{"rerank": -1}', '{"rerank": 2.5}', '{"rerank": true}', '{"rerank": "10"}'):
        (tmp_path / "planner.json").write_text(bad)
        with pytest.raises(ValueError, match="rerank"):
            resolve_for_run(auto, tmp_path)
    with pytest.raises(ValueError, match="rerank"):
        PlannerConfig(rerank=-2)
    # evaluate's --rerank: 'auto' by default, an explicit M, never negative
    p = build_parser()
    assert p.parse_args(["--task", "Lift"]).rerank == RERANK_AUTO
    assert p.parse_args(["--task", "Lift", "--rerank", "7"]).rerank == 7
    (tmp_path / "planner.json").write_text('{"rerank": 4}')
    cfg = config_from_args(p.parse_args(["--task", "Lift", "--models", str(tmp_path), "--out", str(tmp_path / "o")]))
    assert cfg.planner.rerank == 4
    with pytest.raises(SystemExit):
        p.parse_args(["--task", "Lift", "--rerank", "-3"])


def test_auto_reward_scale_and_last_subgoal_are_the_run_directorys_planner_json(tmp_path):
    import numpy as np

    from diffskill_ros.evaluate import build_parser, config_from_args
    from diffskill_ros.planning import plan_goal_images, resolve_for_run, score_terms
    from diffskill_ros.planning.config import REWARD_SCALE_AUTO
    auto = PlannerConfig(reward_scale=REWARD_SCALE_AUTO, last_subgoal="auto")
    r = resolve_for_run(auto, tmp_path)  # no planner.json: the reference
    assert (r.reward_scale, r.last_subgoal) == (10.0, "decoded")
    (tmp_path / "planner.json").write_text('{"reward_scale": 40, "last_subgoal": "goal_decoded"}')
    r = resolve_for_run(auto, tmp_path)
    assert (r.reward_scale, r.last_subgoal) == (40, "goal_decoded")
    explicit = resolve_for_run(PlannerConfig(reward_scale=10.0, last_subgoal="decoded"), tmp_path)
    assert (explicit.reward_scale, explicit.last_subgoal) == (10.0, "decoded")  # explicit wins
    for bad, match in (('{"reward_scale": -1}', "reward_scale"), ('{"reward_scale": "40"}', "reward_scale"),
                       ('{"reward_scale": true}', "reward_scale"), ('{"last_subgoal": "auto"}', "last_subgoal"),
                       ('{"last_subgoal": "image"}', "last_subgoal")):
        (tmp_path / "planner.json").write_text(bad)
        with pytest.raises(ValueError, match=match):
            resolve_for_run(auto, tmp_path)
    with pytest.raises(ValueError, match="reward_scale"):
        PlannerConfig(reward_scale=-2.0)
    # never planned, nor its images chosen, with an unresolved setting
    with pytest.raises(ValueError, match="resolved"):
        score_terms(torch.ones(2, 2), torch.zeros(2), PlannerConfig(reward_scale=REWARD_SCALE_AUTO))
    with pytest.raises(ValueError, match="resolved"):
        plan_goal_images(None, torch.zeros(2, 8), (np.zeros((64, 64, 3), np.uint8), np.zeros((64, 64), np.float32)),
                         PlannerConfig(last_subgoal="auto"))
    # evaluate: 'auto' by default, the bundle's value, an explicit one wins
    p = build_parser()
    a = p.parse_args(["--task", "Lift"])
    assert (a.reward_scale, a.last_subgoal) == (REWARD_SCALE_AUTO, "auto")
    (tmp_path / "planner.json").write_text('{"reward_scale": 25.5, "last_subgoal": "goal"}')
    args = ["--task", "Lift", "--models", str(tmp_path), "--out", str(tmp_path / "o")]
    cfg = config_from_args(p.parse_args(args))
    assert (cfg.planner.reward_scale, cfg.planner.last_subgoal) == (25.5, "goal")
    cfg = config_from_args(p.parse_args(args + ["--reward-scale", "10", "--last-subgoal", "decoded"]))
    assert (cfg.planner.reward_scale, cfg.planner.last_subgoal) == (10.0, "decoded")
    for bad in ("-1", "inf", "x"):
        with pytest.raises(SystemExit):
            p.parse_args(["--task", "Lift", "--reward-scale", bad])


def test_log_objective_recovers_a_subgoal_whose_feasibility_starts_saturated_at_zero():
    """With the reference's product loss a seed whose first feasibility starts far below the floor
    gets (almost) no gradient toward it; the log objective climbs out and finds the plan."""
    def sharp(tool, a, b):  # feasible only near b = (6, 0): logits ~ -45 at the start (as on LiftSpread)
        return torch.sigmoid(10.0 * (1.5 - (b - torch.tensor([6.0, 0.0])).norm(dim=-1)))

    def rew(z, g):
        return torch.zeros(z.shape[0])
    kw = dict(horizon=1, n_seeds=16, iterations=200, lr=0.05, dtype="float32", max_sq_norm=100.0)
    prod = search_plans(sharp, rew, torch.zeros(2), GOAL, 1, PlannerConfig(**kw))
    log = search_plans(sharp, rew, torch.zeros(2), GOAL, 1, PlannerConfig(objective="log", **kw))
    assert prod.feasibility[0] < 0.01 and log.feasibility[0] > 0.9
    assert log.score > 0.9 and prod.score <= 0.0101
    # same scale of score either way: selection compares products
    score, loss = score_terms(torch.tensor([[0.5, 0.2]]), torch.tensor([-0.1]), PlannerConfig(objective="log"))
    torch.testing.assert_close(score, torch.tensor([0.1 * np.exp(-1.0)]).float())
    torch.testing.assert_close(loss, torch.tensor([-np.log(0.1) + 1.0]).float())
    with pytest.raises(ValueError, match="objective"):
        PlannerConfig(objective="sum")


def _tiny_skill_models(seed=0, feasibility_ensemble=1):
    from diffskill_ros.data import Normalization
    from diffskill_ros.models import HeadConfig, SkillModels, SkillModelsConfig
    torch.manual_seed(seed)
    cfg = SkillModelsConfig(task="LiftSpread", action_tools=("rolling_pin", "spatula"),
                            action_slices=((0, 4), (4, 10)), head=HeadConfig(hidden=(32, 24)),
                            feasibility_ensemble=feasibility_ensemble)
    models = SkillModels(cfg, Normalization(0.5, 1.2, -0.1, 0.05)).eval()
    for p in models.parameters():  # spread the logits so that both sides of the floor and ReLUs occur
        p.data.mul_(3.0)
    return models


@pytest.mark.parametrize("objective,members", [("product", 1), ("log", 1), ("log", 3)])
def test_fused_loss_and_gradient_equal_autograd(objective, members):
    """FusedHeadsLoss (chunked, hand-written input gradients) against autograd over the whole
    batch, for single feasibility heads and 3-member ensemble heads."""
    from diffskill_ros.planning.fused import FusedHeadsLoss
    from diffskill_ros.planning.search import _batch_terms
    models = _tiny_skill_models(feasibility_ensemble=members)
    cfg = PlannerConfig(horizon=3, objective=objective)
    seqs = tool_sequences(2, 3)
    N = 7
    g = torch.Generator().manual_seed(1)
    z = torch.randn(len(seqs) * N, 3, 8, generator=g, dtype=torch.float32)
    z_obs, z_goal = torch.randn(1, 8, generator=g), torch.randn(1, 8, generator=g)
    rows = torch.tensor(seqs).repeat_interleave(N, dim=0)
    zr = z.clone().requires_grad_(True)
    f, r = _batch_terms(zr, z_obs, z_goal, rows, models.feasibility_prob, models.reward_value)
    ref = score_terms(f, r, cfg)[1]
    (ref_g,) = torch.autograd.grad(ref.sum(), zr)
    low = cfg.feasibility_floor if members == 1 else 0.5  # a mean of 3 rarely falls below the floor
    assert 0.02 < float((f < low).float().mean()) < 0.95  # both branches of the clamp (or of 0.5)
    fused = FusedHeadsLoss.from_models(models, lambda f, r: score_terms(f, r, cfg)[1], chunk=3)  # splits blocks
    loss, grad = fused(z, z_obs, z_goal, seqs, N)
    torch.testing.assert_close(loss, ref.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(grad, ref_g, rtol=1e-4, atol=1e-6)
    assert float(grad.abs().max()) > 1e-3  # the check compares real gradients
    with pytest.raises(ValueError, match="rows"):
        fused(z[:-1], z_obs, z_goal, seqs, N)


def test_fused_planning_gives_the_autograd_plan():
    from diffskill_ros.planning import plan_with_models
    from diffskill_ros.planning.fused import FrozenMLP
    models = _tiny_skill_models(2)
    obs, goal = torch.rand(1, 4, 64, 64), torch.rand(1, 4, 64, 64)
    kw = dict(horizon=2, n_seeds=24, iterations=30, lr=0.1, dtype="float32")
    a = plan_with_models(models, obs, goal, PlannerConfig(fused=False, **kw))
    b = plan_with_models(models, obs, goal, PlannerConfig(fused=True, **kw))
    assert a.tools == b.tools
    torch.testing.assert_close(b.latents, a.latents, atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose([s.score for s in b.sequences], [s.score for s in a.sequences], rtol=1e-4)
    assert all(p.requires_grad for p in models.parameters())  # frozen only while planning
    with pytest.raises(ValueError, match="Linear, ReLU"):
        FrozenMLP.from_sequential(torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Tanh(), torch.nn.Linear(2, 1)))


def test_rerank_scores_the_re_encoded_subgoal_images():
    from diffskill_ros.planning import plan_with_models, subgoal_images
    from diffskill_ros.planning.search import _batch_terms
    models = _tiny_skill_models(3)
    obs, goal = torch.rand(1, 4, 64, 64), torch.rand(1, 4, 64, 64)
    kw = dict(horizon=2, n_seeds=12, iterations=5, lr=0.1, dtype="float32")
    plain = plan_with_models(models, obs, goal, PlannerConfig(**kw))
    res = plan_with_models(models, obs, goal, PlannerConfig(rerank=5, **kw))
    assert [s.search_score for s in res.sequences] == pytest.approx([s.score for s in plain.sequences])
    assert max(s.score for s in res.sequences) == res.score
    with torch.no_grad():
        z_obs, z_goal = models.encode(obs), models.encode(goal)
        for s in res.sequences:
            assert len(s.top_scores) == 5 and np.all(np.diff(s.top_scores) <= 0)
            rgb, depth = subgoal_images(models, s.top_latents[0])
            z_re = models.encode(models.observation(rgb, depth))[None]
            f, r = _batch_terms(z_re, z_obs, z_goal, torch.tensor([s.tools]), models.feasibility_prob,
                                models.reward_value)
            assert float(score_terms(f, r, PlannerConfig())[0][0]) == pytest.approx(s.score, rel=1e-3)
    assert "search_score" in res.summary(["rolling_pin", "spatula"])["sequences"][0]
    with pytest.raises(ValueError, match="rerank"):
        PlannerConfig(rerank=-2)


def test_last_subgoal_goal_hands_the_last_skill_the_goal_image_itself():
    from diffskill_ros.planning import plan_goal_images, subgoal_images
    models = _tiny_skill_models(4)
    lat = torch.randn(2, 8)
    rgb_goal = np.full((64, 64, 3), 7, np.uint8)
    depth_goal = np.full((64, 64), 0.8, np.float32)
    depth_goal[0, 0] = np.nan  # no return: passed on as is
    dec = subgoal_images(models, lat)
    same = plan_goal_images(models, lat, (rgb_goal, depth_goal), PlannerConfig())
    np.testing.assert_array_equal(same[0], dec[0])
    rgb, depth = plan_goal_images(models, lat, (rgb_goal, depth_goal), PlannerConfig(last_subgoal="goal"))
    np.testing.assert_array_equal(rgb[0], dec[0][0])
    np.testing.assert_array_equal(rgb[1], rgb_goal)
    np.testing.assert_array_equal(depth[1], depth_goal)
    np.testing.assert_array_equal(dec[0][1], subgoal_images(models, lat)[0][1])  # decoded images untouched
    with pytest.raises(ValueError, match="do not match"):
        plan_goal_images(models, lat, (rgb_goal[:32], depth_goal), PlannerConfig(last_subgoal="goal"))
    with pytest.raises(ValueError, match="last_subgoal"):
        PlannerConfig(last_subgoal="final")
    # 'goal_decoded': the goal through the VAE, the earlier subgoals as planned
    rgb, depth = plan_goal_images(models, lat, (rgb_goal, depth_goal), PlannerConfig(last_subgoal="goal_decoded"))
    rec = subgoal_images(models, models.encode(models.observation(rgb_goal, depth_goal)[None]))
    np.testing.assert_array_equal(rgb[0], dec[0][0])
    np.testing.assert_array_equal(rgb[1], rec[0][0])
    np.testing.assert_array_equal(depth[1], rec[1][0])
    assert not np.array_equal(rgb[1], dec[0][1]) and not np.array_equal(rgb[1], rgb_goal)


def test_data_latent_prior_searches_where_the_data_is():
    """latent_prior 'data': seeds and ball in the data's whitened coordinates. With m = 0, s = 1 it is
    the reference's search exactly; a goal outside the standard ball but on the data is reached."""
    from diffskill_ros.models.latent_prior import LatentPrior, standard_prior
    kw = dict(horizon=2, n_seeds=64, iterations=150, lr=0.05, dtype="float32")
    cfg = PlannerConfig(**kw)
    a = search_plans(feasibility, reward, torch.zeros(2), GOAL, 2, cfg)
    b = search_plans(feasibility, reward, torch.zeros(2), GOAL, 2, cfg, prior=standard_prior(2))
    assert a.tools == b.tools and torch.equal(a.latents, b.latents) and a.score == b.score
    # the data lie around (3, 3) +- (0.5, 2): the goal (3, 3) has ||z||^2 = 18 > M = 8
    far, prior = torch.tensor([3.0, 3.0]), LatentPrior(torch.tensor([3.0, 3.0]), torch.tensor([0.5, 2.0]), 100)
    only_one = lambda tool, a_, b_: torch.ones(a_.shape[0])  # noqa: E731 - every move feasible
    std = search_plans(only_one, reward, torch.zeros(2), far, 1, PlannerConfig(**kw))
    dat = search_plans(only_one, reward, torch.zeros(2), far, 1, PlannerConfig(**kw), prior=prior)
    assert float((std.latents[-1] - far).norm()) > 1.0  # the ball of M = 8 stops it short
    torch.testing.assert_close(dat.latents[-1], far, atol=0.05, rtol=0)
    for s in dat.sequences:  # every kept latent inside the data's ellipsoid
        u = prior.to_whitened(s.top_latents)
        assert float((u ** 2).sum(-1).max()) <= PlannerConfig().max_sq_norm * (1 + 1e-5)
    with pytest.raises(ValueError, match="dimensions"):
        search_plans(only_one, reward, torch.zeros(3), torch.zeros(3), 1, PlannerConfig(**kw), prior=prior)


def test_data_latent_prior_fused_and_autograd_agree_and_need_the_models_prior(tmp_path):
    from diffskill_ros.models.latent_prior import LatentPrior
    from diffskill_ros.planning import plan_with_models, resolve_for_run
    models = _tiny_skill_models(2)
    obs, goal = torch.rand(1, 4, 64, 64), torch.rand(1, 4, 64, 64)
    kw = dict(horizon=2, n_seeds=24, iterations=30, lr=0.1, dtype="float32", latent_prior="data")
    with pytest.raises(ValueError, match="latent prior"):
        plan_with_models(models, obs, goal, PlannerConfig(**kw))
    g = torch.Generator().manual_seed(3)
    models.latent_prior = LatentPrior(torch.randn(8, generator=g), 0.2 + torch.rand(8, generator=g), 10)
    a = plan_with_models(models, obs, goal, PlannerConfig(fused=False, **kw))
    b = plan_with_models(models, obs, goal, PlannerConfig(fused=True, **kw))
    assert a.tools == b.tools
    torch.testing.assert_close(b.latents, a.latents, atol=1e-4, rtol=1e-4)
    u = models.latent_prior.to_whitened(b.latents)
    assert float((u ** 2).sum(-1).max()) <= 8.0 * (1 + 1e-5)
    with pytest.raises(ValueError, match="resolved"):
        plan_with_models(models, obs, goal, PlannerConfig(**{**kw, "latent_prior": "auto"}))
    # planner.json names it; 'auto' takes it, an explicit choice wins
    auto = PlannerConfig(objective="auto", latent_prior="auto")
    assert resolve_for_run(auto, tmp_path).latent_prior == "standard"
    (tmp_path / "planner.json").write_text('{"latent_prior": "data"}')
    r = resolve_for_run(auto, tmp_path)
    assert (r.latent_prior, r.objective) == ("data", "product")
    assert resolve_for_run(PlannerConfig(latent_prior="standard"), tmp_path).latent_prior == "standard"
    (tmp_path / "planner.json").write_text('{"latent_prior": "wide"}')
    with pytest.raises(ValueError, match="latent_prior"):
        resolve_for_run(auto, tmp_path)
    with pytest.raises(ValueError, match="latent_prior"):
        PlannerConfig(latent_prior="wide")


def test_an_ensemble_feasibility_head_is_its_members_mean_probability():
    """FeasibilityEnsemble: forward = mean of the members' sigmoids, logits = its logit (stable
    where every member saturates); the fused planner refuses ragged member counts."""
    from diffskill_ros.models.heads import feasibility_members
    from diffskill_ros.planning.fused import FrozenMLP, FusedHeadsLoss
    models = _tiny_skill_models(feasibility_ensemble=3)
    head = models.feasibility[0]
    members = feasibility_members(head)
    assert len(members) == 3 and not torch.equal(members[0].net[0].weight, members[1].net[0].weight)
    g = torch.Generator().manual_seed(2)
    z_t, z_g = torch.randn(64, 8, generator=g), torch.randn(64, 8, generator=g)
    with torch.no_grad():
        mean = torch.stack([m(z_t, z_g) for m in members]).mean(0)
        torch.testing.assert_close(head(z_t, z_g), mean)
        torch.testing.assert_close(torch.sigmoid(head.logits(z_t, z_g)), mean)
        far = head.logits(z_t * 1e3, z_g * -1e3)
    assert torch.isfinite(far).all()
    assert any(k.startswith("feasibility.0.members.2.") for k in models.state_dict())
    one = FrozenMLP.from_sequential(members[0].net)
    with pytest.raises(ValueError, match="same number"):
        FusedHeadsLoss([[one], [one, one]], one, 1.0, 0.0, lambda f, r: f.sum(-1))


def test_executor_monitor_ends_the_plan_only_when_stopping_scores_better():
    goals = [torch.full((1, 4, 2, 2), float(i)) for i in range(3)]
    asked = []

    def monitor(skill, obs):  # stopping wins before the last skill only
        asked.append(skill)
        return (0.5, 0.4) if skill == 2 else (0.1, 0.9)

    def run(ratio):
        asked.clear()
        ex = SkillExecutor(lambda tool, obs, goal: (np.ones(4), 0.0), [0, 1, 1], goals, 4,
                           ExecutorConfig(max_steps=2, zero_steps=1, stop_ratio=ratio), monitor)
        kinds = []
        while not ex.finished:
            kinds.append(ex.next(torch.zeros((1, 4, 2, 2)) if ex.needs_observation else None).kind)
        return ex, kinds

    ex, kinds = run(1.0)
    assert asked == [1, 2] and ex.stopped_before == 2 and ex.skill_steps == [2, 2]
    assert kinds.count("act") == 4 and ex.next(None).kind == "finished"
    assert ex.monitor_log == [{"skill": 1, "stop": 0.1, "continue": 0.9}, {"skill": 2, "stop": 0.5, "continue": 0.4}]
    ex, _ = run(0.0)  # the reference: asked and logged, never acted on
    assert asked == [1, 2] and ex.stopped_before is None and ex.skill_steps == [2, 2, 2]
    ex, _ = run(1.5)  # stop only by a margin: 0.5 < 1.5 * 0.4
    assert ex.stopped_before is None and len(ex.monitor_log) == 2
    with pytest.raises(ValueError, match="monitor"):
        SkillExecutor(lambda tool, obs, goal: (np.ones(4), 0.0), [0], goals[:1], 4, ExecutorConfig(stop_ratio=1.0))
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="stop_ratio"):
            ExecutorConfig(stop_ratio=bad)


def test_models_monitor_rescores_the_rest_of_the_plan_from_the_observation():
    from diffskill_ros.planning import models_monitor
    models = _tiny_skill_models(5)
    cfg = PlannerConfig(reward_scale=3.0)
    goals = [torch.rand(1, 4, 64, 64) for _ in range(3)]
    goal, obs = torch.rand(1, 4, 64, 64), torch.rand(1, 4, 64, 64)
    tools = [1, 0, 1]
    monitor = models_monitor(models, tools, goals, goal, cfg)
    with torch.no_grad():
        z_o, z_g = models.encode(obs), models.encode(goal)
        z = models.encode(torch.cat(goals))
        stop, cont = monitor(1, obs)
        # stop: the reward of where the dough is; continue: the planner's score of skills 1, 2 from there
        assert stop == pytest.approx(float(torch.exp(3.0 * models.reward_value(z_o, z_g).clamp(max=0))), rel=1e-5)
        f = [models.feasibility_prob(0, z_o, z[1:2]), models.feasibility_prob(1, z[1:2], z[2:3])]
        want = score_terms(torch.stack([x[0] for x in f])[None], models.reward_value(z[2:3], z_g), cfg)[0]
        assert cont == pytest.approx(float(want[0]), rel=1e-5)
        # before the last skill only its own feasibility is left
        want_last = score_terms(models.feasibility_prob(1, z_o, z[2:3])[None], models.reward_value(z[2:3], z_g), cfg)[0]
        assert monitor(2, obs)[1] == pytest.approx(float(want_last[0]), rel=1e-5)
    with pytest.raises(ValueError, match="outside"):
        monitor(3, obs)
    with pytest.raises(ValueError, match="one goal per skill"):
        models_monitor(models, tools[:2], goals, goal, cfg)


def test_repeat_last_runs_the_last_skill_again_and_auto_is_the_run_directorys(tmp_path):
    import json

    from diffskill_ros.planning.config import REPEAT_AUTO
    goals = [torch.full((1, 4, 2, 2), float(i)) for i in range(2)]
    seen = []

    def policy(tool, obs, goal):
        seen.append((tool, float(goal.flatten()[0])))
        return np.zeros(4), 0.0
    ex = SkillExecutor(policy, [0, 1], goals, 4, ExecutorConfig(max_steps=2, zero_steps=1, repeat_last=2))
    kinds = []
    while not ex.finished:
        kinds.append(ex.next(torch.zeros((1, 4, 2, 2)) if ex.needs_observation else None).kind)
    # the last skill (tool 1 toward goal 1) three times, each after a reset and the settling step
    assert ex.tools == [0, 1, 1, 1] and ex.skill_steps == [2, 2, 2, 2]
    assert seen == [(0, 0.0)] * 2 + [(1, 1.0)] * 6 and kinds.count("reset_tools") == 4
    assert ExecutorConfig(repeat_last=0).skills_of([3], ["g"]) == ([3], ["g"])
    # 'auto': the run directory's planner.json, else 0; it must be resolved before it executes
    auto = ExecutorConfig().bundle_auto()
    assert auto.repeat_last == REPEAT_AUTO and auto.resolve_for_run(tmp_path).repeat_last == 0
    (tmp_path / "planner.json").write_text(json.dumps({"objective": "log", "repeat_last": 3}))
    assert auto.resolve_for_run(tmp_path).repeat_last == 3
    assert ExecutorConfig(repeat_last=1).resolve_for_run(tmp_path).repeat_last == 1  # explicit wins
    with pytest.raises(ValueError, match="resolved"):
        SkillExecutor(policy, [0], goals[:1], 4, auto)
    (tmp_path / "planner.json").write_text(json.dumps({"repeat_last": -2}))
    with pytest.raises(ValueError, match="repeat_last must be an integer >= 0"):
        auto.resolve_for_run(tmp_path)
    with pytest.raises(ValueError, match="repeat_last"):
        ExecutorConfig(repeat_last=-3)
