"""The CAN bridge in a child process of its own, so that no ROS executor shares its GIL.

Measured during development (2 cores, 500 Hz, simulated drives, CAN log on): with the rclpy
executor, the setpoint subscription and joint_states publishing in the same process as the
cyclic loop, the p99 SYNC period error was 2.3 ms; in a child process (python-can's virtual bus
cannot cross processes, so the drives go with it) it is 0.19-0.41 ms (test_can_processes.py).

The parent (can_bridge_node) sends checked setpoint windows and commands over a pipe; the child
sends back state changes at once and a status snapshot at the joint_states rate. If the parent
dies, the pipe closes and the child stops the drives and closes the bus.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from ..core.drive import SetpointWindow
from ..realtime import freeze_long_lived, realtime_priority
from .bridge import LOOP_PRIORITY, BridgeConfig, BringUpError, CanBridge

FAULT_INJECTIONS = ('set_fault', 'drop_heartbeat', 'delay_tpdo', 'silence_tpdo', 'set_lag')
# The child's other threads (pipe reader, sender, status) run SCHED_FIFO just below the loop.
# They need the GIL only briefly, but one preempted by an ordinary task while it holds the GIL
# would keep the loop thread waiting for as long as the machine is busy (priority inversion:
# SYNC gaps of 10-30 ms were seen so). They sleep most of the time, so they cannot starve it.
HELPER_PRIORITY = LOOP_PRIORITY - 1


@dataclass(frozen=True)
class SimSpec:
    """Simulated drives to start beside the bridge (interface virtual only)."""

    lag_s: float = 0.004
    initial_rad: tuple[float, float] = (0.0, 0.0)


def _child_main(conn: Connection, cfg: BridgeConfig, sim: SimSpec | None, status_period: float) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and tells us to close
    # Short GIL slices: another thread of this process holds the GIL at most this long past a
    # deadline (the loop thread has SCHED_FIFO for the CPU, but the GIL knows no priorities).
    sys.setswitchinterval(0.0002)
    from .sim_drive import SimulatedDrives

    # Nothing that the loop thread calls may block on the pipe (a slow parent would stop the
    # SYNCs): everything goes out through one sender thread. Status snapshots are dropped when
    # the queue is full; state changes and replies are not.
    outbox: queue.Queue[tuple[Any, ...]] = queue.Queue(maxsize=64)

    def send(item: tuple[Any, ...]) -> None:
        if item[0] == 'status':
            try:
                outbox.put_nowait(item)
            except queue.Full:
                pass
        else:
            outbox.put(item)

    def sender() -> None:
        realtime_priority(HELPER_PRIORITY)
        while True:
            item = outbox.get()
            try:
                conn.send(item)
            except (OSError, EOFError, BrokenPipeError):
                return
            if item[0] == 'closed':
                return

    out_thread = threading.Thread(target=sender, name='pipe_sender', daemon=True)
    out_thread.start()

    drives = SimulatedDrives(cfg.channel, cfg.eds, cfg.joints, sim.lag_s, sim.initial_rad, cfg.bitrate) if sim else None
    bridge = CanBridge(cfg, on_state=lambda s, r: send(('state', s.value, r, [a.position for a in bridge.axes])),
                       after_sync=drives.step if drives is not None else None,
                       before_loop=drives.take_over if drives is not None else None)
    running = True

    def report() -> None:
        realtime_priority(HELPER_PRIORITY)
        n_timing = max(1, round(1.0 / status_period))  # full statistics once a second
        k = 0
        next_t = time.monotonic()
        while running:
            send(('status', bridge.snapshot(timing=k % n_timing == 0)))
            k += 1
            next_t += status_period
            time.sleep(max(0.0, next_t - time.monotonic()))

    threading.Thread(target=report, name='status', daemon=True).start()
    realtime_priority(HELPER_PRIORITY)  # this thread reads the pipe
    try:
        bridge.open()
        freeze_long_lived()  # as run_node does
    except BringUpError as exc:
        # BringUpError's text already says which step failed ('bring-up failed: ...' or the step)
        text = str(exc)
        send(('state', 'fault', text if text.startswith('bring-up failed') else f'bring-up failed: {text}', []))
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break  # the parent is gone: stop the drives
            kind = msg[0]
            if kind == 'window':
                bridge.submit(SetpointWindow(*msg[1:]))
            elif kind == 'recover':
                try:
                    send(('reply', True, bridge.recover()))
                except BringUpError as exc:
                    send(('reply', False, str(exc)))
            elif kind == 'sim_fault':
                if drives is None:
                    send(('reply', False, 'no simulated drives'))
                elif msg[2] not in FAULT_INJECTIONS or msg[1] not in drives.drives:
                    send(('reply', False, f'no fault injection {msg[2]} on {msg[1]}'))
                else:
                    getattr(drives[msg[1]], msg[2])(*msg[3:])
                    send(('reply', True, f'{msg[1]}: {msg[2]}{tuple(msg[3:])}'))
            elif kind == 'error_frame' and drives is not None:
                drives.send_error_frame()
            elif kind == 'config':
                bridge.cfg = msg[1]
            elif kind == 'close':
                break
    finally:
        running = False
        bridge.close()
        if drives is not None:
            drives.close()
        send(('closed',))
        out_thread.join(timeout=2.0)


class BridgeProcess:
    """Parent-side handle of the bridge child process."""

    def __init__(self, cfg: BridgeConfig, sim: SimSpec | None = None, status_period: float = 0.01,
                 on_state: Callable[[str, str, list[float]], None] | None = None,
                 on_status: Callable[[dict[str, Any]], None] | None = None):
        ctx = mp.get_context('spawn')  # no fork: the parent runs rclpy threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_child_main, args=(child, cfg, sim, status_period), name='can_cyclic_loop',
                                 daemon=True)
        self._proc.start()
        child.close()
        self._send_lock = threading.Lock()
        # The newest window waits here for the sender thread; the executor never blocks on the pipe.
        self._window_slot: SetpointWindow | None = None
        self._window_ready = threading.Event()
        self._sender = threading.Thread(target=self._send_windows, name='can_bridge_sender', daemon=True)
        self._replies: queue.Queue[tuple[bool, str]] = queue.Queue()
        self._closed = threading.Event()
        self.on_state = on_state
        self.on_status = on_status
        self.status: dict[str, Any] = {}
        self.state = 'init'
        self.reason = ''
        self._reader = threading.Thread(target=self._read, name='can_bridge_reader', daemon=True)
        self._reader.start()
        self._sender.start()

    def _send_windows(self) -> None:
        while not self._closed.is_set():
            if not self._window_ready.wait(0.1):
                continue
            self._window_ready.clear()
            w, self._window_slot = self._window_slot, None
            if w is None:
                continue
            try:
                self._send(('window', w.t, w.pos, w.vel, w.acc))
            except (OSError, BrokenPipeError, ValueError):
                return  # the child is gone; close() reports it

    def _read(self) -> None:
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                break
            kind = msg[0]
            if kind == 'status':
                self.status = {**self.status, **msg[1]}  # timing figures come once a second
                if self.on_status is not None:
                    self.on_status(self.status)
            elif kind == 'state':
                self.state, self.reason = msg[1], msg[2]
                if self.on_state is not None:
                    self.on_state(msg[1], msg[2], msg[3])
            elif kind == 'reply':
                self._replies.put((msg[1], msg[2]))
            elif kind == 'closed':
                break
        self._closed.set()

    def _send(self, item: tuple[Any, ...]) -> None:
        with self._send_lock:
            self._conn.send(item)

    def submit(self, window: SetpointWindow) -> None:
        """Hand the newest window to the sender thread (an older one not yet sent is replaced)."""
        self._window_slot = window
        self._window_ready.set()

    def _request(self, item: tuple[Any, ...], timeout: float) -> tuple[bool, str]:
        while not self._replies.empty():
            self._replies.get_nowait()
        if not self._proc.is_alive():
            return False, f'the CAN loop process has exited (code {self._proc.exitcode})'
        self._send(item)
        try:
            return self._replies.get(timeout=timeout)
        except queue.Empty:
            return False, f'no answer from the CAN loop process within {timeout} s'

    def recover(self, timeout: float = 10.0) -> str:
        ok, text = self._request(('recover',), timeout)
        if not ok:
            raise BringUpError(text)
        return text

    def sim(self, joint: str, method: str, *args: Any, timeout: float = 5.0) -> tuple[bool, str]:
        """Call a SimulatedDrive fault-injection method (set_fault, drop_heartbeat, ...) in the child."""
        return self._request(('sim_fault', joint, method, *args), timeout)

    def send_error_frame(self) -> None:
        self._send(('error_frame',))

    def update_config(self, cfg: BridgeConfig) -> None:
        self._send(('config', cfg))

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    def close(self, timeout: float = 5.0) -> None:
        """Stop motion, disable the drives, NMT stop, close bus and log (in the child), then join."""
        if self._proc.is_alive():
            try:
                self._send(('close',))
            except (OSError, BrokenPipeError):
                pass
            self._closed.wait(timeout)
            self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(1.0)
        self._conn.close()
