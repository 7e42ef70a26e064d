"""The dependency rule, enforced: *_node -> msgs_adapters, diffskill_ros -> numpy/taichi/torch."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ROS = ("rclpy", "std_srvs", "rosgraph_msgs", "builtin_interfaces", "lifecycle_msgs")
NODES = ("sim_node", "policy_node", "planner_node")


def imports(package: str) -> list[tuple[str, str]]:
    """(file, top-level module) for every import statement under ``package``."""
    out = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                out += [(str(path.relative_to(ROOT)), a.name.split(".")[0]) for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                out.append((str(path.relative_to(ROOT)), node.module.split(".")[0]))
    return out


def is_ros(mod: str) -> bool:
    return mod in ROS or mod.endswith("_msgs") or mod in ("msgs_adapters", "ros_tools") or mod in NODES


def test_core_library_never_imports_ros():
    bad = [(f, m) for f, m in imports("diffskill_ros") if is_ros(m)]
    assert not bad, f"diffskill_ros must not import ROS or node packages: {bad}"


def test_msgs_adapters_import_no_torch_taichi_or_nodes():
    bad = [(f, m) for f, m in imports("msgs_adapters") if m in ("torch", "taichi", "diffskill_ros", *NODES)]
    assert not bad, f"msgs_adapters must stay pure conversions: {bad}"


@pytest.mark.parametrize("node", NODES)
def test_node_packages_do_not_import_each_other(node):
    if not (ROOT / node).exists():
        pytest.skip(f"{node} not present")
    others = set(NODES) - {node}
    bad = [(f, m) for f, m in imports(node) if m in others]
    assert not bad, f"{node} imports another node package: {bad}"


@pytest.mark.parametrize("node", ["planner_node", "policy_node"])
def test_planning_and_policy_use_only_what_a_robot_has(node):
    """No simulator-only topic (ground-truth particles, sim clock internals) in the robot-side nodes,
    so they run unchanged against a real RGB-D camera and arm."""
    sim_only = ("dough/points", "PointCloud2", "diffskill_ros.sim")
    bad = [(str(p.relative_to(ROOT)), s) for p in sorted((ROOT / node).rglob("*.py"))
           for s in sim_only if s in p.read_text()]
    assert not bad, f"{node} uses simulator-only inputs: {bad}"
