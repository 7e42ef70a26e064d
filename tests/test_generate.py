"""Dataset generation on the tiny profile: valid files, resume after SIGKILL, report, Ray == local."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from diffskill_ros.data import read_trajectory, scan_dataset
from diffskill_ros.data.manifest import Manifest
from diffskill_ros.generate import generate
from diffskill_ros.generate.__main__ import main as cli_main
from diffskill_ros.generate.report import report

H = 8  # action steps per demo (the pipeline is the same at T = 50)


def _gen(out, configs, iters, **kw):
    return generate("Lift", configs, out, skills=["spatula"], workers=0, profile="tiny", iterations=iters,
                    progress=False, horizon=H, log=lambda s: None, **kw)


def test_generate_files_load_back_resume_and_report(tmp_path):
    out = tmp_path / "ds"
    s = _gen(out, 2, 1)
    assert s["done"] == 2 and s["failed"] == 0, s["errors"]
    files = sorted(p.name for p in out.glob("*.npz"))
    assert files == ["train_00000_spatula.npz", "train_00001_spatula.npz"]
    m = Manifest.load(out)
    assert m.task == "Lift" and m.sim_profile == "tiny" and m.config_hash and set(m.trajectories) == set(files)
    for f in files:
        t = read_trajectory(out / f, expected_sha256=m.trajectories[f].sha256)
        assert t.rgb.shape == (H + 1, 64, 64, 3) and t.actions.shape == (H, 10)
        assert t.meta.skill == "spatula" and t.meta.sim_profile == "tiny"
        np.testing.assert_allclose(t.rewards, -t.emd[1:])
        assert t.reset_rgb.shape[0] <= 20 and np.isfinite(t.meta.normalized_improvement)
        # every frame's particles and the goal's are stored (the reward bank's input)
        assert t.particles.shape[0] == H + 1 and t.particles.shape[2] == 3 and t.goal_particles.shape[1] == 3
        assert not np.array_equal(t.particles[0], t.particles[-1])
    # resume: nothing to do; a corrupt file and a temp leftover are redone / removed
    assert _gen(out, 2, 1)["skipped"] == 2
    (out / files[1]).write_bytes(b"garbage")
    (out / ".train_00000_spatula.npz.x.tmp").write_bytes(b"partial")
    s = _gen(out, 2, 1)
    assert s["skipped"] == 1 and s["done"] == 1
    scan = scan_dataset(out)
    assert sorted(scan.valid) == files and not scan.corrupt and not scan.temp_files
    rep = report(str(out), n_demos=2)
    g = rep["groups"]["Lift/spatula"]
    assert g["count"] == 2 and Path(rep["png"]).is_file()
    assert sum(b["count"] for b in g["by_stage"].values()) == 2  # per configuration stage
    assert cli_main(["report", str(out)]) == 0


def test_cli_help_and_bad_task(capsys):
    with pytest.raises(SystemExit) as e:
        cli_main(["--help"])
    assert e.value.code == 0 and "--ray-address" in capsys.readouterr().out
    assert cli_main(["--task", "Nope", "--configs", "1"]) == 2


def _cmd(out, configs):
    # --iters 0: no backward pass (its kernels would compile ~1 min in every new process);
    # the optimiser itself is covered by test_trajopt.
    return [sys.executable, "-m", "diffskill_ros.generate", "--task", "Lift", "--configs", str(configs),
            "--tools", "spatula", "--workers", "0", "--profile", "tiny", "--iters", "0", "--horizon", str(H),
            "--out", str(out), "--no-progress"]


def test_kill9_midrun_then_resume(tmp_path):
    out = tmp_path / "ds"
    n = 5
    # A first run that ends normally writes Taichi's offline cache, so the killed run and the
    # resume (and the later tests' workers) load their kernels instead of compiling them again.
    r = subprocess.run(_cmd(out, 1), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    p = subprocess.Popen(_cmd(out, n), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and len(list(out.glob("*.npz"))) < 2 and p.poll() is None:
            time.sleep(0.05)
        assert p.poll() is None, "generation finished before it could be killed"
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    finally:
        if p.poll() is None:
            p.kill()
    before = len(list(out.glob("*.npz")))
    assert 2 <= before < n
    r = subprocess.run(_cmd(out, n), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    scan = scan_dataset(out)
    assert len(scan.valid) == n and not scan.corrupt and not scan.unlisted and not scan.missing
    assert set(Manifest.load(out).trajectories) == set(scan.valid)


def _same_files(a: Path, b: Path, names):
    import json
    for name in names:
        ta, tb = read_trajectory(a / name), read_trajectory(b / name)
        for k, v in ta.arrays().items():
            np.testing.assert_array_equal(v, getattr(tb, k), err_msg=f"{name}:{k}")
        da, db = json.loads(ta.meta.to_json()), json.loads(tb.meta.to_json())
        for d in (da, db):
            d.pop("wall_time_s")
            d["extra"].pop("timings")
        assert da == db


def test_ray_matches_local_pool(tmp_path, monkeypatch):
    """A local Ray on loopback (1 CPU, no dashboard), started and shut down by this test only."""
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    # Ray maps 127.0.0.1 to the machine's external IP unless "cluster mode" is off (its OSX/Windows default)
    monkeypatch.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    ray = pytest.importorskip("ray")
    import ray._private.ray_constants as rc
    monkeypatch.setattr(rc, "ENABLE_RAY_CLUSTER", False)
    try:
        ctx = ray.init(num_cpus=1, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False,
                       runtime_env={"env_vars": {k: v for k, v in os.environ.items() if k.startswith("DIFFSKILL_")}})
    except Exception as e:  # pragma: no cover - depends on the machine
        pytest.skip(f"a local Ray could not start here: {e}")
    try:
        addr = ctx.address_info["address"]
        assert addr.startswith("127.0.0.1:")
        s = generate("Lift", 2, tmp_path / "ray", skills=["spatula"], profile="tiny", iterations=0, progress=False,
                     horizon=H, log=lambda s: None, ray_address=addr)
        assert s["done"] == 2, s["errors"]
    finally:
        ray.shutdown()
    s = generate("Lift", 2, tmp_path / "local", skills=["spatula"], workers=0, profile="tiny", iterations=0,
                 progress=False, horizon=H, log=lambda s: None)
    assert s["done"] == 2, s["errors"]
    names = sorted(p.name for p in (tmp_path / "ray").glob("*.npz"))
    assert len(names) == 2
    _same_files(tmp_path / "ray", tmp_path / "local", names)


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except (FileNotFoundError, IndexError, ProcessLookupError):
                pass
    return out


def test_workers_exit_when_the_parent_is_killed(tmp_path):
    out = tmp_path / "ds"
    cmd = _cmd(out, 8)
    cmd[cmd.index("--workers") + 1] = "1"
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and len(list(out.glob("*.npz"))) < 1 and p.poll() is None:
            time.sleep(0.2)
        assert p.poll() is None, "generation finished before it could be killed"
        workers = [c for c in _children(p.pid) if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text()]
        assert workers, "no worker process found"
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        deadline = time.time() + 10
        while time.time() < deadline and any(Path(f"/proc/{w}").exists() for w in workers):
            time.sleep(0.1)
        left = [w for w in workers if Path(f"/proc/{w}").exists()]
        assert not left, f"workers {left} outlived their parent"
    finally:
        if p.poll() is None:
            p.kill()


def test_skill_iterations_override_per_skill_and_enter_the_hash(tmp_path, capsys):
    from diffskill_ros.generate import config_hash, generate, plan_jobs
    jobs = plan_jobs("LiftSpread", 2, ["spatula", "rolling_pin"], str(tmp_path), iterations=None,
                     skill_iterations={"rolling_pin": 80})
    assert [(j.index, j.skill, j.iterations) for j in jobs] == [
        (0, "spatula", None), (0, "rolling_pin", 80), (1, "spatula", None), (1, "rolling_pin", 80)]
    base = config_hash("LiftSpread", "cpu", "fast", None)
    assert config_hash("LiftSpread", "cpu", "fast", None, None, {}) == base  # old datasets keep their hash
    assert config_hash("LiftSpread", "cpu", "fast", None, None, {"rolling_pin": 80}) != base
    with pytest.raises(ValueError, match="knife"):
        generate("LiftSpread", 1, tmp_path / "x", skills=["spatula"], skill_iterations={"knife": 5}, workers=0)
    assert cli_main(["--task", "LiftSpread", "--configs", "1", "--skill-iters", "rolling_pin=x"]) == 2
    assert "SKILL=N" in capsys.readouterr().err


def test_skill_hash_leaves_out_other_tools_contact_terms():
    """A tool's own contact term enters the hash of its skill's demos only; tasks without
    contact_terms hash as before the field existed."""
    from diffskill_ros.generate.jobs import _hashed_task, config_hash
    from diffskill_ros.tasks import load_task
    cr = load_task("CutRearrange")
    assert [t.tool for t in cr.loss.contact_terms] == ["knife"]
    assert "contact_terms" not in _hashed_task(cr, "gripper")["loss"]
    assert _hashed_task(cr, "knife")["loss"]["contact_terms"] == [{"tool": "knife", "weight": 1.0, "power": 1.0}]
    assert "contact_terms" not in _hashed_task(load_task("GatherTransport"))["loss"]
    ls = load_task("LiftSpread")  # the pin's term: the spatula's demos hash as if it were not there
    assert "contact_terms" not in _hashed_task(ls, "spatula")["loss"]
    assert _hashed_task(ls, "rolling_pin")["loss"]["contact_terms"] == [{"tool": "rolling_pin", "weight": 1.0, "power": 1.0}]
    full = config_hash("CutRearrange", "cpu", "fast", None)
    assert config_hash("CutRearrange", "cpu", "fast", None, skill="knife") == full
    assert config_hash("CutRearrange", "cpu", "fast", None, skill="gripper") != full


def test_reuse_copies_demos_of_the_same_jobs_and_recomputes_the_rest(tmp_path):
    """--reuse: demos with the job's settings are copied byte for byte; other settings, a corrupt
    source file, or another skill's iterations changing leave exactly the affected jobs to compute."""
    from diffskill_ros.generate.reuse import job_settings_hash
    src = tmp_path / "a"
    gen = lambda out, configs, **kw: generate("Lift", configs, out, workers=0, profile="tiny", iterations=1,
                                              progress=False, horizon=H, log=lambda s: None, **kw)
    assert gen(src, 2, skills=["spatula", "rolling_pin"])["done"] == 4
    # only the pin's iterations change: the spatula demos are the same jobs
    b = gen(tmp_path / "b", 2, skills=["spatula", "rolling_pin"], skill_iterations={"rolling_pin": 2}, reuse=[src])
    assert (b["reused"], b["done"], b["failed"]) == (2, 2, 0)
    for f in ("train_00000_spatula.npz", "train_00001_spatula.npz"):
        assert (tmp_path / "b" / f).read_bytes() == (src / f).read_bytes()
    mb = Manifest.load(tmp_path / "b")
    assert len(mb.trajectories) == 4 and mb.config_hash != Manifest.load(src).config_hash
    pin = read_trajectory(tmp_path / "b" / "train_00000_rolling_pin.npz")
    assert pin.meta.extra["iterations"] == 2
    # a corrupt source file is recomputed, not copied; other settings reuse nothing
    (src / "train_00001_spatula.npz").write_bytes(b"garbage")
    c = gen(tmp_path / "c", 2, skills=["spatula"], reuse=[src])
    assert (c["reused"], c["done"]) == (1, 1)
    e = generate("Lift", 1, tmp_path / "e", skills=["spatula"], workers=0, profile="tiny", iterations=2,
                 progress=False, horizon=H, log=lambda s: None, reuse=[src])
    assert (e["reused"], e["done"]) == (0, 1)
    from diffskill_ros.generate import plan_jobs
    j = plan_jobs("Lift", 1, ["rolling_pin"], "x", "tiny", "fast", 1, horizon=H, skill_iterations={"rolling_pin": 2})[0]
    assert job_settings_hash(j) == Manifest.load(tmp_path / "e").config_hash  # 2 iterations, every skill
    assert pin.meta.extra["skill_config_hash"] == job_settings_hash(j)  # each demo records its own
    with pytest.raises(FileNotFoundError, match="not a dataset"):
        gen(tmp_path / "f", 1, skills=["spatula"], reuse=[tmp_path / "nothing"])


