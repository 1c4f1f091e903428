"""In-process rclpy test harness: a context, a spinning executor, and waiting for conditions."""

from __future__ import annotations

import gc
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.node import Node


class Harness:
    """Nodes under test and probe nodes, spun by one MultiThreadedExecutor on a thread."""

    def __init__(self) -> None:
        self.context = Context()
        rclpy.init(context=self.context)
        self.executor = MultiThreadedExecutor(num_threads=4, context=self.context)
        self.nodes: list[Node] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while self.context.ok() and not self._stop.is_set():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # the context went down under us
                if self.context.ok():
                    raise
                return

    def add(self, node: Node) -> Node:
        self.nodes.append(node)
        self.executor.add_node(node)
        # As run_node does for a node's process: what exists now (modules, the nodes) out of the
        # collector's sight. Full collections over this process (pytest, rclpy, numpy, pymoo and
        # every node) were measured at 70-120 ms, nine in 20 s, each a stall of the stream threads.
        gc.freeze()
        return node

    def probe(self, name: str = 'probe', namespace: str = '') -> Node:
        return self.add(rclpy.create_node(name, namespace=namespace, context=self.context))

    def call(self, node: Node, srv_type: Any, name: str, request: Any = None, timeout: float = 120.0) -> Any:
        client = node.create_client(srv_type, name)
        assert client.wait_for_service(timeout_sec=10.0), f'service {name} not available'
        future = client.call_async(request if request is not None else srv_type.Request())
        wait_for(future.done, timeout, f'no answer from {name}')
        return future.result()

    def call_async(self, node: Node, srv_type: Any, name: str) -> Any:
        client = node.create_client(srv_type, name)
        assert client.wait_for_service(timeout_sec=10.0), f'service {name} not available'
        return client.call_async(srv_type.Request())

    def close(self) -> None:
        # the spinning thread ends first: a node destroyed while it builds a wait set raises there
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.executor.shutdown(timeout_sec=5.0)  # callbacks still running in its pool finish
        for n in reversed(self.nodes):
            self.executor.remove_node(n)
            n.destroy_node()
        rclpy.shutdown(context=self.context)


def wait_for(cond: Callable[[], Any], timeout: float, what: str) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = cond()
        if v:
            return v
        time.sleep(0.02)
    raise AssertionError(f'timed out after {timeout} s: {what}')


@contextmanager
def outside_client(domain_id: str, name: str = 'outside_client') -> Iterator[tuple[Node, SingleThreadedExecutor]]:
    """An rclpy node in its own context and domain, as a client outside the cell's processes."""
    old = os.environ.get('ROS_DOMAIN_ID')
    os.environ['ROS_DOMAIN_ID'] = domain_id
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(name, context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    try:
        yield node, ex
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)
        if old is None:
            os.environ.pop('ROS_DOMAIN_ID', None)
        else:
            os.environ['ROS_DOMAIN_ID'] = old


def spin_for(ex: SingleThreadedExecutor, seconds: float, cond: Callable[[], Any] | None = None) -> bool:
    """Spin for `seconds`, or until cond() holds (then True); with no cond, True after the time."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.005)
        if cond is not None and cond():
            return True
    return bool(cond()) if cond is not None else True


def interrupt_all(procs: Iterable[subprocess.Popen[Any]], timeout: float = 10.0) -> None:
    """SIGINT (after SIGCONT, for a stopped one) to each process still running; kill if it hangs."""
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGCONT)
            p.send_signal(signal.SIGINT)
    for p in procs:
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()
