"""Taichi's offline cache is written when a simulator process ends, also from a pool worker."""

import subprocess
import sys
import textwrap

import pytest

# A fresh process that builds a tiny Lift scene and renders it (once the renderer had run, Taichi
# never finalised at a plain exit before session 6). No step: its kernels would only add compile time.
_RENDER = textwrap.dedent("""
    from diffskill_ros.sim.backend import init_taichi
    from diffskill_ros.sim.env import DoughEnv
    from diffskill_ros.tasks import load_task
    from diffskill_ros.tasks.generators import make_configuration

    def render(_=None):
        init_taichi()
        task = load_task("Lift")
        env = DoughEnv(task, "tiny")
        env.reset(make_configuration(task, "train", 0, profile="tiny"))
        env.render()
        return env.n_particles
""")

_MAIN = _RENDER + "\nprint(render())\n"
_POOL = _RENDER + textwrap.dedent("""
    if __name__ == "__main__":
        import concurrent.futures as cf, multiprocessing as mp
        with cf.ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
            print(pool.submit(render).result())
""")


@pytest.mark.parametrize("script", [_MAIN, _POOL], ids=["process", "pool_worker"])
def test_a_simulator_process_writes_the_offline_cache_at_exit(tmp_path, monkeypatch, script):
    cache = tmp_path / "ticache"
    monkeypatch.setenv("DIFFSKILL_TAICHI_CACHE", str(cache))
    path = tmp_path / "run.py"
    path.write_text(script)
    r = subprocess.run([sys.executable, str(path)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert int(r.stdout.strip().splitlines()[-1]) > 0
    kernels = list(cache.glob("*.tic"))
    # Before session 6 nothing was written here: every process compiled every kernel cold.
    assert len(kernels) >= 3, sorted(p.name for p in cache.iterdir()) if cache.exists() else "no cache dir"
