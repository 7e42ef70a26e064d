"""Fixtures for ROS tests (helpers in ros_helpers.py; its docstring states the isolation rules)."""

from __future__ import annotations

from pathlib import Path

import pytest

try:
    import rclpy  # noqa: F401
except ImportError:  # pragma: no cover - without the 'ros' extra
    collect_ignore_glob = ["test_*.py"]
else:
    from ros_helpers import Domain, Probe, Proc


def pytest_collection_modifyitems(config, items):
    """Mark every test under tests/ros with ``ros``."""
    here = Path(__file__).parent
    for item in items:
        if here in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.ros)


@pytest.fixture
def ros_domain():
    """A unique ROS_DOMAIN_ID for this test, exported (with LOCALHOST discovery) to os.environ."""
    d = Domain()
    yield d.id
    d.close()


@pytest.fixture(scope="module")
def module_ros_domain():
    """Like ``ros_domain``, shared by one module (for an expensive shared node process)."""
    d = Domain()
    yield d.id
    d.close()


@pytest.fixture
def spawn(tmp_path):
    """Factory ``spawn(cmd, name) -> Proc``; every spawned process group is stopped at teardown."""
    procs: list[Proc] = []

    def _spawn(cmd: list[str], name: str = "proc", env: dict[str, str] | None = None) -> Proc:
        p = Proc([str(c) for c in cmd], tmp_path / f"{name}-{len(procs)}.log", env)
        procs.append(p)
        return p
    yield _spawn
    for p in procs:
        p.stop()


@pytest.fixture
def probe(ros_domain):
    """A ``Probe`` node in this test's domain."""
    p = Probe()
    yield p
    p.close()


@pytest.fixture(scope="module")
def module_probe(module_ros_domain):
    """A ``Probe`` node in the module's domain."""
    p = Probe()
    yield p
    p.close()
