"""``ros2 topic`` look-alike: ``list``, ``info``, ``echo``, ``hz`` (ros2cli has no wheel).

Usage::

    python -m diffskill_ros.topic list [-t] [-c]
    python -m diffskill_ros.topic info NAME [-v]
    python -m diffskill_ros.topic echo NAME [TYPE] [--once] [--no-arr] [--truncate-length N]
    python -m diffskill_ros.topic hz NAME [-w WINDOW] [--duration S]

There is no daemon: each call joins the graph with a hidden node and waits briefly for
discovery (``--spin-time``). ``echo`` picks a QoS compatible with the publishers found (reliable
and/or transient-local when all of them are), like ros2cli, so latched topics replay.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from ros_tools._graph import (import_type, msg_to_plain, other_nodes, spin_until_stable, start_probe,
                              stop_probe, to_yaml, topic_types)


def _list(node, args) -> int:
    def query():
        names = node.get_topic_names_and_types()
        return sorted((n, tuple(t)) for n, t in names if args.include_hidden_topics or "/_" not in n)
    topics = spin_until_stable(node, query, args.spin_time)
    if args.count_topics:
        print(len(topics))
        return 0
    for name, types in topics:
        print(f"{name} [{', '.join(types)}]" if args.show_types else name)
    return 0


def _qos_text(q) -> list[str]:
    dur = lambda d: "Infinite" if d.nanoseconds in (0, 0x7FFFFFFFFFFFFFFF) else f"{d.nanoseconds} nanoseconds"
    return [
        "QoS profile:",
        f"  Reliability: {q.reliability.name}",
        f"  History (Depth): {q.history.name} ({q.depth})",
        f"  Durability: {q.durability.name}",
        f"  Lifespan: {dur(q.lifespan)}",
        f"  Deadline: {dur(q.deadline)}",
        f"  Liveliness: {q.liveliness.name}",
        f"  Liveliness lease duration: {dur(q.liveliness_lease_duration)}",
    ]


def _info(node, args) -> int:
    types = topic_types(node, args.topic_name, args.spin_time)
    if not types:
        print(f"Unknown topic '{args.topic_name}'", file=sys.stderr)
        return 1
    # Each remote participant's endpoints arrive separately (no daemon holds the graph), so the
    # answer counts as settled only once the node list and both counts stopped changing.
    def query():
        return (tuple(sorted(other_nodes(node))), len(node.get_publishers_info_by_topic(args.topic_name)),
                len(node.get_subscriptions_info_by_topic(args.topic_name)))
    spin_until_stable(node, query, args.spin_time, settle=1.0)
    pubs = node.get_publishers_info_by_topic(args.topic_name)
    subs = node.get_subscriptions_info_by_topic(args.topic_name)
    print(f"Type: {', '.join(types)}")
    for label, infos in (("Publisher", pubs), ("Subscription", subs)):
        if args.verbose:
            print()
        print(f"{label} count: {len(infos)}")
        if not args.verbose:
            continue
        for i in infos:
            print()
            print(f"Node name: {i.node_name}\nNode namespace: {i.node_namespace}\nTopic type: {i.topic_type}")
            print(f"Topic type hash: {i.topic_type_hash}\nEndpoint type: {i.endpoint_type.name}")
            print("GID: " + ".".join(f"{b:02x}" for b in i.endpoint_gid))
            print("\n".join(_qos_text(i.qos_profile)))
    return 0


def _matching_qos(node, topic: str, depth: int = 10) -> QoSProfile:
    pubs = node.get_publishers_info_by_topic(topic)
    reliable = bool(pubs) and all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in pubs)
    latched = bool(pubs) and all(p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in pubs)
    return QoSProfile(depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def _resolve_type(node, args) -> Any:
    if args.message_type:
        return import_type(args.message_type)
    types = topic_types(node, args.topic_name, min(args.spin_time, 1.0))
    if not types:
        print(f"WARNING: topic [{args.topic_name}] does not appear to be published yet", file=sys.stderr)
        types = topic_types(node, args.topic_name, args.timeout)
    if not types:
        return None
    # Let publishers finish discovery so the QoS choice sees all of them.
    spin_until_stable(node, lambda: len(node.get_publishers_info_by_topic(args.topic_name)), 1.0, 0.3)
    return import_type(types[0])


def _echo(node, args) -> int:
    cls = _resolve_type(node, args)
    if cls is None:
        print(f"Could not determine the type for the passed topic {args.topic_name}", file=sys.stderr)
        return 1
    got = []

    def callback(msg):
        if args.once and got:
            return
        got.append(1)
        body = to_yaml(msg_to_plain(msg, None if args.full_length else args.truncate_length, args.no_arr))
        print(body + "\n---", flush=True)
    node.create_subscription(cls, args.topic_name, callback, _matching_qos(node, args.topic_name))
    t0 = time.monotonic()
    while rclpy.ok() and not (args.once and got):
        rclpy.spin_once(node, timeout_sec=0.1)
        if args.timeout is not None and not got and time.monotonic() - t0 > args.timeout:
            print(f"no message on {args.topic_name} within {args.timeout} s", file=sys.stderr)
            return 1
    return 0


def _hz(node, args) -> int:
    cls = _resolve_type(node, args)
    if cls is None:
        print(f"Could not determine the type for the passed topic {args.topic_name}", file=sys.stderr)
        return 1
    stamps: list[float] = []

    def callback(_msg):
        stamps.append(time.monotonic())
        del stamps[:-args.window - 1]
    node.create_subscription(cls, args.topic_name, callback, _matching_qos(node, args.topic_name))
    t0 = last_print = time.monotonic()
    while rclpy.ok():
        rclpy.spin_once(node, timeout_sec=0.05)
        now = time.monotonic()
        if now - last_print >= 1.0:
            last_print = now
            if len(stamps) < 2:
                print("no new messages", flush=True)
            else:
                d = [b - a for a, b in zip(stamps, stamps[1:])]
                mean = sum(d) / len(d)
                std = statistics.pstdev(d)
                print(f"average rate: {1.0 / mean:.3f}\n\tmin: {min(d):.3f}s max: {max(d):.3f}s "
                      f"std dev: {std:.5f}s window: {len(stamps)}", flush=True)
        if args.duration is not None and now - t0 >= args.duration:
            return 0
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (sub-commands list, info, echo, hz)."""
    p = argparse.ArgumentParser(prog="python -m diffskill_ros.topic", description=__doc__.split("\n")[0])
    p.add_argument("--spin-time", type=float, default=3.0, help="max seconds to wait for discovery")
    sub = p.add_subparsers(dest="verb", required=True)
    s = sub.add_parser("list", help="Output a list of available topics")
    s.add_argument("-t", "--show-types", action="store_true")
    s.add_argument("-c", "--count-topics", action="store_true")
    s.add_argument("--include-hidden-topics", action="store_true")
    s = sub.add_parser("info", help="Print information about a topic")
    s.add_argument("topic_name")
    s.add_argument("-v", "--verbose", action="store_true")
    for verb in ("echo", "hz"):
        s = sub.add_parser(verb, help="Output messages from a topic" if verb == "echo" else "Print the average publishing rate")
        s.add_argument("topic_name")
        s.add_argument("message_type", nargs="?", help="e.g. sensor_msgs/msg/Image (default: from the graph)")
        s.add_argument("--timeout", type=float, default=None, help="give up after this many seconds without a message")
    e = sub.choices["echo"]
    e.add_argument("--once", action="store_true", help="print the first message received and exit")
    e.add_argument("--no-arr", action="store_true", help="do not print array fields")
    e.add_argument("--truncate-length", "-l", type=int, default=128, help="array/string length cap")
    e.add_argument("--full-length", "-f", action="store_true", help="do not truncate arrays")
    h = sub.choices["hz"]
    h.add_argument("-w", "--window", type=int, default=10000, help="window size in messages")
    h.add_argument("--duration", type=float, default=None, help="exit after this many seconds")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    node = start_probe("_diffskill_topic")
    try:
        return {"list": _list, "info": _info, "echo": _echo, "hz": _hz}[args.verb](node, args)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        stop_probe(node)


if __name__ == "__main__":
    sys.exit(main())
