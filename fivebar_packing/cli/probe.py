"""CellProbe: an outside rclpy client that records a running cell for benchmarks and soak runs.

It records, in its own process (as a monitoring PC would see the cell):
  * /fivebar/joint_trajectory arrivals (raw, not unpacked) with the writer's source timestamp,
    for the achieved rate and the period error of the motor-rate stream;
  * /fivebar/cycle_event and the cycle/package counters of /fivebar/cycle_state;
  * the CAN bridge's /diagnostics (SYNC counters, setpoint age, each drive's following error).
Also: CPU time and resident memory of a process tree, read from /proc (Linux).
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from ..ros.transport import this_host_only

CLK_TCK = os.sysconf('SC_CLK_TCK') if hasattr(os, 'sysconf') else 100
PAGE = os.sysconf('SC_PAGE_SIZE') if hasattr(os, 'sysconf') else 4096


@dataclass(frozen=True)
class StreamStats:
    """The stream as received over one stretch; errors are |interval - period|."""

    messages: int
    rate_hz: float
    source_p50_ms: float  # from the writer's source timestamps: the publisher's own timing
    source_p99_ms: float
    source_max_ms: float
    receive_p50_ms: float  # from the arrival times here: publisher, DDS and this subscriber
    receive_p99_ms: float
    receive_max_ms: float


@dataclass
class _Record:
    stream: list[tuple[float, int]] = field(default_factory=list)  # (monotonic arrival, source ns)
    events: list[tuple[float, str]] = field(default_factory=list)
    states: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    bus: list[tuple[float, dict[str, str]]] = field(default_factory=list)  # CAN bus status values
    following: list[tuple[float, float]] = field(default_factory=list)  # (t, max |following error| rad)
    bridge: list[tuple[float, dict[str, Any]]] = field(default_factory=list)


class CellProbe:
    """Spins its own context on a thread; `close()` when done."""

    def __init__(self, namespace: str = '/fivebar', watch_stream: bool = True):
        this_host_only()
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('cell_probe', context=self.context)
        self.rec = _Record()
        self._lock = threading.Lock()
        ns = namespace.rstrip('/')
        if watch_stream:
            # rclpy calls a callback of two parameters with the message info too (its annotation
            # names only the one-parameter form)
            on_stream = cast(Callable[[bytes], None], self._on_stream)
            self.node.create_subscription(JointTrajectory, f'{ns}/joint_trajectory', on_stream,
                                          QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE), raw=True)
        self.node.create_subscription(String, f'{ns}/cycle_event', self._on_event, 50)
        self.node.create_subscription(String, f'{ns}/cycle_state', self._on_state, 10)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, 10)
        latched = QoSProfile(depth=1, durability=rclpy.qos.DurabilityPolicy.TRANSIENT_LOCAL)
        self.node.create_subscription(String, f'{ns}/can_bridge/state', self._on_bridge, latched)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, name='cell-probe', daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # the context went down under us
                return

    def _on_stream(self, _raw: bytes, info: dict[str, Any]) -> None:
        self.rec.stream.append((time.monotonic(), int(info['source_timestamp'])))

    def _on_event(self, msg: String) -> None:
        with self._lock:
            self.rec.events.append((time.monotonic(), msg.data))

    def _on_state(self, msg: String) -> None:
        with self._lock:
            self.rec.states.append((time.monotonic(), json.loads(msg.data)))

    def _on_bridge(self, msg: String) -> None:
        with self._lock:
            self.rec.bridge.append((time.monotonic(), json.loads(msg.data)))

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        now = time.monotonic()
        follow = []
        with self._lock:
            for st in msg.status:
                values = {kv.key: kv.value for kv in st.values}
                if st.name.endswith('CAN bus'):
                    level = st.level[0] if isinstance(st.level, bytes) else int(st.level)  # a byte in rclpy
                    self.rec.bus.append((now, dict(values, level=str(level), message=st.message)))
                elif 'following_error_rad' in values:
                    follow.append(abs(float(values['following_error_rad'])))
            if follow:
                self.rec.following.append((now, max(follow)))

    # -- queries ------------------------------------------------------------------------------
    def wait(self, cond: Any, timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                if cond(self.rec):
                    return
            time.sleep(0.05)
        raise TimeoutError(f'{what}: not within {timeout} s')

    def stream_stats(self, t0: float, t1: float, period_s: float) -> StreamStats:
        """The motor-rate stream between monotonic times t0 and t1."""
        arr = np.array([(t, s) for t, s in list(self.rec.stream) if t0 <= t <= t1], dtype=float).reshape(-1, 2)
        if len(arr) < 3:
            raise ValueError(f'only {len(arr)} setpoint messages between the marks: the stream is not running')
        recv = np.abs(np.diff(arr[:, 0]) - period_s) * 1e3
        src = np.abs(np.diff(np.sort(arr[:, 1])) * 1e-9 - period_s) * 1e3
        return StreamStats(messages=len(arr), rate_hz=(len(arr) - 1) / (arr[-1, 0] - arr[0, 0]),
                           source_p50_ms=float(np.percentile(src, 50)), source_p99_ms=float(np.percentile(src, 99)),
                           source_max_ms=float(src.max()), receive_p50_ms=float(np.percentile(recv, 50)),
                           receive_p99_ms=float(np.percentile(recv, 99)), receive_max_ms=float(recv.max()))

    def bus_values(self) -> dict[str, str]:
        with self._lock:
            return dict(self.rec.bus[-1][1]) if self.rec.bus else {}

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self._thread.join(timeout=2.0)


def process_tree(pid: int) -> list[int]:
    """pid and all its descendants (from /proc)."""
    children: dict[int, list[int]] = {}
    for entry in Path('/proc').iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / 'stat').read_text()
            except OSError:
                continue
            ppid = int(stat.rsplit(')', 1)[1].split()[1])
            children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(children.get(p, []))
    return out


def tree_usage(pid: int) -> tuple[float, int]:
    """(CPU seconds used so far, resident bytes) summed over the process tree of pid."""
    cpu, rss = 0.0, 0
    for p in process_tree(pid):
        try:
            fields = Path(f'/proc/{p}/stat').read_text().rsplit(')', 1)[1].split()
            cpu += (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime
            rss += int(Path(f'/proc/{p}/statm').read_text().split()[1]) * PAGE
        except (OSError, IndexError, ValueError):
            continue
    return cpu, rss


def cpu_by_process(pid: int) -> dict[int, tuple[str, float]]:
    """{pid: (name, CPU seconds so far)} over pid's process tree: a node by its module's last
    part (trajectory_node), packing_cell by its name, anything else by its executable. A zombie
    (no command line any more) is left out: its last sample while it ran is the one to keep."""
    out = {}
    for p in process_tree(pid):
        try:
            fields = Path(f'/proc/{p}/stat').read_text().rsplit(')', 1)[1].split()
            cmd = Path(f'/proc/{p}/cmdline').read_bytes().split(b'\0')
        except (OSError, IndexError):
            continue
        if not cmd[0]:
            continue
        module = next((c.decode().rsplit('.', 1)[-1] for c in cmd if c.startswith(b'fivebar_packing.')), None)
        name = 'packing_cell' if b'packing_cell' in b' '.join(cmd[:2]) else module or Path(cmd[0].decode()).name
        out[p] = (name, (int(fields[11]) + int(fields[12])) / CLK_TCK)
    return out
