"""Task YAMLs and the seeded (init, goal) generators: validity, determinism, disjoint splits."""

import numpy as np
import pytest

from diffskill_ros.config import PROFILES
from diffskill_ros.tasks import TASK_NAMES, load_task
from diffskill_ros.tasks import shapes
from diffskill_ros.tasks.generators import (SPLITS, Configuration, domain_bounds, eval_configurations,
                                            make_configuration, split_size, validate_particles)

INDICES = (0, 1, 7)


@pytest.fixture(scope="module", params=TASK_NAMES)
def task(request):
    return load_task(request.param)


def test_all_yamls_load():
    expected = {"LiftSpread": (0.88, 2), "GatherTransport": (0.65, 2), "CutRearrange": (0.8, 3),
                "Lift": (0.7, 1), "Spread": (0.4, 1)}
    for name in TASK_NAMES:
        t = load_task(name)
        assert (t.success_threshold, t.num_stages) == expected[name]
        assert t.horizon == 50
        assert t.skills[-1].name == "all" and len(t.skills) == len(t.actuated_tools) + 1
    gt, cr = load_task("GatherTransport"), load_task("CutRearrange")
    assert gt.loss.velocity_weight == 0.0 and gt.action_dim == 13
    assert cr.physics.quality_multiplier == 1.25 and cr.physics.particle_lower_bound_cells == 1.0
    assert cr.physics.material.yield_stress == 150.0 and cr.action_dim == 10
    assert cr.tool("knife").action.dim == 3 and cr.tool("gripper").action.dim == 7


@pytest.mark.parametrize("split", SPLITS)
def test_configurations_valid(task, split):
    lo, hi = domain_bounds(task)
    for i in INDICES:
        c = make_configuration(task, split, i)
        assert isinstance(c, Configuration) and c.task == task.name and c.generator_version
        for x in (c.init_particles, c.goal_particles):
            assert x.dtype == np.float32 and x.ndim == 2 and x.shape[1] == 3
            assert len(x) <= PROFILES["cpu"].max_particles
            assert np.all(x >= lo) and np.all(x <= hi)
            assert not x.flags.writeable
        assert validate_particles(task, c.init_particles, "cpu", c.tool_overrides) == []
        assert validate_particles(task, c.goal_particles, "cpu", c.tool_overrides) == []


def test_validator_catches_tool_penetration(task):
    c = make_configuration(task, "train", 0)
    tool = task.actuated_tools[0]
    pos = np.asarray(c.tool_overrides.get(tool.name, tool.init_pos))
    if tool.shape == "gripper":  # a finger centre
        pos = pos + np.array([0.0, 0.0, tool.gap[0] / 2])
    bad = np.concatenate([c.init_particles, pos[None].astype(np.float32)])
    assert any("inside tool" in p for p in validate_particles(task, bad, "cpu", c.tool_overrides))
    outside = np.concatenate([c.init_particles, np.array([[2.0, 0.2, 0.5]], np.float32)])
    assert any("outside the domain" in p for p in validate_particles(task, outside, "cpu", c.tool_overrides))


def test_deterministic_and_index_dependent(task):
    a = make_configuration(task, "train", 3, seed=5)
    b = make_configuration(task, "train", 3, seed=5)
    assert np.array_equal(a.init_particles, b.init_particles)
    assert np.array_equal(a.goal_particles, b.goal_particles)
    assert a.stage == b.stage and a.tool_overrides.keys() == b.tool_overrides.keys()
    for k in a.tool_overrides:
        assert np.array_equal(a.tool_overrides[k], b.tool_overrides[k])
    for other in (make_configuration(task, "train", 4, seed=5), make_configuration(task, "train", 3, seed=6)):
        assert not (other.init_particles.shape == a.init_particles.shape
                    and np.array_equal(other.init_particles, a.init_particles))


def test_splits_disjoint(task):
    def key(c):
        return (c.init_particles.tobytes(), c.goal_particles.tobytes())
    seen = {}
    for split in SPLITS:
        for i in range(4):
            k = key(make_configuration(task, split, i))
            assert k not in seen, f"{split}[{i}] equals {seen.get(k)}"
            seen[k] = (split, i)
    with pytest.raises(ValueError):
        make_configuration(task, "test", split_size(task, "test"))
    with pytest.raises(ValueError):
        make_configuration(task, "holdout", 0)


def test_capacity_error():
    t = load_task("CutRearrange")
    small = PROFILES["cpu"].__class__(name="small", max_particles=100)
    with pytest.raises(ValueError, match="max_particles"):
        make_configuration(t, "train", 0, profile=small)