def test_reuse_by_configuration_content_survives_a_generator_change(tmp_path):
    """A demo whose settings hashes no longer match (as after a generator change) is still taken
    when its recorded demo_inputs_hash (settings without the generator + the configuration's
    arrays) is the job's; a different configuration under the same name is not."""
    import dataclasses

    from diffskill_ros.data.manifest import record_trajectory
    from diffskill_ros.data.trajectory import write_trajectory
    from diffskill_ros.generate import plan_jobs
    from diffskill_ros.generate.jobs import demo_inputs_hash
    from diffskill_ros.tasks import load_task
    from diffskill_ros.tasks.generators import make_configuration

    src = tmp_path / "a"
    gen = lambda out, **kw: generate("Lift", 2, out, skills=["spatula"], workers=0, profile="tiny", iterations=1,
                                     progress=False, horizon=H, log=lambda s: None, **kw)
    assert gen(src)["done"] == 2
    jobs = plan_jobs("Lift", 2, ["spatula"], str(src), "tiny", "fast", 1, horizon=H)
    m = Manifest.load(src)
    for j, forged in zip(jobs, (None, "0" * 16)):  # config 0: the honest content hash; config 1: another's
        tr = read_trajectory(src / j.filename)
        assert tr.meta.extra["demo_inputs_hash"] == demo_inputs_hash(j)
        extra = {**tr.meta.extra, "skill_config_hash": "old-generator"}
        if forged:
            extra["demo_inputs_hash"] = forged
        tr = dataclasses.replace(tr, meta=dataclasses.replace(tr.meta, config_hash="old-generator", extra=extra))
        record_trajectory(src, j.filename, write_trajectory(src / j.filename, tr), tr.meta, tr.horizon)
    assert Manifest.load(src).config_hash == m.config_hash
    b = gen(tmp_path / "b", reuse=[src])
    assert (b["reused"], b["done"]) == (1, 1)
    assert (tmp_path / "b" / jobs[0].filename).read_bytes() == (src / jobs[0].filename).read_bytes()
    # the content hash sees exactly what the generator change touched (LiftSpread version 2)
    wide, narrow = load_task("LiftSpread"), load_task("LiftSpread", {"generator": {"board_sphere_init_x": [0.32, 0.38]}})
    for i in range(6):
        a, c = make_configuration(wide, "train", i), make_configuration(narrow, "train", i)
        assert (a.content_sha256() == c.content_sha256()) == a.stage.startswith("spatula_sphere")


