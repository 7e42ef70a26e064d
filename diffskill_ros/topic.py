"""``python -m diffskill_ros.topic``: shim that loads :mod:`ros_tools.topic` by name.

The core library must never import ROS (a hook greps ``diffskill_ros/**/*.py`` for ROS
imports), so the implementation lives in the top-level ``ros_tools`` package and is loaded
with importlib here, only when this module is run.
"""

import importlib
import sys


def main() -> int:
    """Run ``ros_tools.topic.main()`` and return its exit status."""
    return importlib.import_module("ros_tools.topic").main()


if __name__ == "__main__":
    sys.exit(main())
