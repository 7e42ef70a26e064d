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
import weakref
from pathlib import Path

#: Fast DDS profile for same-host stacks and tests (docs: shared/ros_interfaces.md B.3.4).
#: - participant: fast initial announcements remove LOCALHOST mode's 2.5-3.5 s discovery tail.
#: - writer heartbeat 2 ms (Fast DDS default 3 s) and reader heartbeat response 0 s (default 5 ms):
#:   a reliable sample whose piggy-backed ack is missed is otherwise acknowledged only at the next
#:   periodic heartbeat, so ``wait_for_all_acked`` (lockstep: the sim must hold a command before
#:   ``/sim/step``) took 3 s on ~40% of publishes (measured: p90 2953 ms -> 2.5 ms). Heartbeats
#:   are only sent while a sample is unacknowledged, so idle writers cost nothing.
PROFILE_XML = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="fast_discovery" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <initialAnnouncements><count>20</count><period><nanosec>100000000</nanosec></period></initialAnnouncements>
          <leaseAnnouncement><sec>1</sec></leaseAnnouncement>
          <leaseDuration><sec>10</sec></leaseDuration>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="prompt_heartbeats" is_default_profile="true">
    <times><heartbeatPeriod><sec>0</sec><nanosec>2000000</nanosec></heartbeatPeriod></times>
  </data_writer>
  <data_reader profile_name="prompt_acknacks" is_default_profile="true">
    <times><heartbeatResponseDelay><sec>0</sec><nanosec>0</nanosec></heartbeatResponseDelay></times>
  </data_reader>
</profiles>
"""


def fastdds_profile() -> Path:
    """Path of a file holding :data:`PROFILE_XML` (written once per content to the temp directory)."""
    import hashlib
    digest = hashlib.sha256(PROFILE_XML.encode()).hexdigest()[:12]
    out = Path(tempfile.gettempdir()) / f"diffskill_ros_fastdds_profile_{digest}.xml"
    if not out.exists():
        tmp = out.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(PROFILE_XML)
        os.replace(tmp, out)  # concurrent first writers never leave a half file
    return out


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


#: the domain locks this process holds (closed ones drop out with their sockets)
_HELD: "weakref.WeakSet[socket.socket]" = weakref.WeakSet()


def lock_domain(lo: int = 1, hi: int = 101) -> tuple[int, socket.socket]:
    """A ROS_DOMAIN_ID in [lo, hi] that no cooperating process holds, and the socket that holds it.

    Locks like launch_testing's domain_coordinator: by binding local TCP port 32768 + id; the id
    stays reserved until the returned socket is closed, and every child it was passed to
    (:func:`domain_lock_fds`) has exited.

    Raises:
        RuntimeError: every id in the range is taken.
    """
    ids = list(range(lo, hi + 1))
    random.shuffle(ids)
    for d in ids:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            s.bind(("127.0.0.1", 32768 + d))
        except OSError:
            s.close()
            continue
        _HELD.add(s)
        return d, s
    raise RuntimeError(f"no free ROS_DOMAIN_ID in {lo}..{hi}")


def domain_lock_fds() -> tuple[int, ...]:
    """File descriptors of the domain locks this process holds (:func:`lock_domain`), for a node
    child's ``subprocess.Popen(pass_fds=...)``.

    A bound port stays bound while any process holds it, so a node started with these keeps its
    domain reserved for as long as it lives. Without them, a node that outlives its parent (the
    parent killed; the node in a session of its own) would answer the next holder of the id.
    """
    return tuple(s.fileno() for s in list(_HELD) if s.fileno() >= 0)


def domain_range() -> tuple[int, int]:
    """The domain-id range to allocate from: ``DIFFSKILL_ROS_DOMAIN_RANGE=lo-hi`` or 1-101."""
    lo, hi = (int(x) for x in os.environ.get("DIFFSKILL_ROS_DOMAIN_RANGE", "1-101").split("-"))
    return lo, hi
