"""fivebar-monitor: the live status of a running packing cell, over ROS topics only.

For watching a cell where no `ros2` command line is installed. It shows the cycle state and
counters, both crank angles and following errors, the motor rate achieved on the bus, the bus
load, the last fault, and which expected topics are silent. One refreshing block on a terminal
(rich), plain lines otherwise. `packing_cell` shows the same view.

    fivebar-monitor [--namespace /fivebar] [--duration S] [--plain] [--check]

`--check` exits 1 when an expected topic stayed silent (for scripts and tests).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, String
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

from ..ros.names import cell_namespace
from ..ros.transport import this_host_only

LATCHED = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
BEST_EFFORT = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
# Faster than 10 Hz: watched only with watch_stream.
FULL_RATE = ('joint_trajectory', 'joint_states', 'markers')
# (relative topic, type, QoS, silent after s; 0 = latched: once is enough): what a running cell
# publishes. cycle_event comes on arrival at P, M, N only, seconds apart, and not at all while
# holding; its silence is judged over a whole slow cycle.
EXPECTED: tuple[tuple[str, Any, QoSProfile, float], ...] = (
    ('joint_trajectory', JointTrajectory, BEST_EFFORT, 2.0),
    ('joint_states', JointState, BEST_EFFORT, 2.0),
    ('markers', MarkerArray, QoSProfile(depth=1), 2.0),
    ('cycle_state', String, QoSProfile(depth=10), 2.0),
    ('cycle_event', String, QoSProfile(depth=10), 15.0),
    ('suction', Bool, LATCHED, 0.0),
    ('mechanism', String, LATCHED, 0.0),
    ('crank_profile', JointTrajectory, LATCHED, 0.0),
    ('can_bridge/state', String, LATCHED, 0.0),
    ('/diagnostics', DiagnosticArray, QoSProfile(depth=10), 3.0),
)


@dataclass
class TopicSeen:
    silent_after_s: float  # 0: latched
    arrivals: deque[float] = field(default_factory=lambda: deque(maxlen=2000))

    def rate(self, now: float, span: float = 2.0) -> float:
        n = sum(1 for t in self.arrivals if now - t <= span)
        return n / span

    def silent(self, now: float) -> bool:
        if not self.arrivals:
            return True
        return self.silent_after_s > 0 and now - self.arrivals[-1] > self.silent_after_s


class CellMonitor:
    """Subscriptions to every expected topic of one cell and the status they add up to."""

    def __init__(self, node: Node, namespace: str = '/fivebar', watch_stream: bool = True,
                 on_message: Callable[[str, Any], None] | None = None):
        """watch_stream=False subscribes to nothing faster than 10 Hz (packing_cell does, to keep
        its own CPU use low): not the 500 Hz setpoint stream, whose rate then comes from the CAN
        bridge's diagnostics, nor joint_states or the markers; the angles come from the drives'
        diagnostics (1 Hz). on_message(relative topic, message) is called after each message is
        taken (fivebar-web draws from the mechanism and crank_profile; the stream and the markers
        come raw)."""
        self.on_message = on_message
        self.node = node
        self.watch_stream = watch_stream
        self.namespace = '/' + namespace.strip('/')
        self.seen: dict[str, TopicSeen] = {}
        self.cycle_state: dict[str, Any] = {}
        self.bridge_state: dict[str, Any] = {}
        self.mechanism: dict[str, Any] = {}
        self.last_event = ''
        self.joints: JointState | None = None
        self.drives: dict[str, dict[str, str]] = {}
        self.bus: dict[str, str] = {}
        self.bus_level = DiagnosticStatus.STALE
        self.last_fault = ''
        self.last_fault_time: float | None = None  # wall time (s) the last fault was first seen
        self.places = 0  # place events received
        self._placed_base = 0  # packages_placed of cycle_state before the node's counters restarted
        self._placed_last = 0
        self._syncs: deque[tuple[float, int]] = deque(maxlen=10)
        self._lock = threading.Lock()
        for rel, msg_type, qos, silent_after in EXPECTED:
            topic = rel if rel.startswith('/') else f'{self.namespace}/{rel}'
            if rel in FULL_RATE and not watch_stream:
                if rel == 'joint_trajectory':  # its arrivals then come from the diagnostics
                    self.seen[topic] = TopicSeen(silent_after)
                continue
            self.seen[topic] = TopicSeen(silent_after)
            # the motor-rate stream and the markers are only counted: no need to unpack them
            raw = rel in ('joint_trajectory', 'markers')
            node.create_subscription(msg_type, topic, self._handler(topic, rel), qos, raw=raw)

    def _handler(self, topic: str, rel: str) -> Any:
        def cb(msg: Any) -> None:
            with self._lock:
                self.seen[topic].arrivals.append(time.monotonic())
                self._take(rel, msg)
            if self.on_message is not None:
                self.on_message(rel, msg)
        return cb

    def _fault(self, reason: str) -> None:
        if reason and reason != self.last_fault:
            self.last_fault_time = time.time()
        self.last_fault = reason

    def _take(self, rel: str, msg: Any) -> None:
        if rel == 'cycle_state':
            self.cycle_state = json.loads(msg.data)
            placed = int(self.cycle_state.get('packages_placed', 0))
            if placed < self._placed_last:  # trajectory_node restarted: its counters begin at 0
                self._placed_base += self._placed_last
            self._placed_last = placed
        elif rel == 'cycle_event':
            self.last_event = msg.data
            self.places += msg.data.startswith('place')
        elif rel == 'can_bridge/state':
            self.bridge_state = json.loads(msg.data)
            if self.bridge_state.get('state') == 'fault':
                self._fault(self.bridge_state.get('reason', ''))
        elif rel == 'mechanism':
            self.mechanism = json.loads(msg.data)
        elif rel == 'joint_states':
            self.joints = msg
        elif rel == '/diagnostics':
            self._take_diagnostics(msg)

    def _take_diagnostics(self, msg: DiagnosticArray) -> None:
        prefix = f'{self.namespace}/can_bridge_node: '
        for st in msg.status:
            if not st.name.startswith(prefix):
                continue  # another cell's
            values = {kv.key: kv.value for kv in st.values}
            part = st.name[len(prefix):]
            if part == 'CAN bus':
                self.bus, self.bus_level = values, st.level
                if st.level == DiagnosticStatus.ERROR:
                    self._fault(st.message)
                if values.get('syncs', '').isdigit():
                    self._syncs.append((time.monotonic(), int(values['syncs'])))
                if not self.watch_stream and float(values.get('stream_rate_hz', '0') or 0) > 0:
                    self.seen[f'{self.namespace}/joint_trajectory'].arrivals.append(time.monotonic())
            elif part.endswith(' drive'):
                self.drives[part[:-len(' drive')]] = values

    def heard(self, rel: str) -> bool:
        """Whether a message of this topic (relative name, one of EXPECTED) has come."""
        topic = rel if rel.startswith('/') else f'{self.namespace}/{rel}'
        with self._lock:
            return bool(self.seen[topic].arrivals)

    def snapshot(self) -> dict[str, Any]:
        """The status as plain values (what the views render)."""
        now = time.monotonic()
        with self._lock:
            rate = 0.0
            if len(self._syncs) >= 2 and self._syncs[-1][0] > self._syncs[0][0]:
                (t0, s0), (t1, s1) = self._syncs[0], self._syncs[-1]
                rate = (s1 - s0) / (t1 - t0)
            cs = dict(self.cycle_state)
            return {
                'state': cs.get('state', '?'), 'cycles': cs.get('cycles', 0),
                'packages_placed': cs.get('packages_placed', 0),
                # since this monitor started, across restarts of trajectory_node: its counter
                # (the events may miss a place made before this subscription matched) or the
                # place events seen (the counter lags them by up to a cycle_state period)
                'placed_run': max(self._placed_base + self._placed_last, self.places),
                'crate': f"{cs.get('crate_fill', 0)}/{cs.get('crate_capacity', '?')}",
                'crate_fill': cs.get('crate_fill', 0), 'crate_capacity': cs.get('crate_capacity'),
                'last_event': self.last_event, 'bridge': self.bridge_state.get('state', '?'),
                'angles': self._angles(),
                'following_errors': {k: v.get('following_error_rad', '?') for k, v in self.drives.items()},
                'motor_rate_hz': rate,
                'stream_rate_hz': (self.seen[f'{self.namespace}/joint_trajectory'].rate(now) if self.watch_stream
                                   else float(self.bus.get('stream_rate_hz', '0') or 0)),
                'bus_load': self.bus.get('bus_load', '?'), 'last_fault': self.last_fault or 'none',
                'last_fault_time': self.last_fault_time,
                'silent': [t for t, s in self.seen.items() if s.silent(now)],
                'cycle_s': self.mechanism.get('cycle_s'),
            }


    def _angles(self) -> dict[str, float]:
        if self.joints is not None:
            return dict(zip(self.joints.name, self.joints.position, strict=False))
        try:
            return {k: float(v['position_rad']) for k, v in self.drives.items() if 'position_rad' in v}
        except ValueError:
            return {}


def render_plain(s: dict[str, Any]) -> str:
    angles = ' '.join(f'{k}={v:+.3f}' for k, v in s['angles'].items()) or '-'
    ferr = ' '.join(f'{k}={v}' for k, v in s['following_errors'].items()) or '-'
    return (f"state {s['state']} | cycles {s['cycles']} | packages {s['packages_placed']} | crate {s['crate']} | "
            f"bridge {s['bridge']} | rad {angles} | following error {ferr} | motor {s['motor_rate_hz']:.0f} Hz "
            f"(stream {s['stream_rate_hz']:.0f} Hz) | bus load {s['bus_load']} | last fault {s['last_fault']} | "
            f"silent {', '.join(s['silent']) or 'none'}")


def render_rich(s: dict[str, Any], title: str = 'fivebar packing cell') -> Any:
    from rich.table import Table

    t = Table(title=title, show_header=False, expand=False)
    t.add_column(style='bold')
    t.add_column()
    t.add_row('cycle state', f"{s['state']} (last event {s['last_event'] or '-'})")
    t.add_row('cycles / packages / crate', f"{s['cycles']} / {s['packages_placed']} / {s['crate']}")
    t.add_row('CAN bridge', s['bridge'])
    for name, q in s['angles'].items():
        t.add_row(f'{name}', f"{q:+.4f} rad, following error {s['following_errors'].get(name, '?')} rad")
    t.add_row('motor rate', f"{s['motor_rate_hz']:.1f} Hz on the bus, stream {s['stream_rate_hz']:.1f} Hz")
    t.add_row('bus load', str(s['bus_load']))
    t.add_row('last fault', s['last_fault'])
    t.add_row('silent topics', ', '.join(s['silent']) or 'none')
    return t


class StatusView:
    """A refreshing block on a terminal, plain lines (one a second) otherwise."""

    def __init__(self, plain: bool | None = None, title: str = 'fivebar packing cell'):
        self.plain = (not sys.stdout.isatty()) if plain is None else plain
        self.title = title
        self._live: Any = None
        self._last_line = 0.0
        self._last_update = 0.0

    def __enter__(self) -> StatusView:
        if not self.plain:
            from rich.live import Live

            self._live = Live(refresh_per_second=4, transient=False)
            self._live.__enter__()
        return self

    def show(self, s: dict[str, Any]) -> None:
        if self._live is not None:
            if time.monotonic() - self._last_update >= 0.25:
                self._last_update = time.monotonic()
                self._live.update(render_rich(s, self.title))
        elif time.monotonic() - self._last_line >= 1.0:
            self._last_line = time.monotonic()
            print(render_plain(s), flush=True)

    def __exit__(self, *exc: Any) -> None:
        if self._live is not None:
            self._live.__exit__(*exc)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog='fivebar-monitor', description=__doc__.split('\n\n')[0])
    ap.add_argument('--namespace', default='/fivebar', help='the cell to watch (default /fivebar)')
    ap.add_argument('--duration', type=float, default=0.0, help='stop after this many seconds (0: until Ctrl-C)')
    ap.add_argument('--plain', action='store_true', help='plain lines even on a terminal')
    ap.add_argument('--check', action='store_true', help='exit 1 if an expected topic is silent at the end')
    args = ap.parse_args(argv)
    if args.duration < 0:
        ap.error('--duration must be >= 0')
    try:
        args.namespace = cell_namespace(args.namespace)
    except ValueError as exc:
        ap.error(str(exc))
    this_host_only()
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('fivebar_monitor', context=ctx)
    monitor = CellMonitor(node, args.namespace)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    end = time.monotonic() + args.duration if args.duration else None
    silent: list[str] = []
    try:
        with StatusView(plain=True if args.plain else None, title=f'fivebar cell {args.namespace}') as view:
            while end is None or time.monotonic() < end:
                ex.spin_once(timeout_sec=0.05)
                snap = monitor.snapshot()
                view.show(snap)
                silent = snap['silent']
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    if args.check and silent:
        print(f'fivebar-monitor: silent topics: {", ".join(silent)}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