def test_eval_configurations_and_stages():
    t = load_task("CutRearrange")
    evs = eval_configurations(t, 3)
    assert [c.split for c in evs] == ["test"] * 3 and all(c.stage.startswith("uncut->") for c in evs)
    c = make_configuration(t, "train", 0)
    assert len(c.init_particles) == len(c.goal_particles)  # the same dough, moved
    gt = load_task("GatherTransport")
    assert all(c.stage == "scatter->board_sphere" and c.num_stages == 2 for c in eval_configurations(gt, 2))
    ls = load_task("LiftSpread")
    assert all("rolling_pin" in c.tool_overrides for c in eval_configurations(ls, 2))


def test_shapes_counts_and_seeding():
    rng = np.random.default_rng(0)
    s = shapes.sample_sphere(rng, (0.5, 0.2, 0.5), 0.05, density=1e6)
    assert len(s) == round(shapes.sphere_volume(0.05) * 1e6)
    assert np.all(np.linalg.norm(s - [0.5, 0.2, 0.5], axis=1) < 0.05)
    b = shapes.sample_box(np.random.default_rng(1), (0.5, 0.1, 0.5), (0.2, 0.04, 0.1), n=300, method="uniform")
    assert b.shape == (300, 3) and np.all(np.abs(b - [0.5, 0.1, 0.5]) < [0.1, 0.02, 0.05])
    b2 = shapes.sample_box(np.random.default_rng(1), (0.5, 0.1, 0.5), (0.2, 0.04, 0.1), n=300, method="uniform")
    assert np.array_equal(b, b2)
    sc = shapes.sample_scatter(np.random.default_rng(2), (0.64, 0.05, 0.38), (0.76, 0.06, 0.62), y_min=0.049)
    assert sc.shape == (2000, 3) and sc[:, 1].min() >= 0.049
    d = shapes.sample_dome(np.random.default_rng(3), (0.7, 0.05, 0.5), 0.05, 0.03, n=500)
    assert d.shape == (500, 3) and d[:, 1].min() > 0.05
    r = shapes.rigid_transform(b, rotation=(np.cos(0.5), 0.0, np.sin(0.5), 0.0), translation=(0.1, 0, 0))
    assert np.allclose(r.mean(0), b.mean(0) + [0.1, 0, 0])
    assert np.allclose(np.linalg.norm(r - r.mean(0), axis=1), np.linalg.norm(b - b.mean(0), axis=1))


def test_gather_scatter_particle_count_per_profile():
    """GatherTransport's scatter: the original's 40 x 50 = 2000 particles at the paper profile,
    40 x 20 = 800 at cpu and tiny (gather_transport.yaml, copies_per_seed_by_profile)."""
    gt = load_task("GatherTransport")
    counts = {p: make_configuration(gt, "test", 0, profile=p) for p in ("paper", "cpu", "tiny")}
    assert all(c.stage.startswith("scatter") for c in counts.values())  # test pairs start scattered
    assert {p: len(c.init_particles) for p, c in counts.items()} == {"paper": 2000, "cpu": 800, "tiny": 800}


def test_task_particles_per_cell_override():
    """CutRearrange samples 4 particles per cell at the cpu profile (physics.particles_per_cell),
    the profile's 6 elsewhere; the particle volume follows, so mass per m^3 is unchanged."""
    from diffskill_ros.config import resolve
    cr, ls = load_task("CutRearrange"), load_task("LiftSpread")
    cpu, paper = PROFILES["cpu"], PROFILES["paper"]
    r_cr, r_ls = resolve(cpu, cr.physics), resolve(cpu, ls.physics)
    assert r_cr.particle_density * r_cr.dx ** 3 == pytest.approx(4.0)
    assert r_ls.particle_density * r_ls.dx ** 3 == pytest.approx(cpu.particles_per_cell)
    for r in (r_cr, r_ls, resolve(paper, cr.physics)):
        assert r.p_vol * r.particle_density == pytest.approx(1.0)
    assert resolve(paper, cr.physics).particle_density * resolve(paper, cr.physics).dx ** 3 == \
        pytest.approx(paper.particles_per_cell)


def test_liftspread_board_inits_have_their_own_x_range():
    """Version 2 widens only the board_sphere *inits* (the pin's starts): spatula_sphere
    configurations are the same arrays as with version 1's range; the test split is the
    original's evaluation pairs, spatula_sphere -> flat_box."""
    wide = load_task("LiftSpread")
    lo, hi = wide.generator["board_sphere_init_x"]
    assert (lo, hi) == (0.16, 0.42) and wide.generator["version"] == "3"  # 3: mirrored sampling, the same draws
    narrow = load_task("LiftSpread", {"generator": {"board_sphere_init_x": [0.32, 0.38]}})
    board_inits = 0
    for split, i in [("test", k) for k in range(4)] + [("train", k) for k in range(12)]:
        a, b = make_configuration(wide, split, i), make_configuration(narrow, split, i)
        assert a.stage == b.stage
        if a.stage.startswith("spatula_sphere"):
            assert np.array_equal(a.init_particles, b.init_particles)
            assert np.array_equal(a.goal_particles, b.goal_particles)
        else:
            board_inits += 1
            assert lo <= a.params["x_init"] <= hi and 0.32 <= b.params["x_init"] <= 0.38
            assert abs(float(a.init_particles[:, 0].mean()) - a.params["x_init"]) < 0.01
            assert np.array_equal(a.goal_particles, b.goal_particles)  # goals keep board_sphere_x
    assert board_inits >= 3
    assert {make_configuration(wide, "test", k).stage for k in range(8)} == {"spatula_sphere->flat_box"}


