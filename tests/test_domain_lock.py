"""ROS_DOMAIN_ID locks (ros_tools.lock_domain): a node child holds its domain for as long as it lives."""

import subprocess
import sys

import pytest

from ros_tools import domain_lock_fds, lock_domain


def _sleeper(pass_lock: bool) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], start_new_session=True,
                            pass_fds=domain_lock_fds() if pass_lock else ())


def test_a_child_given_the_lock_keeps_the_domain_reserved_after_its_parent_lets_go():
    d, sock = lock_domain(150, 180)  # outside the tests' 1-101, so no running test is disturbed
    assert sock.fileno() in domain_lock_fds()
    with pytest.raises(RuntimeError, match="no free ROS_DOMAIN_ID"):
        lock_domain(d, d)
    plain, holder = _sleeper(False), _sleeper(True)
    try:
        sock.close()  # the parent lets go (or dies): the orphan still holds the id
        assert sock.fileno() not in domain_lock_fds()
        with pytest.raises(RuntimeError, match="no free ROS_DOMAIN_ID"):
            lock_domain(d, d)
        holder.kill()
        holder.wait()
        again, s2 = lock_domain(d, d)  # free once the last holder has exited
        assert again == d
        s2.close()
    finally:
        for p in (plain, holder):
            p.kill()
            p.wait()
