"""Stage-2 sampling on a hand-built buffer, and end-to-end training on tiny synthetic data (CPU)."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from diffskill_ros.data import DemoDataset, make_synthetic_dataset
from diffskill_ros.models import CheckpointError, load_skill_models
from diffskill_ros.train import TrainConfig, bench_train
from diffskill_ros.train.__main__ import build_parser, config_from_args
from diffskill_ros.train.logs import read_log
from diffskill_ros.train.prepared import PreparedData
from diffskill_ros.train.run import train_run
from diffskill_ros.train.vae_stage import COLLAPSED_LATENT_STD
from diffskill_ros.train.sampling import (
    TRAJ_GOAL, FrameIndex, best_remaining_done, feasibility_weights, sample_feasibility_batch, sample_policy_batch,
)

torch.set_num_threads(1)


@pytest.fixture
def buffer():
    """Three trajectories with T = 4, 3, 5 (frames 0-4, 5-8, 9-14)."""
    emd = np.array([5, 3, 4, 1, 2,   3, 2, 2, 1,   9, 8, 7, 6, 5, 4], np.float32)
    return FrameIndex(start=np.array([0, 5, 9]), horizon=np.array([4, 3, 5]), emd=emd)


def _traj_of(index, frame):
    return np.searchsorted(index.start, frame, side="right") - 1


def test_best_remaining_done(buffer):
    d = best_remaining_done(buffer)
    # t is done iff emd[t] <= min(emd[t:]) of its trajectory.
    np.testing.assert_array_equal(d, [0, 0, 0, 1, 1,  0, 0, 0, 1,  0, 0, 0, 0, 0, 1])


def test_hindsight_relabelling(buffer):
    rng = np.random.default_rng(0)
    done_orig = best_remaining_done(buffer)
    pb = sample_policy_batch(buffer, np.array([0, 1, 2]), 4000, rng, 1.0, done_orig)
    tr = _traj_of(buffer, pb.frame)
    np.testing.assert_array_equal(tr, pb.traj)
    assert np.all(pb.relabelled) and np.all(_traj_of(buffer, pb.goal_frame) == pb.traj)
    t, tg = pb.frame - buffer.start[tr], pb.goal_frame - buffer.start[tr]
    assert np.all(t < buffer.horizon[tr]) and np.all(tg >= t) and np.all(tg <= buffer.horizon[tr])
    np.testing.assert_array_equal(pb.done, (tg == t).astype(np.float32))  # done label: t' == t
    assert set(np.unique(tg - t)) == set(range(6))  # every future offset, including the final frame
    pb0 = sample_policy_batch(buffer, np.array([0, 1, 2]), 500, rng, 0.0, done_orig)
    assert np.all(pb0.goal_frame == TRAJ_GOAL) and not pb0.relabelled.any()
    np.testing.assert_array_equal(pb0.done, done_orig[pb0.frame])
    ph = sample_policy_batch(buffer, np.array([0, 1, 2]), 4000, rng, 0.5, done_orig)
    assert 0.45 < ph.relabelled.mean() < 0.55
    only1 = sample_policy_batch(buffer, np.array([1]), 200, rng, 0.5, done_orig)
    assert np.all(only1.traj == 1)


def test_feasibility_sampling(buffer):
    rng = np.random.default_rng(1)
    fb = sample_feasibility_batch(buffer, np.array([0, 2]), np.array([0, 1, 2]), 300, 700, 50, rng)
    assert fb.frame_t.shape == (1000,) and fb.n_random == 50
    assert np.all(fb.label[:300] == 1) and np.all(fb.label[300:] == 0)
    tp, gp = _traj_of(buffer, fb.frame_t[:300]), _traj_of(buffer, fb.frame_g[:300])
    assert np.all(tp == gp) and set(tp) <= {0, 2} and np.all(fb.frame_g[:300] >= fb.frame_t[:300])
    tn, gn = _traj_of(buffer, fb.frame_t[300:]), _traj_of(buffer, fb.frame_g[300:])
    assert np.all(tn != gn), "buffer negatives must come from another trajectory"
    assert set(gn) == {0, 1, 2}
    w = feasibility_weights(300, 700, 50)
    assert np.isclose(w.sum(), 1.0) and np.isclose(w[:300].sum(), 0.5)


def test_feasibility_sampling_after_reset_endpoints(buffer):
    F = buffer.n_frames
    fa = sample_feasibility_batch(buffer, np.array([0, 2]), np.array([0, 1, 2]), 300, 700, 0,
                                  np.random.default_rng(1), after_reset_p=1.0)
    # Every endpoint is the after-reset id (F + traj) of the pair's own trajectory for
    # positives, of another trajectory for buffer negatives; first elements stay frames.
    assert np.all(fa.frame_t < F) and np.all(fa.frame_g >= F)
    np.testing.assert_array_equal(fa.frame_g[:300] - F, _traj_of(buffer, fa.frame_t[:300]))
    assert np.all(fa.frame_g[300:] - F != _traj_of(buffer, fa.frame_t[300:]))
    assert set(fa.frame_g[300:] - F) == {0, 1, 2}
    fh = sample_feasibility_batch(buffer, np.array([0, 2]), np.array([0, 1, 2]), 2000, 2000, 0,
                                  np.random.default_rng(2), after_reset_p=0.5)
    for part in (fh.frame_g[:2000], fh.frame_g[2000:]):  # the same share in positives and negatives
        assert 0.45 < (part >= F).mean() < 0.55
    with pytest.raises(ValueError, match="after_reset_p"):
        sample_feasibility_batch(buffer, np.array([0]), np.array([0, 1]), 4, 4, 0, np.random.default_rng(0),
                                 after_reset_p=1.5)


def test_cross_tool_negatives(buffer):
    from diffskill_ros.train.sampling import sample_cross_tool_negatives
    F = buffer.n_frames
    ft, fg = sample_cross_tool_negatives(buffer, np.array([1, 2]), np.array([0]), 4000, np.random.default_rng(3),
                                         after_reset_p=0.3)
    assert ft.shape == fg.shape == (4000,) and np.all(ft < F)
    a_t, a_g, b_t, b_g = ft[:2000], fg[:2000], ft[2000:], fg[2000:]
    # Other tools' transitions: a transition of trajectory 1 or 2, the endpoint strictly later in it.
    tr = _traj_of(buffer, a_t)
    assert set(tr) == {1, 2} and np.all(a_t - buffer.start[tr] < buffer.horizon[tr])
    after = a_g >= F
    assert 0.25 < after.mean() < 0.35 and np.all(a_g[after] - F == tr[after])
    assert np.all(_traj_of(buffer, a_g[~after]) == tr[~after]) and np.all(a_g[~after] > a_t[~after])
    assert np.any(a_g[~after] - buffer.start[tr[~after]] == buffer.horizon[tr[~after]])
    # Own results from the other tools' starts: o_0 of trajectory 1 or 2 -> a later frame of trajectory 0.
    assert set(b_t) == {buffer.start[1], buffer.start[2]}
    after = b_g >= F
    assert np.all(b_g[after] == F + 0)
    assert set(b_g[~after]) == {1, 2, 3, 4}


def _pca_latents(models, data, batch=512):
    """Stand-in for a well-trained VAE's cached latents: 8-d PCA of the frames, unit variance.

    A tiny test cannot afford the VAE epochs that make latents informative; stage 2's sampling and
    losses are what these tests check, so they run on latents that carry the scene's information.
    """
    x = torch.cat([data.obs.float().flatten(1), data.goals.float().flatten(1)]).numpy().astype(np.float64)
    mean = x.mean(0)
    _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
    z = (x - mean) @ vt[:8].T
    z = torch.from_numpy((z / z.std(0)).astype(np.float32))
    return z[: data.obs.shape[0]], z[data.obs.shape[0]:]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    make_synthetic_dataset(root / "data", n_traj=40, T=4, seed=0)
    cfg = TrainConfig(vae_epochs=3, skill_epochs=12, bc_epochs=1, batch_size=32, vae_batch_size=32,
                      n_buffer_neg=64, n_random_neg=64, head_hidden=(64, 64), tensorboard=False, progress=False)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("diffskill_ros.train.skills_stage.cache_latents", _pca_latents)
        metrics = train_run(root / "data", root / "run", cfg)
    return root, cfg, metrics


def _curve(rows, stage, split, name):
    return [float(r["value"]) for r in rows if (r["stage"], r["split"], r["name"]) == (stage, split, name)]


def test_stages_run_and_losses_go_down(tiny_run):
    root, cfg, m = tiny_run
    rows = read_log(root / "run" / "log.csv")
    for stage, name in (("vae", "loss"), ("skills", "total"), ("skills", "feas_0"), ("skills", "reward")):
        c = _curve(rows, stage, "train", name)
        assert len(c) >= 3 and np.mean(c[-2:]) < c[0], f"{stage}/{name} did not go down: {c}"
    for f in ("vae.safetensors", "skills.safetensors", "bc.safetensors", "checkpoint.json", "metrics.json",
              "loss_curves.png", "vae_grid.png", "log.csv"):
        assert (root / "run" / f).is_file(), f
    for k in ("vae_recon_mse", "reward_mse", "feas_acc", "action_mse/spatula", "action_mse/rolling_pin"):
        assert np.isfinite(m[k]), k
    assert m["checkpoint_bytes"] <= 10 * 1024 * 1024


def test_feasibility_better_than_chance(tiny_run):
    _, _, m = tiny_run
    for tool in ("rolling_pin", "spatula"):
        # Balanced accuracy over positives and (buffer + random) negatives, and buffer negatives
        # alone (the hard ones: real observations of other demos).
        assert m[f"feas_acc/{tool}"] > 0.7, m
        assert m[f"feas_acc_buffer_neg/{tool}"] > 0.5 and m[f"feas_acc_pos/{tool}"] > 0.5, m


def test_trained_run_loads(tiny_run):
    root, _, m = tiny_run
    models = load_skill_models(root / "run", parts=("vae", "skills", "bc"),
                               expected_manifest_digest=m["dataset_manifest_sha256"])
    assert models.config.action_tools == ("rolling_pin", "spatula")
    doc = json.loads((root / "run" / "checkpoint.json").read_text())
    assert doc["extra"]["train_config"]["w_feasibility"] == 10.0


def test_mined_negatives_make_the_heads_harder_to_fool(tiny_run, tmp_path):
    import shutil
    root, cfg, m = tiny_run
    shutil.copytree(root / "run", tmp_path / "run")
    mined = dataclasses.replace(cfg, stage="skills", n_mined_neg=64, mined_steps=10)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("diffskill_ros.train.skills_stage.cache_latents", _pca_latents)
        m2 = train_run(root / "data", tmp_path / "run", mined)
    for tool in ("rolling_pin", "spatula"):
        # The planner's optimiser (100 Adam steps from N(0, I)) finds less confidence after
        # training against it, and the demos' transitions are still told apart.
        assert m2[f"feas_mined/{tool}"] < m[f"feas_mined/{tool}"] - 0.1, (m2, m)
        assert m2[f"feas_acc/{tool}"] > 0.7 and m2[f"feas_acc_pos/{tool}"] > 0.5, m2
    # Mined (and random) where a latent_prior='data' planner searches: less confidence there.
    shutil.copytree(root / "run", tmp_path / "run_data")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("diffskill_ros.train.skills_stage.cache_latents", _pca_latents)
        m3 = train_run(root / "data", tmp_path / "run_data", dataclasses.replace(mined, neg_latent_prior="data"))
    for tool in ("rolling_pin", "spatula"):
        # (mining on z does not teach it: on the tiny run it leaves f there at 0.2-0.26, data 0.016)
        assert m3[f"feas_mined_data/{tool}"] < 0.5 * min(m[f"feas_mined_data/{tool}"], m2[f"feas_mined_data/{tool}"])
        assert m3[f"feas_acc_pos/{tool}"] > 0.5, m3


def test_feasibility_report(tiny_run, capsys):
    from diffskill_ros.train.feasibility_report import feasibility_report, main
    root, _, _ = tiny_run
    rep = feasibility_report(root / "data", root / "run")
    assert rep.tools == ("rolling_pin", "spatula") and rep.groups == ("rolling_pin", "spatula")
    assert rep.mean.shape == (2, 2, 2, 2) and ((rep.mean >= 0) & (rep.mean <= 1)).all()
    # One cell by hand: the spatula's head from the rolling-pin demos' starts to the spatula demos' after-reset frames.
    ds = DemoDataset.load(root / "data")
    models = load_skill_models(root / "run", parts=("vae", "skills"))
    data = PreparedData.from_dataset(ds)
    a, b = np.flatnonzero(ds.tool_id == 0), np.flatnonzero(ds.tool_id == 1)
    with torch.no_grad():
        za = models.vae.encode(data.frames(ds.start[a]))[0]
        zb = models.vae.encode(data.after[torch.from_numpy(b)].float())[0]
        want = models.feasibility_prob(1, za.repeat_interleave(b.size, 0), zb.repeat(a.size, 1)).mean()
    assert abs(rep.mean[1, 0, 1, 1] - float(want)) < 1e-5
    assert rep.own.shape == (2, 2, 2) and ((rep.own >= 0) & (rep.own <= 1)).all()
    assert main(["--data", str(root / "data"), "--models", str(root / "run")]) == 0
    assert "f_spatula(o_0 of row, endpoint of column)" in capsys.readouterr().out
    assert main(["--data", str(root / "data"), "--models", str(root / "nope")]) == 2


def test_skills_stage_continues_a_run_and_checks_data(tiny_run, tmp_path):
    root, cfg, _ = tiny_run
    with pytest.raises(CheckpointError, match="stage vae"):
        train_run(root / "data", tmp_path / "fresh", TrainConfig(stage="skills", progress=False, tensorboard=False))
    other = tmp_path / "other"
    make_synthetic_dataset(other, n_traj=40, T=4, seed=1)
    with pytest.raises(CheckpointError, match="dataset manifest"):
        train_run(other, root / "run", dataclasses.replace(cfg, stage="skills"))


def test_policy_ensemble_retrains_skills_on_a_run_and_bc_keeps_its_count(tiny_run, tmp_path):
    import shutil

    from diffskill_ros.models.policy import PolicyEnsemble, policy_members
    root, cfg, m1 = tiny_run
    run = tmp_path / "ens"
    shutil.copytree(root / "run", run)
    ens = dataclasses.replace(cfg, stage="skills", policy_ensemble=3)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("diffskill_ros.train.skills_stage.cache_latents", _pca_latents)
        m3 = train_run(root / "data", run, ens)
    doc = json.loads((run / "checkpoint.json").read_text())
    # the VAE and the BC baseline stay listed (their shapes did not change), skills are rewritten
    assert doc["config"]["policy_ensemble"] == 3 and set(doc["weights"]) == {"vae", "skills", "bc"}
    models = load_skill_models(run, parts=("vae", "skills", "bc"), expected_manifest_digest=m3["dataset_manifest_sha256"])
    pol = models.policies[1]
    assert isinstance(pol, PolicyEnsemble) and len(pol.members) == 3
    w = [mem.action_head[0].weight for mem in policy_members(pol)]
    assert not torch.equal(w[0], w[1]) and not torch.equal(w[1], w[2])
    x, g = torch.rand(2, 4, 64, 64), torch.rand(2, 4, 64, 64)
    a, d = pol(x, g)
    outs = pol.member_outputs(x, g)
    assert torch.allclose(a, torch.stack([o[0] for o in outs]).mean(0))
    assert torch.allclose(d, torch.stack([o[1] for o in outs]).mean(0))
    for tool in ("rolling_pin", "spatula"):  # the mean's squared error is at most the members' mean one
        assert m3[f"action_mse/{tool}"] <= m3[f"action_mse_member_mean/{tool}"] + 1e-7
        assert np.isfinite(m3[f"action_mse/{tool}"]) and f"action_mse_member_mean/{tool}" not in m1
    # a 'bc' continuation at the default count keeps the skills' ensemble and weights
    train_run(root / "data", run, dataclasses.replace(cfg, stage="bc"))
    doc = json.loads((run / "checkpoint.json").read_text())
    assert doc["config"]["policy_ensemble"] == 3 and "skills" in doc["weights"]
    with pytest.raises(ValueError, match="policy_ensemble"):
        TrainConfig(policy_ensemble=0)


def test_feasibility_ensemble_trains_members_apart_and_the_planner_uses_their_mean(tiny_run, tmp_path):
    """Skills retrained with 3-member feasibility heads on a run's VAE: the members differ, each
    keeps its own best epoch, the checkpoint reloads as an ensemble, a 'bc' continuation keeps
    it, and the planner runs on it (fused and autograd paths agree)."""
    import shutil

    from diffskill_ros.models.heads import FeasibilityEnsemble, feasibility_members
    from diffskill_ros.planning import PlannerConfig, plan_with_models
    root, cfg, m1 = tiny_run
    run = tmp_path / "fens"
    shutil.copytree(root / "run", run)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("diffskill_ros.train.skills_stage.cache_latents", _pca_latents)
        m3 = train_run(root / "data", run, dataclasses.replace(cfg, stage="skills", feasibility_ensemble=3))
    models = load_skill_models(run, parts=("vae", "skills"), expected_manifest_digest=m3["dataset_manifest_sha256"])
    head = models.feasibility[0]
    assert isinstance(head, FeasibilityEnsemble) and models.config.feasibility_ensemble == 3
    w = [m.net[0].weight for m in feasibility_members(head)]
    assert not torch.equal(w[0], w[1]) and not torch.equal(w[1], w[2])
    assert m3["feas_acc"] > 0.6 and np.isfinite(m3["feas_mined/rolling_pin"])
    assert _curve(read_log(run / "log.csv"), "skills", "val", "feas_0")  # the members' mean loss is logged as the head's
    train_run(root / "data", run, dataclasses.replace(cfg, stage="bc"))
    doc = json.loads((run / "checkpoint.json").read_text())
    assert doc["config"]["feasibility_ensemble"] == 3 and "skills" in doc["weights"] and "bc" in doc["weights"]
    obs, goal = torch.rand(1, 4, 64, 64), torch.rand(1, 4, 64, 64)
    kw = dict(horizon=2, n_seeds=16, iterations=10, lr=0.1, dtype="float32")
    a = plan_with_models(models, obs, goal, PlannerConfig(fused=False, **kw))
    b = plan_with_models(models, obs, goal, PlannerConfig(fused=True, **kw))
    assert a.tools == b.tools and b.score == pytest.approx(a.score, rel=1e-4)
    with pytest.raises(ValueError, match="feasibility_ensemble"):
        TrainConfig(feasibility_ensemble=0)


def test_policy_weight_decay_changes_only_the_policies_so_plans_stay_reusable(tiny_run, tmp_path):
    """Skills retrained with and without policy decay from the same VAE and seed: the heads are
    bitwise equal (the decay reaches the policies only, and at 0 it is plain Adam), the policies'
    weights are smaller with it."""
    import shutil

    from diffskill_ros.models.checkpoint import planning_weights_digest
    root, cfg, _ = tiny_run
    runs = {}
    for wd in (0.0, 2.0):
        run = runs[wd] = tmp_path / f"wd{wd}"
        shutil.copytree(root / "run", run)
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr("diffskill_ros.train.skills_stage.cache_latents", _pca_latents)
            train_run(root / "data", run, dataclasses.replace(cfg, stage="skills", skill_epochs=3, policy_weight_decay=wd))
    a, b = (load_skill_models(runs[w], parts=("vae", "skills")).state_dict() for w in (0.0, 2.0))
    heads = [k for k in a if k.startswith(("feasibility.", "reward."))]
    assert heads and all(torch.equal(a[k], b[k]) for k in heads)
    assert planning_weights_digest(runs[0.0]) == planning_weights_digest(runs[2.0]) is not None
    mats = [k for k in a if k.startswith("policies.") and a[k].ndim >= 2]
    assert sum(float(b[k].norm()) for k in mats) < sum(float(a[k].norm()) for k in mats)
    doc = json.loads((runs[2.0] / "checkpoint.json").read_text())
    assert doc["extra"]["train_config_by_stage"]["skills"]["policy_weight_decay"] == 2.0


def test_skills_retrained_with_other_policy_strides_keep_the_vae_and_drop_a_stale_bc(tiny_run, tmp_path):
    """Strides shape the skill policies and BC, not the VAE: a skills continuation loads and keeps
    the stored VAE, stops listing the BC trained on the old architecture; 'bc' then keeps the strides."""
    import shutil
    root, cfg, _ = tiny_run
    run = tmp_path / "strides"
    shutil.copytree(root / "run", run)
    vae_sha = json.loads((run / "checkpoint.json").read_text())["weights"]["vae"]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("diffskill_ros.train.skills_stage.cache_latents", _pca_latents)
        train_run(root / "data", run, dataclasses.replace(cfg, stage="skills", policy_strides=(2, 2, 1, 1)))
    doc = json.loads((run / "checkpoint.json").read_text())
    assert doc["config"]["policy"]["conv_strides"] == [2, 2, 1, 1]
    assert set(doc["weights"]) == {"vae", "skills"} and doc["weights"]["vae"] == vae_sha
    from diffskill_ros.models.policy import policy_members
    convs = [m for m in policy_members(load_skill_models(run, parts=("vae", "skills")).policies[0])[0].encoder
             if isinstance(m, torch.nn.Conv2d)]
    assert [c.stride for c in convs] == [(2, 2), (2, 2), (1, 1), (1, 1)]
    train_run(root / "data", run, dataclasses.replace(cfg, stage="bc"))  # default strides on the command line
    doc = json.loads((run / "checkpoint.json").read_text())
    assert doc["config"]["policy"]["conv_strides"] == [2, 2, 1, 1] and set(doc["weights"]) == {"vae", "skills", "bc"}
    load_skill_models(run, parts=("vae", "skills", "bc"))


@pytest.mark.parametrize("extra", [{}, {"n_mined_neg": 8, "mined_steps": 3, "feas_after_reset_p": 0.5,
                                    "n_cross_tool_neg": 8, "policy_shift": 2}],
                         ids=["reference", "mined+after_reset+cross_tool+shift"])
def test_training_is_reproducible(tmp_path, extra):
    make_synthetic_dataset(tmp_path / "d", n_traj=3, T=3, seed=0)
    cfg = TrainConfig(vae_epochs=1, skill_epochs=1, bc_epochs=1, batch_size=8, vae_batch_size=16, n_buffer_neg=16,
                      n_random_neg=16, head_hidden=(32,), tensorboard=False, progress=False, **extra)
    a = train_run(tmp_path / "d", tmp_path / "a", cfg)
    b = train_run(tmp_path / "d", tmp_path / "b", cfg)
    keys = [k for k in a if isinstance(a[k], float) and not k.endswith(("_wall_s", "_per_s"))]
    assert keys and all(a[k] == b[k] or (np.isnan(a[k]) and np.isnan(b[k])) for k in keys)
    ta = load_skill_models(tmp_path / "a", parts=("vae", "skills", "bc")).state_dict()
    tb = load_skill_models(tmp_path / "b", parts=("vae", "skills", "bc")).state_dict()
    assert all(torch.equal(ta[k], tb[k]) for k in ta)


def test_vae_beta_sets_the_latent_spread_and_a_continued_run_keeps_it(tmp_path, capsys):
    make_synthetic_dataset(tmp_path / "d", n_traj=4, T=3, seed=0)
    base = TrainConfig(stage="vae", vae_epochs=4, vae_batch_size=8, tensorboard=False, progress=False)
    spread = {}
    for beta in (0.001, 100.0):
        m = train_run(tmp_path / "d", tmp_path / f"b{beta}", dataclasses.replace(base, vae_beta=beta))
        spread[beta] = m["vae_latent_std_mean"]
        assert 0 <= m["vae_latent_std_min"] <= m["vae_latent_std_mean"]
        doc = json.loads((tmp_path / f"b{beta}" / "checkpoint.json").read_text())
        assert doc["config"]["vae"]["beta"] == beta
    # A strong KL pulls every latent onto the prior's mean, and training says so. (A few epochs on
    # a tiny set leave even the weak KL's latents close together, so only the ratio is checked.)
    assert spread[100.0] < COLLAPSED_LATENT_STD and spread[0.001] > 10 * spread[100.0], spread
    assert "barely vary" in capsys.readouterr().out
    # The skills stage, at the default beta, continues the beta-0.001 run (beta only shapes VAE training).
    skills = TrainConfig(stage="skills", skill_epochs=1, batch_size=8, n_buffer_neg=8, n_random_neg=8,
                         reward_bank_pairs=16, reward_bank_val_pairs=8, tensorboard=False, progress=False)
    train_run(tmp_path / "d", tmp_path / "b0.001", skills)
    doc = json.loads((tmp_path / "b0.001" / "checkpoint.json").read_text())
    assert doc["config"]["vae"]["beta"] == 0.001 and "skills" in doc["weights"]
    with pytest.raises(ValueError, match="vae_beta"):
        TrainConfig(vae_beta=-1.0)


def test_vae_warm_start_from_another_dataset_run(tmp_path):
    """``vae_init``: stage 1 starts from another run's VAE (trained on a smaller dataset); at zero
    epochs the new run's VAE is that one, on the new dataset's manifest; bad sources fail clearly."""
    make_synthetic_dataset(tmp_path / "small", n_traj=4, T=3, seed=0)
    make_synthetic_dataset(tmp_path / "big", n_traj=6, T=3, seed=1)
    base = TrainConfig(stage="vae", vae_epochs=2, vae_batch_size=8, tensorboard=False, progress=False)
    train_run(tmp_path / "small", tmp_path / "a", base)
    m = train_run(tmp_path / "big", tmp_path / "b", dataclasses.replace(base, vae_epochs=0, vae_init=str(tmp_path / "a")))
    a, b = load_skill_models(tmp_path / "a", parts=("vae",)), load_skill_models(tmp_path / "b", parts=("vae",))
    for k, v in a.vae.state_dict().items():
        torch.testing.assert_close(b.vae.state_dict()[k], v, rtol=0, atol=0)
    doc = json.loads((tmp_path / "a" / "checkpoint.json").read_text())
    assert m["vae_init"] == str(tmp_path / "a") and m["vae_init_sha256"] == doc["weights"]["vae"]
    assert json.loads((tmp_path / "b" / "checkpoint.json").read_text())["dataset_manifest_sha256"] != \
        doc["dataset_manifest_sha256"]
    # Without it the VAE starts fresh, elsewhere.
    fresh = train_run(tmp_path / "big", tmp_path / "c", dataclasses.replace(base, vae_epochs=0))
    assert "vae_init" not in fresh
    c = load_skill_models(tmp_path / "c", parts=("vae",))
    assert any(not torch.equal(c.vae.state_dict()[k], v) for k, v in a.vae.state_dict().items() if v.is_floating_point())
    with pytest.raises(CheckpointError, match="not found"):
        train_run(tmp_path / "big", tmp_path / "d", dataclasses.replace(base, vae_init=str(tmp_path / "none")))
    with pytest.raises(ValueError, match="warm-starts the 'vae' stage"):
        TrainConfig(stage="skills", vae_init=str(tmp_path / "a"))


def test_cli_parser():
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["--help"])
    assert e.value.code == 0
    assert config_from_args(build_parser().parse_args(["--data", "d", "--out", "o", "--vae-beta", "0.1"])).vae_beta == 0.1
    cfg = config_from_args(build_parser().parse_args(
        ["--data", "d", "--out", "o", "--stage", "vae", "--epochs", "3", "--bc-epochs", "1", "--head-hidden", "1024,1024"]))
    assert (cfg.stage, cfg.vae_epochs, cfg.skill_epochs, cfg.bc_epochs, cfg.head_hidden) == ("vae", 3, 3, 1, (1024, 1024))
    assert cfg.skill_by_stage == () and cfg.policy_shift == 0 and cfg.vae_init is None
    assert config_from_args(build_parser().parse_args(["--data", "d", "--out", "o", "--vae-init", "runs/a"])).vae_init \
        == "runs/a"
    assert config_from_args(build_parser().parse_args(["--data", "d", "--out", "o", "--policy-shift", "4"])).policy_shift == 4
    with pytest.raises(ValueError, match="policy_shift"):
        TrainConfig(policy_shift=-1)
    assert config_from_args(build_parser().parse_args(["--data", "d", "--out", "o", "--policy-weight-decay", "0.01"])) \
        .policy_weight_decay == 0.01
    with pytest.raises(ValueError, match="policy_weight_decay"):
        TrainConfig(policy_weight_decay=float("nan"))
    cfg = config_from_args(build_parser().parse_args(["--data", "d", "--out", "o", "--skill-by-stage", "uncut=knife",
                                                      "cut=gripper"]))
    assert cfg.skill_by_stage == (("uncut", "knife"), ("cut", "gripper"))
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--data", "d", "--out", "o", "--skill-by-stage", "uncut"])


def test_bench_train_smoke():
    r = bench_train(n_configs=2, horizon=4, vae_epochs=1, skill_epochs=1, bc_epochs=1)
    assert set(r["stages"]) == {"vae", "skills", "bc"}
    assert all(s["samples_per_s"] > 0 and s["wall_s"] > 0 for s in r["stages"].values())
    assert r["projected_full_training_s"] > 0 and 0 < r["policy_shift_ms_per_batch"] < 1e4
    assert r["finetune"]["samples_per_s"] > 0 and r["finetune"]["tools"] == ["rolling_pin"]


def test_policy_goals_swap_in_reconstructions_where_asked(tmp_path):
    from diffskill_ros.data import DemoDataset
    from diffskill_ros.train.prepared import PreparedData
    from diffskill_ros.train.sampling import PolicyBatch
    from diffskill_ros.train.skills_stage import _Reconstructions, policy_goals

    make_synthetic_dataset(tmp_path / "d", n_traj=3, T=3, seed=0)
    data = PreparedData.from_dataset(DemoDataset.load(tmp_path / "d"))
    # "reconstructions" that are recognisably not the images: constant -(frame id) / -(100 + traj)
    rf = -torch.arange(data.obs.shape[0], dtype=torch.float16).view(-1, 1, 1, 1).expand_as(data.obs).clone()
    rg = -(100 + torch.arange(data.goals.shape[0], dtype=torch.float16)).view(-1, 1, 1, 1).expand_as(data.goals).clone()
    recon = _Reconstructions(rf, rg)
    pb = PolicyBatch(traj=np.array([0, 1, 2, 0]), frame=np.array([0, 4, 8, 1]), goal_frame=np.array([TRAJ_GOAL, 5, TRAJ_GOAL, 2]),
                     done=np.zeros(4, np.float32), relabelled=np.array([False, True, False, True]))
    mask = np.array([True, True, False, False])
    g = policy_goals(data, pb, recon, mask)
    plain = data.goal_images(pb.traj, pb.goal_frame)
    assert float(g[0].mean()) == -100.0 and float(g[1].mean()) == -5.0  # traj 0's goal, frame 5
    assert torch.equal(g[2:], plain[2:])
    assert torch.equal(policy_goals(data, pb), plain)


def test_goal_reconstruction_training_reports_both_goal_kinds(tmp_path):
    make_synthetic_dataset(tmp_path / "d", n_traj=3, T=3, seed=0)
    cfg = TrainConfig(vae_epochs=1, skill_epochs=1, bc_epochs=1, batch_size=8, vae_batch_size=16, n_buffer_neg=16,
                      n_random_neg=16, head_hidden=(32,), tensorboard=False, progress=False, goal_recon_p=0.5)
    m = train_run(tmp_path / "d", tmp_path / "a", cfg)
    for tool in ("rolling_pin", "spatula"):
        assert np.isfinite(m[f"action_mse/{tool}"]) and np.isfinite(m[f"action_mse_recon_goal/{tool}"])
    with pytest.raises(ValueError, match="goal_recon_p"):
        TrainConfig(goal_recon_p=1.5)


def test_reward_bank_distances_cache_and_relabelled_training(tmp_path):
    from diffskill_ros.config import LossConfig
    from diffskill_ros.data.dataset import DemoDataset
    from diffskill_ros.losses.sinkhorn import loss_kwargs, sinkhorn_distance
    from diffskill_ros.train.reward_bank import build_reward_bank

    make_synthetic_dataset(tmp_path / "d", n_traj=4, T=3, seed=0, particles=True)
    ds = DemoDataset.load(tmp_path / "d")
    trajs = np.arange(ds.n_traj)
    loss = LossConfig()
    bank = build_reward_bank(ds, trajs, 12, loss, seed=0, cache=tmp_path / "bank.npz")
    assert len(bank) == 12 and np.all(ds.traj_of_frame[bank.frame] != bank.goal_traj)
    # Each value is the Sinkhorn distance of that frame's particles to that goal's (64 points < subsample).
    for i in (0, 5, 11):
        tr = ds.traj_of_frame[bank.frame[i]]
        x = torch.from_numpy(ds.particles[tr][bank.frame[i] - ds.start[tr]])
        y = torch.from_numpy(ds.goal_particles[bank.goal_traj[i]])
        # batched calls share geomloss's diameter estimate: ~1e-3 relative from per-pair calls
        assert np.isclose(bank.emd[i], float(sinkhorn_distance(x, y, **loss_kwargs(loss))), rtol=5e-3)
    assert bank.emd.min() >= 0 and bank.emd.std() > 0
    stamp = (tmp_path / "bank.npz").stat().st_mtime_ns
    again = build_reward_bank(ds, trajs, 12, loss, seed=0, cache=tmp_path / "bank.npz")
    assert (tmp_path / "bank.npz").stat().st_mtime_ns == stamp  # loaded, not recomputed
    np.testing.assert_array_equal(again.emd, bank.emd)
    other = build_reward_bank(ds, trajs, 6, loss, seed=0, cache=tmp_path / "bank.npz")  # other settings: recomputed
    assert len(other) == 6

    cfg = TrainConfig(vae_epochs=1, skill_epochs=2, bc_epochs=0, batch_size=8, vae_batch_size=16, n_buffer_neg=16,
                      n_random_neg=16, head_hidden=(32,), tensorboard=False, progress=False, reward_relabel_p=0.5,
                      reward_bank_pairs=40, reward_bank_val_pairs=8, val_fraction=0.5, stage="all")
    m = train_run(tmp_path / "d", tmp_path / "run", cfg)
    assert m["reward_bank_pairs"] == 40 and np.isfinite(m["reward_rmse_relabelled"])
    doc = json.loads((tmp_path / "run" / "checkpoint.json").read_text())
    assert set(doc["extra"]["train_config_by_stage"]) == {"vae", "skills", "bc"}
    assert doc["extra"]["train_config_by_stage"]["skills"]["reward_relabel_p"] == 0.5
    assert (tmp_path / "run" / "reward_bank_train.npz").is_file()
    # Without relabelling the held-out relabelled metric is still reported (same val bank).
    m0 = train_run(tmp_path / "d", tmp_path / "run0", dataclasses.replace(cfg, reward_relabel_p=0.0))
    assert "reward_bank_pairs" not in m0 and np.isfinite(m0["reward_rmse_relabelled"])
    assert not (tmp_path / "run0" / "reward_bank_train.npz").exists()
    # The bank has its own random stream: only the reward head differs between the two runs.
    wa = load_skill_models(tmp_path / "run", parts=("vae", "skills")).state_dict()
    wb = load_skill_models(tmp_path / "run0", parts=("vae", "skills")).state_dict()
    for prefix in ("vae.", "policies.", "feasibility."):
        assert all(torch.equal(wa[k], wb[k]) for k in wa if k.startswith(prefix)), prefix
    assert not all(torch.equal(wa[k], wb[k]) for k in wa if k.startswith("reward."))
    # Data without particles: a clear error when relabelling is asked for.
    make_synthetic_dataset(tmp_path / "old", n_traj=3, T=3, seed=0)
    with pytest.raises(ValueError, match="particles"):
        train_run(tmp_path / "old", tmp_path / "run_old", cfg)
    with pytest.raises(ValueError, match="reward_relabel_p"):
        TrainConfig(reward_relabel_p=2.0)


class _BumpHead(torch.nn.Module):
    """A feasibility head that is confident only near z_g = c (and ignores z_t)."""

    def __init__(self, c):
        super().__init__()
        self.c = torch.nn.Parameter(torch.as_tensor(c, dtype=torch.float32))

    def logits(self, z_t, z_g):
        return 4.0 - ((z_g - self.c) ** 2).sum(-1)


def test_mined_negatives_find_where_the_head_is_confident():
    from diffskill_ros.train.mined import mine_feasible_pairs
    c = torch.tensor([1.5, -1.0, 0.5, 0.0])
    head = _BumpHead(c)
    z_start = torch.randn(5, 4, generator=torch.Generator().manual_seed(0))
    gen = torch.Generator().manual_seed(1)
    zt, zg = mine_feasible_pairs(head, z_start, 41, steps=60, lr=0.5, max_sq_norm=8.0, gen=gen)
    assert zt.shape == zg.shape == (41, 4) and not zt.requires_grad
    f0 = torch.sigmoid(head.logits(zt, torch.randn(41, 4, generator=gen))).mean()
    f = torch.sigmoid(head.logits(zt, zg))
    assert f.min() > 0.95 > f0, (f.min(), f0)  # the optimiser found the head's confident region
    torch.testing.assert_close(zt[:20], z_start[torch.arange(20) % 5])  # first half: real starts, fixed
    assert (zg.norm(dim=1) ** 2 <= 8.0 + 1e-4).all() and (zt.norm(dim=1) ** 2 <= 8.0 + 1e-4).all()
    assert head.c.grad is None
    # Outside the ball the optimiser stops at its boundary.
    far = _BumpHead(torch.tensor([5.0, 0.0, 0.0, 0.0]))
    _, zg = mine_feasible_pairs(far, z_start, 8, steps=80, lr=0.5, max_sq_norm=8.0, gen=gen)
    torch.testing.assert_close(zg.norm(dim=1), torch.full((8,), 8.0 ** 0.5), atol=1e-3, rtol=0)


def test_mined_negatives_search_where_a_data_prior_planner_does():
    """With a latent prior the mining runs on u = (z - m) / s: a bump at m + s * u_c, outside the
    ball of z but inside the ball of u, is reached; every mined latent is m + s * u with ||u||^2 <= M."""
    from diffskill_ros.models.latent_prior import LatentPrior
    from diffskill_ros.train.mined import mine_feasible_pairs
    m, s = torch.tensor([4.0, -3.0, 0.0, 2.0]), torch.tensor([0.5, 2.0, 1.0, 0.25])
    prior = LatentPrior(m, s)
    c = prior.to_latent(torch.tensor([1.0, 0.5, -1.0, 0.0]))   # ||c||^2 = 30.5 > 8, ||u_c||^2 = 2.25
    head = _BumpHead(c)
    z_start = prior.to_latent(torch.randn(5, 4, generator=torch.Generator().manual_seed(0)))
    zt, zg = mine_feasible_pairs(head, z_start, 40, steps=80, lr=0.5, max_sq_norm=8.0,
                                 gen=torch.Generator().manual_seed(1), prior=prior)
    assert torch.sigmoid(head.logits(zt, zg)).min() > 0.95
    for z in (zt[20:], zg):
        assert (prior.to_whitened(z).norm(dim=1) ** 2 <= 8.0 + 1e-3).all()
    # The reference's space cannot get there: it stops on the ball of z, where the head is ~0.
    _, zg0 = mine_feasible_pairs(head, z_start, 40, steps=80, lr=0.5, max_sq_norm=8.0,
                                 gen=torch.Generator().manual_seed(1))
    assert torch.sigmoid(head.logits(zt, zg0)).max() < 0.05


def test_data_negatives_need_a_latent_prior():
    from diffskill_ros.train.skills_stage import negatives_prior
    with pytest.raises(ValueError, match="neg_latent_prior"):
        TrainConfig(neg_latent_prior="gaussian")

    class _NoPrior:
        latent_prior, latent_prior_error = None, "latent_prior.json: not found"
    with pytest.raises(ValueError, match="latent_prior.json"):
        negatives_prior(_NoPrior(), TrainConfig(neg_latent_prior="data"))
    assert negatives_prior(_NoPrior(), TrainConfig()) is None


def test_the_vae_stage_fits_the_latent_prior_and_the_cli_refits_it(tiny_run, tmp_path, capsys):
    """latent_prior.json holds the training images' latent mean / std, tied to the VAE weights."""
    import shutil

    from diffskill_ros.models.latent_prior import LATENT_PRIOR_JSON, MIN_STD, load_latent_prior
    from diffskill_ros.train.latent_prior import main
    root, _, m = tiny_run
    run = tmp_path / "run"
    shutil.copytree(root / "run", run)
    models = load_skill_models(run, parts=("vae", "skills"))
    prior = models.latent_prior
    assert prior is not None and models.latent_prior_error is None and prior.dim == 8
    ds = DemoDataset.load(root / "data")
    data = PreparedData.from_dataset(ds)
    ids = data.vae_pool(data.split_trajs("train"))
    mu = models.encode(data.pool_images(ids)).double()
    assert prior.n_images == ids.size == m["latent_prior_n_images"]
    torch.testing.assert_close(prior.mean, mu.mean(0).float(), atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(prior.std, mu.std(0).clamp_min(MIN_STD).float(), atol=1e-5, rtol=1e-4)
    # a run trained before the file existed: the command fits the same one
    before = (run / LATENT_PRIOR_JSON).read_text()
    (run / LATENT_PRIOR_JSON).unlink()
    assert load_skill_models(run).latent_prior is None and "not found" in load_skill_models(run).latent_prior_error
    assert main(["--data", str(root / "data"), "--models", str(run)]) == 0
    assert json.loads(capsys.readouterr().out)["latent_prior_n_images"] == ids.size
    assert (run / LATENT_PRIOR_JSON).read_text() == before
    # stale (another VAE) and corrupt files are refused with the file named; loading still works
    with pytest.raises(ValueError, match="other VAE weights"):
        load_latent_prior(run, "0" * 64, 8)
    (run / LATENT_PRIOR_JSON).write_text('{"format": "diffskill_ros.latent_prior", "mean": [1, "x"]')
    loaded = load_skill_models(run)
    assert loaded.latent_prior is None and LATENT_PRIOR_JSON in loaded.latent_prior_error
    assert main(["--data", str(root / "data"), "--models", str(tmp_path / "nope")]) == 2


def test_the_cli_trains_on_several_directories_as_one(tmp_path, capsys):
    """``train --data A B``: both directories' demos are one dataset (its digest joins theirs), and
    a stage continued on the same directories finds its VAE; on one of them alone it does not."""
    from diffskill_ros.train.__main__ import main
    make_synthetic_dataset(tmp_path / "a", n_traj=2, T=3, seed=0)
    make_synthetic_dataset(tmp_path / "b", n_traj=3, T=3, seed=1)
    both = [str(tmp_path / "a"), str(tmp_path / "b")]
    common = ["--out", str(tmp_path / "run"), "--epochs", "1", "--batch-size", "8", "--no-tensorboard", "--no-progress"]
    assert main(["--data", *both, "--stage", "vae", *common]) == 0
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["n_trajectories"] == 2 * (2 + 3)  # two tools per configuration
    ds = DemoDataset.load(both)
    assert m["dataset_manifest_sha256"] == ds.manifest_digest != DemoDataset.load(tmp_path / "a").manifest_digest
    capsys.readouterr()
    assert main(["--data", *both, "--stage", "skills", *common]) == 0
    with pytest.raises(CheckpointError):
        main(["--data", both[0], "--stage", "bc", *common])
