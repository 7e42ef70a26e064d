"""evaluation.subgoal_placement: the dough's position read off depth images (the real renderer's
goal images against the goal particles), and a run's subgoals decoded by the bundled LiftSpread
VAE against the goals they encode."""

import json

import numpy as np
import pytest
import torch

from diffskill_ros.evaluation.subgoal_placement import (dough_colored, latent_readout, main, reconstruction_placement,
                                                         subgoal_placement, visible_dough_centroid, work_surface)
from diffskill_ros.tasks import load_task

torch.set_num_threads(1)
MODELS = "models/LiftSpread"


def test_a_linear_readout_finds_a_position_the_latents_keep_and_not_one_they_do_not():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(30, 8))
    x = 0.3 + 0.02 * z[:, 2] - 0.01 * z[:, 5]
    kept = latent_readout(z, x)
    assert kept["rmse"] < 1e-3 and kept["corr"] > 0.99 and kept["std"] == pytest.approx(np.std(x))
    lost = latent_readout(z, 0.3 + 0.02 * rng.normal(size=30))
    assert lost["corr"] < 0.5 and lost["rmse"] > 0.015
    assert np.isnan(latent_readout(z[:5], x[:5])["rmse"])  # fewer rows than a fit needs


def test_the_work_surface_is_the_boards_top_or_the_floor():
    height, lo, hi = work_surface(load_task("LiftSpread"))  # board: centre (0.3, 0.05, 0.5), half-extents (0.2, 0.07, 0.28)
    assert height == pytest.approx(0.12) and lo == pytest.approx([0.1, 0.22]) and hi == pytest.approx([0.5, 0.78])
    task = load_task("GatherTransport")
    if not any(t.motion == "static" and t.shape == "box" for t in task.tools):
        h, lo, hi = work_surface(task)
        assert h == task.physics.floor_height and np.isinf(lo).all() and np.isinf(hi).all()


@pytest.fixture(scope="module")
def lift_spread_goals():
    """Test configurations 0-3 of LiftSpread: (configuration, goal rgb, goal depth), and the env."""
    from diffskill_ros.sim.env import DoughEnv
    from diffskill_ros.tasks.generators import make_configuration

    task = load_task("LiftSpread")
    env = DoughEnv(task, "cpu")
    out = []
    for i in range(4):
        conf = make_configuration(task, "test", i, 0, profile="cpu")
        env.reset(conf)
        out.append((conf, *env.goal_images()))
    return env, out


def test_the_goal_images_show_the_dough_where_its_particles_are(lift_spread_goals):
    env, goals = lift_spread_goals
    surface = work_surface(env.task)
    xs = []
    for conf, rgb, depth in goals:
        c, n = visible_dough_centroid(env.camera, rgb, depth, surface)
        want = np.asarray(conf.goal_particles, np.float64).mean(0)
        # the upper surface only: x within 1 cm, z (toward the camera) and y (the top) within 5 cm
        assert n > 100 and abs(c[0] - want[0]) < 0.01 and np.abs(c[1:] - want[1:]).max() < 0.05
        xs.append((want[0], c[0]))
    assert np.corrcoef(np.array(xs).T)[0, 1] > 0.95
    nothing, n = visible_dough_centroid(env.camera, goals[0][1], np.full_like(goals[0][2], np.nan), surface)
    assert n == 0 and np.isnan(nothing).all()
    # the rolling pin (red) rests above the board: not dough, whatever its depth
    assert dough_colored(np.array([[[245, 189, 107], [224, 41, 36], [46, 107, 242], [107, 64, 31]]], np.uint8)).tolist() \
        == [[True, False, False, True]]


def test_subgoals_that_encode_the_goal_land_where_the_goal_is(lift_spread_goals, tmp_path, capsys):
    from diffskill_ros.models import load_skill_models

    env, goals = lift_spread_goals
    models = load_skill_models(MODELS, parts=("vae",))
    episodes = []
    for conf, rgb, depth in goals:
        z = models.encode(models.observation(rgb, depth)[None])[0]
        g = np.asarray(conf.goal_particles, np.float64).mean(0)
        episodes.append({"index": conf.index, "plan": {"latents": [z.tolist(), z.tolist()]},
                         "centroid_after_skill": [[g[0] + 0.01, g[1], g[2]], g.tolist()], "goal_centroid": g.tolist()})
    episodes.append({"index": 9, "normalized_improvement": 0.1})  # a row without a plan: skipped
    run = tmp_path / "LiftSpread_diffskill.json"
    run.write_text(json.dumps({"meta": {"config": {"task": "LiftSpread", "split": "test", "seed": 0, "profile": "cpu"},
                                        "models": MODELS}, "episodes": episodes}))
    s = subgoal_placement(run)
    assert s["n"] == 4 and len(s["rows"]) == 4
    for _, goal_img, sub_img, placed, goal_p in s["rows"]:
        assert abs(sub_img - goal_img) < 0.06 and abs(goal_img - goal_p) < 0.01
        assert placed == pytest.approx(goal_p + 0.01)
    assert s["placed_on_goal"][0] == pytest.approx(1.0, abs=1e-6)
    # the same subgoals, G(E(goal)), as reconstruction_placement measures them
    rec = reconstruction_placement(MODELS, "LiftSpread", configs=4)
    assert [r[2] for r in rec["rows"]] == pytest.approx([r[2] for r in s["rows"]], abs=1e-9)
    assert [r[1] for r in rec["rows"]] == pytest.approx([r[1] for r in s["rows"]], abs=1e-9)
    assert rec["latent_readout"]["std"] > 0 and np.isnan(rec["latent_readout"]["rmse"])  # 4 goals, 8-d latents
    assert main([str(run), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["n"] == 4
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main([str(bad)]) == 2 and "not an evaluate run" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no episode with plan latents"):
        subgoal_placement(run, skill_index=5)
    with pytest.raises(SystemExit):  # runs and --vae together
        main([str(run), "--vae", MODELS])
