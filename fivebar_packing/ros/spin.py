"""Spinning that survives one bad take (a motor-rate node must not die of a single message), and
the nodes' shared main()."""

from __future__ import annotations

import sys
from collections.abc import Callable

import rclpy
from rclpy.executors import Executor, ExternalShutdownException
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


def run_node(name: str, make_node: Callable[[], Node], make_executor: Callable[[], Executor],
             args: list[str] | None = None) -> None:
    """A node's main(), the Jazzy way: rclpy.init, spin, and on Ctrl-C or an external shutdown
    destroy the node and try_shutdown. A ValueError while making the node (parameters that do
    not fit together) is printed with the node's name, without a traceback, exit code 2."""
    rclpy.init(args=args)
    node = None
    try:
        node = make_node()
        executor = make_executor()
        executor.add_node(node)
        spin(executor, node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ValueError as exc:
        if node is not None:
            raise
        print(f'{name}: {exc}', file=sys.stderr)
        raise SystemExit(2) from None
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
