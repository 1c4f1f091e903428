"""Spinning that survives one bad take (a motor-rate node must not die of a single message), and
the nodes' shared main()."""

from __future__ import annotations

import sys
import threading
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
    """A topic taken by a thread of the node, not by an executor callback per message (a
    callback costs a Python process a wait-set rebuild and a dispatch: about a third of a core
    for the 500 Hz stream): DDS queues the messages (in C++) and take() empties the queue.
    newest_only: only the newest goes to on_message (a view; qos NEWEST_ONLY then fits); else
    every message queued, in order (a recording: give the qos a depth for a take's batch).
    on_message(data, info) as a raw subscription's callback gets them (raw=False: the message).
    PolledTakers calls take() for several topics from one timer."""

    def __init__(self, node: Node, msg_type: Any, topic: str, on_message: Callable[[Any, dict[str, Any]], None],
                 raw: bool = True, qos: QoSProfile = NEWEST_ONLY, newest_only: bool = True):
        self.node, self.msg_type, self.raw, self.on_message = node, msg_type, raw, on_message
        self.newest_only = newest_only
        self.sub = node.create_subscription(msg_type, topic, lambda *_: None, qos,
                                            callback_group=PolledCallbackGroup(), raw=raw)

    def take(self) -> None:
        """What has come since the last take."""
        newest = None
        while (taken := self.sub.handle.take_message(self.msg_type, self.raw)) is not None:
            if self.newest_only:
                newest = taken
            else:
                self.on_message(taken[0], taken[1])
        if newest is not None:
            self.on_message(newest[0], newest[1])

    def destroy(self) -> None:
        self.node.destroy_subscription(self.sub)


class PolledTakers:
    """PolledTaker topics all taken together rate_hz times a second: by one timer of the node's
    executor (thread=None; each wake rebuilds the wait set in Python, some 0.5 ms here), or by a
    thread of their own named `thread`, which sleeps between takes and never touches the
    executor (then on_message runs on that thread). Topics may be added while it runs."""

    def __init__(self, node: Node, rate_hz: float, thread: str | None = None):
        self.node = node
        self.takers: list[PolledTaker] = []  # replaced, never changed in place: a take reads a whole list
        self._period = 1.0 / rate_hz
        self._stop = threading.Event()
        self.timer = node.create_timer(self._period, self.take) if thread is None else None
        self._thread = threading.Thread(target=self._run, name=thread, daemon=True) if thread is not None else None
        if self._thread is not None:
            self._thread.start()

    def add(self, msg_type: Any, topic: str, on_message: Callable[[Any, dict[str, Any]], None], raw: bool = True,
            qos: QoSProfile = NEWEST_ONLY, newest_only: bool = True) -> PolledTaker:
        taker = PolledTaker(self.node, msg_type, topic, on_message, raw, qos, newest_only)
        self.takers = [*self.takers, taker]
        return taker

    def take(self) -> None:
        for taker in self.takers:
            taker.take()

    def _run(self) -> None:
        while not self._stop.wait(self._period):
            try:
                self.take()
            except (RuntimeError, ValueError) as exc:  # as spin_once: a message rclpy cannot take
                if not rclpy.ok(context=self.node.context):
                    return
                self.node.get_logger().error(f'{threading.current_thread().name}: {exc}; taking on')

    def stop(self) -> None:
        """End the thread (after its take under way); the subscriptions stay."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def destroy(self) -> None:
        """Stop taking (the thread ended, then what came since its last take taken), then drop
        the subscriptions."""
        self.stop()
        if self._thread is not None and rclpy.ok(context=self.node.context):
            self.take()
        if self.timer is not None:
            self.node.destroy_timer(self.timer)
        for taker in self.takers:
            taker.destroy()
        self.takers = []
