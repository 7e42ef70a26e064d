"""``ros2 node`` look-alike: ``list`` and ``info`` (ros2cli has no wheel).

Usage::

    python -m diffskill_ros.node list [-a] [-c]
    python -m diffskill_ros.node info NODE_NAME
"""

from __future__ import annotations

import argparse
import sys

from rclpy.executors import ExternalShutdownException

from ros_tools._graph import spin_until_stable, start_probe, stop_probe


def _fqn(name: str, ns: str) -> str:
    return (ns.rstrip("/") + "/" + name) if ns != "/" else "/" + name


def _nodes(node, show_all: bool) -> list[str]:
    names = [_fqn(n, ns) for n, ns in node.get_node_names_and_namespaces()]
    return sorted(n for n in names if show_all or not n.rsplit("/", 1)[-1].startswith("_"))


def _list(node, args) -> int:
    names = spin_until_stable(node, lambda: _nodes(node, args.all), args.spin_time)
    if args.count_nodes:
        print(len(names))
    else:
        for n in names:
            print(n)
    return 0


def _info(node, args) -> int:
    target = args.node_name if args.node_name.startswith("/") else "/" + args.node_name
    names = spin_until_stable(node, lambda: [n for n in _nodes(node, True) if n == target], args.spin_time)
    if not names:
        print(f"Unable to find node '{target}'", file=sys.stderr)
        return 1
    ns, _, name = target.rpartition("/")
    ns = ns or "/"
    # The node's endpoints arrive with separate discovery messages; let them settle too.
    spin_until_stable(node, lambda: node.get_publisher_names_and_types_by_node(name, ns), 1.0, 0.3)
    print(target)
    for label, fn in (("Subscribers", node.get_subscriber_names_and_types_by_node),
                      ("Publishers", node.get_publisher_names_and_types_by_node),
                      ("Service Servers", node.get_service_names_and_types_by_node),
                      ("Service Clients", node.get_client_names_and_types_by_node)):
        print(f"  {label}:")
        for topic, types in sorted(fn(name, ns)):
            print(f"    {topic}: {', '.join(types)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    p = argparse.ArgumentParser(prog="python -m diffskill_ros.node")
    p.add_argument("--spin-time", type=float, default=3.0, help="max seconds to wait for discovery")
    sub = p.add_subparsers(dest="verb", required=True)
    s = sub.add_parser("list", help="Output a list of available nodes")
    s.add_argument("-a", "--all", action="store_true", help="include hidden nodes")
    s.add_argument("-c", "--count-nodes", action="store_true")
    s = sub.add_parser("info", help="Output information about a node")
    s.add_argument("node_name")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    node = start_probe("_diffskill_node")
    try:
        return {"list": _list, "info": _info}[args.verb](node, args)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        stop_probe(node)


if __name__ == "__main__":
    sys.exit(main())