def test_indices_with_stages_select_configurations_by_stage():
    from diffskill_ros.tasks.generators import indices_with_stages, initial_stage, split_stages, stage_matches
    ls = load_task("LiftSpread")
    assert set(split_stages(ls, "test")) == {"spatula_sphere->flat_box"}
    assert stage_matches("board_sphere->flat_box", "board_sphere") and stage_matches("a->b", "a->b")
    assert not stage_matches("board_sphere->flat_box", "board_sphere->board_sphere")
    pin = indices_with_stages(ls, "train", ["board_sphere->flat_box"], 5, start=3)
    assert len(pin) == 5 and pin == sorted(pin) and pin[0] >= 3
    assert all(make_configuration(ls, "train", i).stage == "board_sphere->flat_box" for i in pin)
    # every configuration in between has another stage: the first five from index 3, none skipped
    skipped = set(range(3, pin[-1] + 1)) - set(pin)
    assert skipped and all(make_configuration(ls, "train", i).stage != "board_sphere->flat_box" for i in skipped)
    spat = indices_with_stages(ls, "train", ["spatula_sphere"], 4)
    assert {initial_stage(make_configuration(ls, "train", i).stage) for i in spat} == {"spatula_sphere"}
    with pytest.raises(ValueError, match="no configuration has stage"):
        indices_with_stages(ls, "train", ["flat_box->board_sphere"], 1)
    with pytest.raises(ValueError, match="only"):
        indices_with_stages(ls, "test", ["spatula_sphere"], 3, start=49)


@pytest.mark.parametrize("n", [301, 300])
def test_mirrored_sampling_is_exactly_symmetric_in_z(n):
    """'mirrored': n points inside the shape whose mass is symmetric about the box's middle z-plane
    (LiftSpread's sphere must not roll sideways for want of it; shapes.py)."""
    c = np.array([0.5, 0.2, 0.45])
    s = shapes.sample_sphere(np.random.default_rng(4), c, 0.05, n=n, method="mirrored")
    assert s.shape == (n, 3) and np.all(np.linalg.norm(s - c, axis=1) < 0.05)
    z = np.sort(s[:, 2] - c[2])
    assert np.allclose(z, -z[::-1], atol=1e-12) and abs(s[:, 2].mean() - c[2]) < 1e-12
    assert len(np.unique(s.round(9), axis=0)) == n  # no point doubled (an odd n puts one on the plane)
    j = shapes.sample_sphere(np.random.default_rng(4), c, 0.05, n=n)
    assert abs(j[:, 2].mean() - c[2]) > 1e-5  # what it fixes: jittered is off-centre
    b = shapes.sample_box(np.random.default_rng(5), (0.5, 0.1, 0.5), (0.2, 0.04, 0.1), n=n, method="mirrored")
    assert b.shape == (n, 3) and np.all(np.abs(b - [0.5, 0.1, 0.5]) < [0.1, 0.02, 0.05])
    with pytest.raises(ValueError, match="unknown sampling"):
        shapes.sample_sphere(np.random.default_rng(4), c, 0.05, n=n, method="mirror")


def test_liftspread_samples_mirrored_and_other_generators_refuse_it():
    ls = load_task("LiftSpread")
    assert all(load_task(name).generator["sampling"] == "mirrored" for name in ("LiftSpread", "Lift", "Spread"))
    conf = make_configuration(ls, "test", 0, 0, profile="cpu")
    assert conf.generator_version == "liftspread-3"
    z = np.asarray(conf.init_particles, np.float64)[:, 2]
    assert abs(z.mean() - 0.5) < 1e-6
    # version 3 changes the particles' sampling only: every drawn parameter is version 2's
    v2 = load_task("LiftSpread", {"generator": {"sampling": "jittered", "version": "2"}})
    for split, i in [("test", 0), ("test", 3), ("train", 1), ("train", 2)]:
        a, b = make_configuration(ls, split, i, 0, profile="cpu"), make_configuration(v2, split, i, 0, profile="cpu")
        assert a.stage == b.stage and a.params == b.params and len(a.init_particles) == len(b.init_particles)
        assert all(np.array_equal(a.tool_overrides[k], b.tool_overrides[k]) for k in b.tool_overrides)
        assert not np.array_equal(a.init_particles, b.init_particles)
    with pytest.raises(ValueError, match="symmetric in z"):
        make_configuration(load_task("CutRearrange", {"generator": {"sampling": "mirrored"}}), "test", 0, 0, profile="cpu")
