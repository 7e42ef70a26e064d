"""Throwaway rclpy talker used by the CLI and launcher tests (a real separate process).

Parameters: ``period`` (s), ``fail_after`` (s, exit 3 after this long; <= 0 never),
``latched`` (also publish a transient-local String on /latched once).
"""

import os
import sys
import threading

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile
from sensor_msgs.msg import Image
from std_msgs.msg import String


class Talker(Node):
    """Publishes std_msgs/String on /chatter and a 4x3 rgb8 Image on /image at ``1/period`` Hz."""

    def __init__(self) -> None:
        super().__init__("talker")
        self.period = self.declare_parameter("period", 0.05).value
        self.fail_after = self.declare_parameter("fail_after", 0.0).value
        self.count = 0
        self.chatter = self.create_publisher(String, "chatter", 10)
        self.image = self.create_publisher(Image, "image", 10)
        latched = self.create_publisher(String, "latched", QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        latched.publish(String(data="latched hello"))
        self.t0 = self.get_clock().now()
        self.create_timer(self.period, self.timer_callback)
        self.get_logger().info("talker up")

    def timer_callback(self) -> None:
        self.count += 1
        self.chatter.publish(String(data=f"hello {self.count}"))
        img = Image(height=3, width=4, encoding="rgb8", step=12, data=bytes(range(36)))
        img.header.frame_id = "camera_color_optical_frame"
        self.image.publish(img)
        if self.fail_after > 0 and (self.get_clock().now() - self.t0).nanoseconds > self.fail_after * 1e9:
            self.get_logger().error("failing on purpose")
            raise SystemExit(3)


def main() -> int:
    rclpy.init(args=sys.argv)
    node = Talker()
    code = 0
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        print("talker: interrupted, shutting down", flush=True)
    except SystemExit as exc:
        code = int(exc.code or 0)
    finally:
        # DDS teardown now and then hangs for seconds after a SIGINT (rclpy/Fast DDS, not ours; a CI
        # run saw it outlast the launcher's 5 s). These tests are about the launcher and the CLIs,
        # so the talker exits with its code if teardown takes more than 3 s.
        watchdog = threading.Timer(3.0, os._exit, (code,))
        watchdog.daemon = True
        watchdog.start()
        node.destroy_node()
        rclpy.try_shutdown()
        watchdog.cancel()
    return code


if __name__ == "__main__":
    sys.exit(main())
