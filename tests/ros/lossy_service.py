"""A /sim/reset_tools that loses answers, in front of the real one (a separate test process).

Stands for what the policy node must survive: Fast DDS losing a service answer, or a real arm's
reset that hangs. Requests are numbered from 1; those listed in the ``drop`` parameter (or all,
with ``drop_all``) are never answered, the others are forwarded to ``sim/reset_tools_real`` (a
sim_node started with ``-r sim/reset_tools:=sim/reset_tools_real``) and its answer returned.
Each request prints one line, ``request N: dropped`` or ``request N: forwarded``.
"""

import sys

import rclpy
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.task import Future
from std_srvs.srv import Trigger


class LossyService(Node):
    """See the module docstring."""

    def __init__(self) -> None:
        super().__init__("lossy_service")
        self.drop = set(self.declare_parameter("drop", [1]).value)
        self.drop_all = self.declare_parameter("drop_all", False).value
        self.count = 0
        group = ReentrantCallbackGroup()
        self.real = self.create_client(Trigger, "sim/reset_tools_real", callback_group=group)
        self.create_service(Trigger, "sim/reset_tools", self.callback, callback_group=group)
        self.get_logger().info("lossy_service up")

    async def callback(self, request, response):
        self.count += 1
        n = self.count
        if self.drop_all or n in self.drop:
            print(f"request {n}: dropped", flush=True)
            await Future()  # never done: this request is never answered
        answer = await self.real.call_async(request)
        print(f"request {n}: forwarded", flush=True)
        response.success, response.message = answer.success, answer.message
        return response


def main() -> int:
    rclpy.init(args=sys.argv)
    node = LossyService()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
