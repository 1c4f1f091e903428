"""Spinning that survives one bad take: a motor-rate node must not die of a single message."""

from __future__ import annotations

import rclpy
from rclpy.executors import Executor
from rclpy.node import Node


def spin(executor: Executor, node: Node) -> None:
    """executor.spin(), except that an error taking one message is logged and spinning goes on.

    rclpy raises RuntimeError from take_message when it cannot convert a message (seen here while
    a publisher process was stopped and resumed, and at shutdown). KeyboardInterrupt and
    ExternalShutdownException still end the spin.
    """
    while rclpy.ok(context=node.context):
        try:
            executor.spin_once(timeout_sec=0.1)
        except RuntimeError as exc:
            if not rclpy.ok(context=node.context):
                return
            node.get_logger().error(f'executor: {exc}; spinning on')
