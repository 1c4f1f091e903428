"""Spinning that survives one bad take (a motor-rate node must not die of a single message), and
the nodes' shared main()."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

import rclpy
from rclpy.callback_groups import CallbackGroup
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..realtime import freeze_long_lived, release_long_lived
from .transport import this_host_only

# A node's executor wakes this often with nothing to do: each wake rebuilds the wait set in Python
# (a lifecycle node has some twenty entities), and a shutdown wakes it anyway (rclpy's guard).
SPIN_TIMEOUT_S = 1.0


def spin(executor: Executor, node: Node) -> None:
    """executor.spin(), except that an error taking one message is logged and spinning goes on.

    rclpy raises RuntimeError from take_message when it cannot convert a message (seen here while
    a publisher process was stopped and resumed, and at shutdown). KeyboardInterrupt and
    ExternalShutdownException still end the spin.
    """
    while rclpy.ok(context=node.context):
        spin_once(executor, node, SPIN_TIMEOUT_S)


def spin_once(executor: Executor, node: Node, timeout_sec: float = 0.1) -> None:
    """One executor.spin_once; a message rclpy cannot take is logged, not raised (see spin).

    ValueError too: rclpy's own parameter service raises it for a SetParameters request whose
    parameter type is no ParameterType (Parameter.Type(42)); any client could end the node with
    one. The request goes unanswered; the node spins on.
    """
    try:
        executor.spin_once(timeout_sec=timeout_sec)
    except (RuntimeError, ValueError) as exc:
        if rclpy.ok(context=node.context):
            node.get_logger().error(f'executor: {exc}; spinning on')


class StartRefusedError(Exception):
    """A node that must not run beside one already doing its job (run_node: exit code 4)."""


def run_node(name: str, make_node: Callable[[], Node], make_executor: Callable[[], Executor],
             args: list[str] | None = None) -> None:
    """A node's main(), the Jazzy way: rclpy.init, spin, and on Ctrl-C or an external shutdown
    destroy the node and try_shutdown. A ValueError while making the node (parameters that do
    not fit together) or --ros-args that rcl cannot parse are printed with the node's name,
    without a traceback, exit code 2; a StartRefusedError the same way, exit code 4."""
    this_host_only()
    try:
        rclpy.init(args=args)
    except RuntimeError as exc:  # rclpy's RCLError: the arguments did not parse
        print(f'{name}: bad --ros-args: {str(exc).split(", at ")[0]}', file=sys.stderr)
        raise SystemExit(2) from None
    node: Node | None = None
    executor: Executor | None = None
    try:
        node = make_node()
        executor = make_executor()
        executor.add_node(node)
        freeze_long_lived()
        spin(executor, node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except StartRefusedError as exc:
        print(f'{name}: {exc}', file=sys.stderr)
        raise SystemExit(4) from None
    except ValueError as exc:
        if node is not None:
            raise
        print(f'{name}: {exc}', file=sys.stderr)
        raise SystemExit(2) from None
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        node = executor = None
        release_long_lived()


class PolledCallbackGroup(CallbackGroup):
    """Entities the executor neither waits on nor runs: a thread of the node takes their messages
    itself (`subscription.handle.take_message`), as often as it needs rather than once a message."""

    def can_execute(self, entity: object) -> bool:
        return False

    def beginning_execution(self, entity: object) -> bool:
        return False

    def ending_execution(self, entity: object) -> None:
        pass


# Keep the newest only: a topic taken at a lower rate than it is published needs no more.
NEWEST_ONLY = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT)


class PolledTaker:
    """A topic taken by a timer at `rate_hz` rather than by an executor callback per message: a
    callback costs a Python process a wait-set rebuild and a dispatch (about a third of a core for
    the 500 Hz stream); here DDS queues the messages (in C++) and Python wakes rate_hz times a
    second. newest_only: only the newest of each wake goes to on_message (a view, a decimated
    recording; qos NEWEST_ONLY then fits); else every message queued, in order (a recording:
    give the qos a depth for rate_hz's batches). on_message(data, info) as a raw subscription's
    callback gets them (raw=False: the message)."""

    def __init__(self, node: Node, msg_type: Any, topic: str, rate_hz: float,
                 on_message: Callable[[Any, dict[str, Any]], None], raw: bool = True,
                 qos: QoSProfile = NEWEST_ONLY, newest_only: bool = True):
        self.node, self.msg_type, self.raw, self.on_message = node, msg_type, raw, on_message
        self.newest_only = newest_only
        self.sub = node.create_subscription(msg_type, topic, lambda *_: None, qos,
                                            callback_group=PolledCallbackGroup(), raw=raw)
        self.timer = node.create_timer(1.0 / rate_hz, self.take)

    def take(self) -> None:
        """What has come since the last take (the timer calls this)."""
        newest = None
        while (taken := self.sub.handle.take_message(self.msg_type, self.raw)) is not None:
            if self.newest_only:
                newest = taken
            else:
                self.on_message(taken[0], taken[1])
        if newest is not None:
            self.on_message(newest[0], newest[1])

    def destroy(self) -> None:
        self.node.destroy_timer(self.timer)
        self.node.destroy_subscription(self.sub)

