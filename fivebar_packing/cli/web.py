"""fivebar-web: the operator page of a running packing cell, served by a process of its own.

    fivebar-web [--http HOST:PORT] [--namespace /fivebar] [--rate-hz 15]

It follows the cell's topics (those of packing_cell's view, and while a page is open the setpoint
stream's decimated copy and joint_states for the plots, taken 20 times a second) and passes the
page's four buttons to the cell's services (trajectory/start, stop, resume; can_bridge/recover). Bound to loopback
(127.0.0.1:8080, or the next free port of 20, by default) commands need no token; anywhere else
they need the token of FIVEBAR_WEB_TOKEN or FIVEBAR_WEB_TOKEN_FILE, and without one the page is
read-only (docs/operator-page.md). `packing_cell` starts it (its --http option).

Two threads: rclpy's executor, whose callbacks only store what they take, and asyncio's loop
serving HTTP. A command is handed to the ROS thread through a guard condition and answered
through the loop's call_soon_threadsafe: neither side ever waits on the other.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import queue
import signal
import struct
import sys
import threading
import time
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from ..ros.cdr import cdr_first_point, cdr_joint_positions, peek_stamp
from ..ros.messages import MessageError, msg_to_profile
from ..ros.names import cell_namespace
from ..ros.spin import PolledTakers, spin_once
from ..ros.transport import this_host_only
from ..web.access import Access, TokenError, load_token, parse_http
from ..web.server import COMMANDS, Answer, PageServer, serve
from ..web.view import CellView
from .monitor import CellMonitor

DEFAULT_HOST, DEFAULT_PORT, PORT_TRIES = '127.0.0.1', 8080, 20
SERVICE_TIMEOUT_S = 10.0  # a service that has not answered by then gets a 504
WATCH_LINGER_S = 5.0  # the plots' topics are followed this long after the last page update
# Keep-last 5, best effort, as the bridge takes the stream: the newest is all a view needs, and a
# best-effort reader never makes a publisher resend. joint_states as fivebar-monitor reads them.
# The plots' topics are taken in bursts, every message queued since the last take (CellView
# samples them by their stamps, 50 a second): 20 takes a second cost a quarter of the wakes that
# 50 newest-only takes with a conversion each did, for the same plots.
FAST_TAKE_HZ = 20.0
# joint_states (125 Hz) as the bridge publishes it, deep enough for a take's burst and a late one
FEEDBACK_QOS = QoSProfile(depth=16, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT)
# the decimated stream (100 Hz), best effort (a view never asks for a resend) and deep enough for
# the two or three messages that come between two takes
STREAM_QOS = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT)


class RosSide:
    """The page's ROS node: the cell's topics into a CellView and a CellMonitor, and the commands."""

    def __init__(self, namespace: str, view: CellView):
        self.ns = '/' + namespace.strip('/')
        self.view = view
        this_host_only()
        self.ctx = Context()
        rclpy.init(args=['fivebar_web'], context=self.ctx, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('fivebar_web', context=self.ctx)
        self.monitor = CellMonitor(self.node, self.ns, watch_stream=False, on_message=self._on_message)
        self._fast: PolledTakers | None = None  # the stream and joint_states: only while a page watches
        self.watched_until = 0.0  # monotonic s; set by the server's thread (one float: atomic)
        self.clients = {name: self.node.create_client(Trigger, f'{self.ns}/{srv}') for name, srv in COMMANDS.items()}
        self._requests: queue.SimpleQueue[tuple[str, asyncio.AbstractEventLoop, asyncio.Future[Answer]]] = \
            queue.SimpleQueue()
        self._pending: list[tuple[str, Any, float, asyncio.AbstractEventLoop, asyncio.Future[Answer]]] = []
        self._wake = self.node.create_guard_condition(self._take_requests)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self._names: tuple[str, ...] = ()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, name='fivebar_web ros', daemon=True)

    # -- topics (executor callbacks: store and return) ---------------------------------------
    def _on_message(self, rel: str, msg: Any) -> None:
        try:
            if rel == 'mechanism':
                self.view.take_mechanism(json.loads(msg.data))
            elif rel == 'crank_profile':
                self.view.take_profile(msg_to_profile(msg).pos)
        except (ValueError, MessageError) as exc:
            self.node.get_logger().warning(f'{rel}: unusable for the page: {exc}')

    def _on_stream(self, raw: bytes, info: Any = None) -> None:
        t = peek_stamp(raw)
        if t is None or not self.view.wants_setpoint(t):
            return  # most messages: skipped unread
        try:
            names, first = cdr_first_point(raw)  # points[0] only: the plots draw the setpoint now
            pos = [first[names.index(n)] for n in self._names] if self._names and tuple(names) != self._names \
                else list(first)
            self.view.take_setpoint(t, float(pos[0]), float(pos[1]))
        except (struct.error, ValueError, IndexError, TypeError, UnicodeDecodeError) as exc:
            self.node.get_logger().warning(f'joint_trajectory: unreadable for the page: {exc!r}', once=True)

    def _on_joints(self, raw: bytes, info: Any = None) -> None:
        try:
            t, names, pos = cdr_joint_positions(raw)
        except (struct.error, ValueError, UnicodeDecodeError) as exc:
            self.node.get_logger().warning(f'joint_states: unreadable for the page: {exc!r}', once=True)
            return
        if len(pos) < 2:
            return
        self._names = tuple(names[:2])
        self.view.take_feedback(t, float(pos[0]), float(pos[1]))

    # -- commands ---------------------------------------------------------------------------
    async def command(self, name: str) -> Answer:
        """Called on the asyncio loop: the request goes to the ROS thread, the answer comes back."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Answer] = loop.create_future()
        self._requests.put((name, loop, fut))
        self._wake.trigger()
        return await fut

    def _take_requests(self) -> None:
        while True:
            try:
                name, loop, fut = self._requests.get_nowait()
            except queue.Empty:
                return
            client = self.clients[name]
            if not client.service_is_ready():
                _answer(loop, fut, Answer(503, False, f'{client.srv_name} is not available (is the cell running?)'))
                continue
            self._pending.append((name, client.call_async(Trigger.Request()), time.monotonic() + SERVICE_TIMEOUT_S,
                                  loop, fut))

    def _check_pending(self) -> None:
        still = []
        for name, rfut, deadline, loop, fut in self._pending:
            if rfut.done():
                res = rfut.result()
                _answer(loop, fut, Answer(200, bool(res.success), str(res.message)) if res is not None
                        else Answer(502, False, 'the service call failed'))
            elif time.monotonic() > deadline:
                self.clients[name].remove_pending_request(rfut)
                _answer(loop, fut, Answer(504, False, f'no answer from {self.clients[name].srv_name} in '
                                                      f'{SERVICE_TIMEOUT_S:.0f} s'))
            else:
                still.append((name, rfut, deadline, loop, fut))
        self._pending = still

    def watched(self) -> None:
        """A page is open (called by the server, any thread): keep the plots' topics a while."""
        self.watched_until = time.monotonic() + WATCH_LINGER_S

    def _follow_fast_topics(self) -> None:
        """Subscribe to the decimated stream and joint_states while a page watches, not otherwise:
        with no page open the process takes nothing faster than 10 Hz (as packing_cell)."""
        want = time.monotonic() < self.watched_until
        if want and not self._fast:
            # the stream's decimated copy (100 Hz; the 500 Hz stream itself would cost this process
            # a DDS receive each period) and joint_states (125 Hz), every message of both, raw and
            # read by the project's CDR reader, by one thread in bursts (the plots pair each
            # setpoint with feedback by their stamps), not by the executor: no callback a message
            self._fast = PolledTakers(self.node, FAST_TAKE_HZ, thread='fivebar_web takes')
            self._fast.add(JointTrajectory, f'{self.ns}/joint_trajectory/decimated', self._on_stream,
                           qos=STREAM_QOS, newest_only=False)
            self._fast.add(JointState, f'{self.ns}/joint_states', self._on_joints, qos=FEEDBACK_QOS,
                           newest_only=False)
        elif not want and self._fast:
            self._fast.destroy()
            self._fast = None

    def _spin(self) -> None:
        while not self._stop.is_set() and rclpy.ok(context=self.ctx):
            # commands wake it (guard condition), answers and messages too: the timeout only paces
            # the answer deadlines and the fast topics' follow-up (each idle wake rebuilds the wait set)
            spin_once(self.ex, self.node, timeout_sec=0.25)
            if self._pending:
                self._check_pending()
            self._follow_fast_topics()

    def start(self) -> None:
        self.thread.start()

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=2.0)
        if self._fast is not None and self.thread.is_alive():
            self._fast.stop()  # its thread ends; the ROS thread, still there, owns the subscriptions
        elif self._fast is not None:
            self._fast.destroy()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def _answer(loop: asyncio.AbstractEventLoop, fut: asyncio.Future[Answer], answer: Answer) -> None:
    def put() -> None:
        if not fut.done():
            fut.set_result(answer)
    with contextlib.suppress(RuntimeError):  # the loop has closed: nobody is waiting any more
        loop.call_soon_threadsafe(put)