def test_stages_choose_the_configurations_and_a_bad_stage_leaves_no_directory(tmp_path, capsys):
    from diffskill_ros.generate import plan_jobs
    from diffskill_ros.tasks import load_task
    from diffskill_ros.tasks.generators import indices_with_stages
    jobs = plan_jobs("LiftSpread", 2, ["rolling_pin"], str(tmp_path), indices=[7, 11])
    assert [(j.index, j.skill) for j in jobs] == [(7, "rolling_pin"), (11, "rolling_pin")]
    lines = []
    s = generate("Lift", 2, tmp_path / "ds", skills=["spatula"], workers=0, profile="tiny", iterations=1,
                 progress=False, horizon=H, log=lines.append, start=3, stages=["spatula_sphere->board_sphere"])
    assert s["done"] == 2 and sorted(p.name for p in (tmp_path / "ds").glob("*.npz")) == [
        "train_00003_spatula.npz", "train_00004_spatula.npz"]  # Lift has one stage: every index matches
    assert any("configurations 3..4" in ln for ln in lines)
    ls = load_task("LiftSpread")
    assert indices_with_stages(ls, "train", ["board_sphere->flat_box"], 2)[0] > 0  # LiftSpread's do skip
    bad = tmp_path / "bad"
    assert cli_main(["--task", "Lift", "--configs", "1", "--profile", "tiny", "--out", str(bad),
                     "--stages", "board_sphere->flat_box"]) == 2
    assert "no configuration has stage" in capsys.readouterr().err and not bad.exists()


