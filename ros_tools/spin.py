"""The ``main()`` every node shares: init, build, spin until Ctrl-C / shutdown, clean up, exit code."""

from __future__ import annotations

import sys
from typing import Callable


def node_help(prog: str, config_cls: type, description: str) -> str:
    """The ``--help`` text of a node: usage, what it does, every parameter with its default."""
    import textwrap

    from msgs_adapters.params import parameters_help

    usage = f"usage: python -m {prog} [-h] [--ros-args [-p NAME:=VALUE ...] [--params-file FILE] [-r __ns:=/NS] ...]"
    params = f"parameters (set with -p NAME:=VALUE or a params file; {prog}/params.yaml lists them):"
    return f"{usage}\n\n{textwrap.fill(description, 100)}\n\n{params}\n{parameters_help(config_cls)}"


def run_node(prog: str, make_node: Callable[[], object], args: list[str] | None = None,
             errors: tuple[type[BaseException], ...] = (ValueError, TypeError, RuntimeError),
             config_cls: type | None = None, description: str = "") -> int:
    """Run ``make_node()`` until Ctrl-C or an external shutdown.

    Args:
        prog: name for error messages ('sim_node').
        make_node: builds the node (parameters are read and validated there).
        args: ROS arguments (default ``sys.argv``).
        errors: exceptions that mean bad parameters / inputs: printed as ``prog: message``, exit 2.
        config_cls: the node's parameter dataclass; with it, ``-h`` / ``--help`` (before
            ``--ros-args``) prints :func:`node_help` and exits 0 without starting anything.
        description: what the node does, for the help text.

    Returns:
        0 after a clean shutdown or a help text, 2 on one of ``errors``.
    """
    argv = sys.argv if args is None else args
    user = argv[:argv.index("--ros-args")] if "--ros-args" in argv else argv
    if config_cls is not None and any(a in ("-h", "--help") for a in user):
        print(node_help(prog, config_cls, description))
        return 0
    import rclpy
    from rclpy.executors import ExternalShutdownException

    rclpy.init(args=argv)
    node = None
    try:
        node = make_node()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except errors as exc:
        print(f"{prog}: {exc}", file=sys.stderr, flush=True)
        return 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
