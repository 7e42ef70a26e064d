"""The ``main()`` every node shares: init, build, spin until Ctrl-C / shutdown, clean up, exit code."""

from __future__ import annotations

import sys
from typing import Callable


def run_node(prog: str, make_node: Callable[[], object], args: list[str] | None = None,
             errors: tuple[type[BaseException], ...] = (ValueError, TypeError, RuntimeError)) -> int:
    """Run ``make_node()`` until Ctrl-C or an external shutdown.

    Args:
        prog: name for error messages ('sim_node').
        make_node: builds the node (parameters are read and validated there).
        args: ROS arguments (default ``sys.argv``).
        errors: exceptions that mean bad parameters / inputs: printed as ``prog: message``, exit 2.

    Returns:
        0 after a clean shutdown, 2 on one of ``errors``.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    rclpy.init(args=sys.argv if args is None else args)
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