def test_chain_demos_start_where_the_earlier_skill_left_the_dough(tmp_path, monkeypatch):
    """``after``: the rolling pin's demo starts from the spatula demo's end state after the
    executor's tool reset, not from the configuration's own start."""
    import diffskill_ros.generate.jobs as jobs
    from diffskill_ros.generate.jobs import demo_inputs_hash
    from diffskill_ros.tasks import load_task
    from diffskill_ros.tasks.generators import make_configuration
    out = tmp_path / "ds"
    gen = lambda **kw: generate("LiftSpread", 1, out, workers=0, profile="tiny", iterations=1, progress=False,
                                horizon=H, log=lambda s: None, start=0, stages=["spatula_sphere->flat_box"], **kw)
    with pytest.raises(FileNotFoundError, match="make them first"):
        gen(skills=["rolling_pin"], after="spatula")
    with pytest.raises(ValueError, match="another one"):
        gen(skills=["spatula", "rolling_pin"], after="spatula")
    assert gen(skills=["spatula"])["done"] == 1
    s = gen(skills=["rolling_pin"], after="spatula")
    assert s["done"] == 1, s["errors"]
    (spat,) = out.glob("*_spatula.npz")
    (chain,) = out.glob("*_rolling_pin-after-spatula.npz")
    a, c = read_trajectory(spat), read_trajectory(chain)
    assert c.meta.skill == "rolling_pin" and c.meta.config_index == a.meta.config_index
    base = make_configuration(load_task("LiftSpread"), "train", a.meta.config_index, 0, "tiny")
    assert c.meta.extra["stage"] == "after_spatula->" + base.stage.split("->")[1]
    assert c.meta.extra["after_file"] == spat.name
    assert c.meta.extra["after_replay_error_m"] <= 1e-6  # same process: the replay is the recording
    # The chain's start is the documented procedure: replay the spatula demo from its settled start,
    # teleport the tools home, settle for the executor's zero steps.
    from dataclasses import replace

    from diffskill_ros.planning.config import ExecutorConfig
    from diffskill_ros.trajopt.optimizer import settle
    job = jobs.Job("LiftSpread", "train", a.meta.config_index, 0, "rolling_pin", "tiny", "fast", 1, str(out),
                   horizon=H, after="spatula")
    env = jobs.get_env("LiftSpread", "tiny")
    env.reset(base)
    settle(env, a.meta.extra["settle_steps"])
    for act in a.actions:
        env.step(act.astype(np.float64))
    np.testing.assert_array_equal(env.particles(), a.particles[-1])
    env.reset_tools()
    settle(env, ExecutorConfig().zero_steps)
    x = env.particles()
    conf, info = jobs.chain_configuration(env, job, base)
    np.testing.assert_allclose(conf.init_particles, x, atol=1e-6)
    assert float(np.abs(x - base.init_particles).max()) > 1e-3
    np.testing.assert_array_equal(conf.goal_particles, base.goal_particles)
    # Its inputs hash names the earlier demo; a plain pin demo of the configuration is another job.
    assert c.meta.extra["demo_inputs_hash"] == demo_inputs_hash(job) != demo_inputs_hash(replace(job, after=None))
    assert gen(skills=["rolling_pin"], after="spatula")["skipped"] == 1  # resumes
    lines = []
    s = generate("LiftSpread", 1, out, skills=["rolling_pin"], workers=0, profile="tiny", iterations=1, progress=False,
                 horizon=H, log=lines.append, stages=["spatula_sphere->flat_box"], after="spatula",
                 after_min_ni=a.meta.normalized_improvement + 1e-3)
    assert s["total"] == 0 and any("1 configuration(s) skipped" in ln for ln in lines)
    b = report(str(out), png="")["groups"]["LiftSpread/rolling_pin"]["by_stage"][c.meta.extra["stage"]]
    ni_a, ni_c = a.meta.normalized_improvement, c.meta.normalized_improvement
    assert b["count"] == 1 and b["chained"] == pytest.approx(1 - (1 - ni_a) * (1 - ni_c))
    # A replay that does not reproduce the earlier demo is refused (other simulator code).
    chain.unlink()
    monkeypatch.setattr(jobs, "MAX_REPLAY_ERROR_M", -1.0)
    s = gen(skills=["rolling_pin"], after="spatula")
    assert s["failed"] == 1 and "other simulator code" in next(iter(s["errors"].values()))