async def _run(args: argparse.Namespace, host: str, port: int, tries: int, access: Access) -> int:
    view = CellView()
    ros = RosSide(args.namespace, view)
    ros.start()
    page = PageServer(view, ros.monitor.snapshot, ros.command, access, rate_hz=args.rate_hz, namespace=ros.ns,
                      on_watch=ros.watched)
    try:
        runner, url = await serve(page.app(), host, port, tries)
    except OSError as exc:
        print(f'fivebar-web: {exc}', file=sys.stderr, flush=True)
        ros.close()
        return 1
    print(f'fivebar-web: serving {url} for the cell {ros.ns}; {access.describe()}', flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        await stop.wait()
    finally:
        await runner.cleanup()
        ros.close()
    print(f'fivebar-web: stopped ({page.commands_served} commands served)', flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog='fivebar-web', description=__doc__.split('\n\n')[0])
    ap.add_argument('--http', default=None, metavar='HOST:PORT',
                    help=f'where to serve (default {DEFAULT_HOST}:{DEFAULT_PORT} or the next free port of '
                         f'{PORT_TRIES}; PORT 0: any free port). Off loopback commands need the token')
    ap.add_argument('--namespace', default='/fivebar', help='the cell (default /fivebar)')
    ap.add_argument('--rate-hz', type=float, default=15.0, help='page updates per second, 10..20 (default 15)')
    args = ap.parse_args(argv)
    if not 10.0 <= args.rate_hz <= 20.0:
        ap.error(f'--rate-hz {args.rate_hz}: must be 10..20')
    try:
        args.namespace = cell_namespace(args.namespace)
        host, port = parse_http(args.http) if args.http else (DEFAULT_HOST, DEFAULT_PORT)
        token = load_token()
    except (ValueError, TokenError) as exc:
        ap.error(str(exc))
    tries = 1 if args.http else PORT_TRIES
    return asyncio.run(_run(args, host, port, tries, Access(host, token)))


if __name__ == '__main__':
    os.environ.setdefault('PYTHONUNBUFFERED', '1')
    sys.exit(main())
