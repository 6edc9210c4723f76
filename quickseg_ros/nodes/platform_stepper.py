"""Rotating-platform stepper: publishes the step counter on /platform/step (std_msgs/UInt32).

The paper's platform turns one revolution in about 10 s in 12 steps; cameras in
``trigger: platform_step`` mode take one frame per step. On a real cell this node is where
the turntable motor is commanded; here it keeps the timing.
"""
from __future__ import annotations

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import UInt32

from ..ros_helpers import judge_parameter_changes, prepare_dds, reliable_qos, spin_until_shutdown


class PlatformStepper(Node):
    def __init__(self, **kwargs):
        super().__init__("platform_stepper", **kwargs)

        def param(name, default, description):
            return self.declare_parameter(name, default, ParameterDescriptor(description=description)).value

        self.steps_per_revolution = int(param("steps_per_revolution", 12, "Platform steps per revolution"))
        self.revolution_s = float(param("revolution_s", 10.0, "Seconds per revolution"))
        self.total_steps = int(param("total_steps", 0, "Stop after this many steps (0 = run forever)"))
        topic = param("step_topic", "/platform/step", "Topic of the step counter")
        if self.steps_per_revolution <= 0 or self.revolution_s <= 0 or self.total_steps < 0:
            raise ValueError("steps_per_revolution and revolution_s must be > 0, total_steps >= 0")
        self.publisher = self.create_publisher(UInt32, topic, reliable_qos(50))
        self.step = 0
        self.timer = self.create_timer(self.revolution_s / self.steps_per_revolution, self._tick)
        judge_parameter_changes(self)  # they are read at start: a run-time change is refused

    def _tick(self) -> None:
        if self.total_steps and self.step >= self.total_steps:
            self.timer.cancel()
            self.get_logger().info(f"done after {self.step} steps")
            return
        self.publisher.publish(UInt32(data=self.step))
        self.step += 1


def main(args=None) -> None:
    prepare_dds()
    rclpy.init(args=args)
    node = PlatformStepper()
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spin_until_shutdown(executor)
    node.destroy_node()
    rclpy.try_shutdown()