def test_skill_options_enter_the_hashes_only_when_on():
    """Optional optimiser settings at their off values leave every hash as it was (datasets made
    before they existed stay resumable); on, they change the dataset's hash and that skill's demo
    hashes only; bad names and values fail before anything is written."""
    from diffskill_ros.generate import plan_jobs
    from diffskill_ros.generate.jobs import config_hash, job_settings_hash, skill_option_pairs
    from diffskill_ros.trajopt.config import TrajOptConfig, hashed_settings
    base = config_hash("Lift", "tiny", "fast", None, None, {"rolling_pin": 80})
    assert config_hash("Lift", "tiny", "fast", None, None, {"rolling_pin": 80},
                       skill_options={"rolling_pin": {"action_hold": 1, "smooth_weight": 0}}) == base
    on = config_hash("Lift", "tiny", "fast", None, None, {"rolling_pin": 80},
                     skill_options={"rolling_pin": {"action_hold": "5"}})
    assert on != base
    assert "action_hold" not in hashed_settings(TrajOptConfig())
    assert hashed_settings(TrajOptConfig(action_hold=5))["action_hold"] == 5
    jobs = plan_jobs("Lift", 1, ["spatula", "rolling_pin"], "/tmp/x", profile="tiny",
                     skill_options={"rolling_pin": {"action_hold": 5}})
    plain = plan_jobs("Lift", 1, ["spatula", "rolling_pin"], "/tmp/x", profile="tiny")
    assert [j.options for j in jobs] == [(), (("action_hold", 5),)]
    assert skill_option_pairs({"action_hold": "1", "smooth_weight": 0.5}) == (("smooth_weight", 0.5),)  # off dropped
    assert job_settings_hash(jobs[0]) == job_settings_hash(plain[0])
    assert job_settings_hash(jobs[1]) != job_settings_hash(plain[1])
    assert skill_option_pairs({"lift_restarts": "2"}) == (("lift_restarts", 2),)
    for bad in ({"x": 1}, {"action_hold": "2.5"}, {"action_hold": 0}, {"smooth_weight": "nan"}, {"lift_restarts": 9}):
        with pytest.raises(ValueError):
            skill_option_pairs(bad)
    with pytest.raises(ValueError, match="skill_options names skills"):
        generate("Lift", 1, "/tmp/never-made", skills=["spatula"], profile="tiny",
                 skill_options={"knife": {"action_hold": 2}})
    assert cli_main(["--task", "Lift", "--configs", "1", "--skill-opt", "rolling_pin", "--out", "/tmp/never-made"]) == 2
    assert cli_main(["--task", "Lift", "--configs", "1", "--skill-opt", "rolling_pin:foo=1",
                     "--out", "/tmp/never-made"]) == 2
    assert not Path("/tmp/never-made").exists()


