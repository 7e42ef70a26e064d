"""ROS-side tools that stand in for ros2cli and launch, which have no PyPI wheels.

``topic`` (``ros2 topic list|info|echo|hz``), ``node`` (``ros2 node list|info``), ``launch``
(a supervisor for the node stack) and ``bench`` (ROS figures for ``diffskill_ros.bench ros``).
They live outside ``diffskill_ros`` because that core library must never import ROS; the
``diffskill_ros.topic|node|launch`` modules are import shims that load these by name.
"""

import os
import random
import socket
import tempfile
from pathlib import Path

_PROFILE_FILE = Path(__file__).with_name("fastdds_profile.xml")


def fastdds_profile() -> Path:
    """Path of the Fast DDS profile that removes LOCALHOST mode's 2.5-3.5 s discovery tail.

    The file ships next to this module; where an install lacks it (no package data), the same
    XML is written once to the temp directory.
    """
    if _PROFILE_FILE.exists():
        return _PROFILE_FILE
    out = Path(tempfile.gettempdir()) / "diffskill_ros_fastdds_profile.xml"
    if not out.exists():
        out.write_text(_PROFILE_XML)
    return out


_PROFILE_XML = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="fast_discovery" is_default_profile="true">
    <rtps><builtin><discovery_config>
      <initialAnnouncements><count>20</count><period><nanosec>100000000</nanosec></period></initialAnnouncements>
      <leaseAnnouncement><sec>1</sec></leaseAnnouncement>
      <leaseDuration><sec>10</sec></leaseDuration>
    </discovery_config></builtin></rtps>
  </participant>
</profiles>
"""


def default_ros_env(env: dict | None = None) -> dict:
    """Environment for ROS processes: a copy of ``env`` (default ``os.environ``) plus defaults.

    Sets, only where unset: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (discovery traffic stays
    on this machine) and ``FASTRTPS_DEFAULT_PROFILES_FILE`` (fast discovery profile). Nothing is
    removed, so the wheels' bootstrap pair (``LD_LIBRARY_PATH``,
    ``_ROS_WHEELS_BOOTSTRAP_COMPLETE``) reaches children intact.
    """
    import os

    out = dict(os.environ if env is None else env)
    out.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    out.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(fastdds_profile()))
    return out


def lock_domain(lo: int = 1, hi: int = 101) -> tuple[int, socket.socket]:
    """A ROS_DOMAIN_ID in [lo, hi] that no cooperating process holds, and the socket that holds it.

    Locks like launch_testing's domain_coordinator: by binding local TCP port 32768 + id; the id
    stays reserved until the returned socket is closed.

    Raises:
        RuntimeError: every id in the range is taken.
    """
    ids = list(range(lo, hi + 1))
    random.shuffle(ids)
    for d in ids:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            s.bind(("127.0.0.1", 32768 + d))
            return d, s
        except OSError:
            s.close()
    raise RuntimeError(f"no free ROS_DOMAIN_ID in {lo}..{hi}")


def domain_range() -> tuple[int, int]:
    """The domain-id range to allocate from: ``DIFFSKILL_ROS_DOMAIN_RANGE=lo-hi`` or 1-101."""
    lo, hi = (int(x) for x in os.environ.get("DIFFSKILL_ROS_DOMAIN_RANGE", "1-101").split("-"))
    return lo, hi
