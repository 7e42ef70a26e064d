"""Transport settings the lockstep stack depends on (ros_tools.PROFILE_XML), across real processes."""

from __future__ import annotations

import time

from rclpy.duration import Duration
from std_msgs.msg import String

from ros_helpers import Probe, Proc, python_cmd


def test_reliable_publish_is_acknowledged_promptly(ros_domain, tmp_path):
    """policy_node waits for each lockstep command's ack before /sim/step; with Fast DDS's default
    3 s heartbeat ~40% of those waits took 3 s (an episode of 100 steps: 5 minutes)."""
    probe = Probe()
    echo = None
    try:
        pub = probe.node.create_publisher(String, "acks", 10)
        echo = Proc(python_cmd("-m", "diffskill_ros.topic", "echo", "/acks", "std_msgs/msg/String"),
                    tmp_path / "echo.log")
        probe.spin_until(lambda: pub.get_subscription_count() > 0, 30.0, "the echo subscriber")
        waits = []
        for i in range(30):
            t0 = time.perf_counter()
            pub.publish(String(data=f"ack me {i}"))
            assert pub.wait_for_all_acked(Duration(seconds=5.0))
            waits.append(time.perf_counter() - t0)
            probe.spin_for(0.02)
        waits.sort()
        assert waits[-1] < 0.5, f"slowest acknowledgement {waits[-1]:.3f} s (p50 {waits[15]:.4f} s)"
        echo.wait_for_output(r"ack me 29")
    finally:
        if echo is not None:
            echo.stop()
        probe.close()