def test_goal_stage_chains_a_plans_later_skills_of_cutrearrange(tmp_path, capsys):
    """``goal_stage``: a configuration's goal becomes a later stage of its own scene (the init is
    unchanged), so CutRearrange's gripper can be demonstrated after the knife toward 'one_moved',
    and a second gripper skill after the first toward 'both_moved'."""
    from diffskill_ros.tasks import load_task
    from diffskill_ros.tasks.generators import indices_with_stages, make_configuration
    cr = load_task("CutRearrange")
    (i,) = indices_with_stages(cr, "train", ["uncut"], 1, 0, 0, "tiny")
    plain = make_configuration(cr, "train", i, 0, "tiny")
    assert plain.stage == "uncut->cut"
    same = make_configuration(cr, "train", i, 0, "tiny", goal_stage="cut")
    assert same.content_sha256() == plain.content_sha256()
    later = make_configuration(cr, "train", i, 0, "tiny", goal_stage="one_moved")
    np.testing.assert_array_equal(later.init_particles, plain.init_particles)
    assert later.stage == "uncut->one_moved" and later.num_stages == 2
    assert float(np.abs(later.goal_particles - plain.goal_particles).max()) > 0.05  # a piece moved
    with pytest.raises(ValueError, match="not a later stage"):
        make_configuration(cr, "train", i, 0, "tiny", goal_stage="uncut")
    with pytest.raises(ValueError, match="not a stage"):
        make_configuration(cr, "train", i, 0, "tiny", goal_stage="eaten")
    with pytest.raises(ValueError, match="only CutRearrange"):
        make_configuration(load_task("Lift"), "train", 0, 0, "tiny", goal_stage="cut")

    out = tmp_path / "ds"
    gen = lambda stage, **kw: generate("CutRearrange", 1, out, workers=0, profile="tiny", iterations=1, progress=False,
                                       horizon=3, log=lambda s: None, stages=[stage], **kw)
    assert gen("uncut", skills=["knife"])["done"] == 1
    s = gen("uncut", skills=["gripper"], after="knife", goal_stage="one_moved")
    assert s["done"] == 1, s["errors"]
    (f,) = out.glob("*_gripper-after-knife-to-one_moved.npz")
    from diffskill_ros.generate.jobs import goal_stage_of
    from diffskill_ros.generate.policy_chain import split_chain_name
    assert goal_stage_of(f.name) == "one_moved" and goal_stage_of("train_00001_gripper.npz") is None
    assert split_chain_name(f.stem.split("_", 2)[2]) == ("gripper", "knife", None)
    c = read_trajectory(f)
    assert c.meta.skill == "gripper" and c.meta.config_index == i
    assert c.meta.extra["stage"] == "after_knife->one_moved"
    np.testing.assert_allclose(c.goal_particles, later.goal_particles)
    import diffskill_ros.generate.jobs as jobs
    from diffskill_ros.evaluation.imitation_gap import demo_start
    start = demo_start(jobs.get_env("CutRearrange", "tiny"), out, f.name, c)  # rebuilt with its goal stage
    assert start.stage == "after_knife->one_moved"
    np.testing.assert_array_equal(start.goal_particles, later.goal_particles)
    # the same tool twice: only toward a later goal
    with pytest.raises(ValueError, match="later stage"):
        gen("cut", skills=["gripper"], after="gripper")
    assert gen("cut", skills=["gripper"])["done"] == 1
    s = gen("cut", skills=["gripper"], after="gripper", goal_stage="both_moved")
    assert s["done"] == 1, s["errors"]
    (g,) = out.glob("*_gripper-after-gripper-to-both_moved.npz")
    assert read_trajectory(g).meta.extra["stage"] == "after_gripper->both_moved"
    assert gen("cut", skills=["gripper"], after="gripper", goal_stage="both_moved")["skipped"] == 1  # resumes
    # a goal before the init fails before any job runs, as a usage error on the command line
    assert cli_main(["--task", "CutRearrange", "--configs", "1", "--profile", "tiny", "--out", str(out),
                     "--stages", "one_moved", "--tools", "gripper", "--goal-stage", "cut", "--workers", "0"]) == 2
    assert "not a later stage" in capsys.readouterr().err
