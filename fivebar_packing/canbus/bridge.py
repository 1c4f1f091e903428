"""The CAN bridge: CiA 301/402 bring-up of both crank drives and the cyclic CSP loop (no ROS).

Bring-up (`CanBridge.open`): NMT reset of each drive, wait for its boot-up (pre-operational), SDO
configuration (0x6060 = 8 CSP, 0x60C2 interpolation period = the motor period, 0x1006 cycle
period, 0x1019 SYNC counter overflow, 0x6065/0x6066 following-error window, 0x605A quick stop
option 6, 0x6085 quick stop deceleration, 0x1017 heartbeat producer time) and the PDO mapping
(RPDO1: controlword 0x6040 + target position 0x607A; TPDO1: statusword 0x6041 + position actual
0x6064; TPDO2: velocity actual 0x606C; all synchronous), then NMT start. The cyclic loop then
starts and the CiA 402 state machine is walked to Operation Enabled through the RPDO controlword,
each step with a timeout and an error naming it. No SDO runs inside the loop.

The loop runs on its own thread with a monotonic deadline clock. Each period it checks the fault
conditions, samples the newest setpoint window at the bus time, sends one RPDO per drive, then
SYNC with a counter (canopen's own SYNC producer carries none).

Gaps of the canopen library handled here: SYNC counter (above), heartbeat-consumer timeout (we
time the heartbeats ourselves), and error frames (canopen's listener drops them; ours counts
them and faults).

Faults stop BOTH axes, because the linkage couples them: quick stop on both while moving, or
hold at the last target when at rest. Nothing moves again until `recover()`.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np

from ..core.cia402 import ENABLE_PATH, MODE_CSP, SW_FAULT, Command, DriveState, decode_state
from ..core.drive import (
    JointCalibration,
    JointLimits,
    SetpointError,
    SetpointWindow,
    check_continuity,
    frame_bits,
    interpolation_period,
)
from ..realtime import realtime_priority
from .polled import poll, take_over_notifier

SYNC_COB = 0x80
SYNC_OVERFLOW = 240  # 0x1019: the SYNC counter runs 1..240
LOOP_PRIORITY = 20  # SCHED_FIFO priority of the CAN loop thread
MOVING_RAD_S = 0.05  # above this a fault quick-stops rather than holds
RPDO1 = struct.Struct('<Hi')  # controlword, target position
TPDO1 = struct.Struct('<Hi')  # statusword, position actual
TPDO2 = struct.Struct('<i')  # velocity actual


class BridgeState(StrEnum):
    INIT = 'init'  # not brought up (or bring-up failed: see the fault reason)
    READY = 'ready'  # drives enabled, holding; waits for a stream that starts at the actual position
    FOLLOWING = 'following'
    FAULT = 'fault'
    CLOSED = 'closed'


class BringUpError(RuntimeError):
    """Bring-up or recovery failed; the message names the drive and the step."""


@dataclass(frozen=True)
class BridgeConfig:
    joints: tuple[JointCalibration, JointCalibration]
    eds: Path
    limits: JointLimits = field(default_factory=JointLimits)
    interface: str = 'virtual'
    channel: str = 'fivebar'
    bitrate: int = 1_000_000
    motor_rate_hz: int = 500
    watchdog_s: float = 0.1
    following_error_limit: float = 0.2  # rad
    heartbeat_period_s: float = 0.1
    heartbeat_timeout_s: float = 0.35
    feedback_timeout_s: float = 0.05  # no TPDO for this long: fault
    quick_stop_deceleration: float = 80.0  # rad/s^2
    rearm_tolerance: float = 0.02  # rad
    starve_grace_s: float = 0.04  # past the look-ahead, carry on at the last velocity this long
    sdo_timeout_s: float = 0.5
    state_timeout_s: float = 0.5
    bootup_timeout_s: float = 2.0
    can_log_file: str = ''

    def __post_init__(self) -> None:
        problems = []
        if len({j.node_id for j in self.joints}) != len(self.joints):
            problems.append('the two drives need different node ids')
        if self.heartbeat_timeout_s <= self.heartbeat_period_s:
            problems.append(f'heartbeat_timeout_s ({self.heartbeat_timeout_s}) must exceed heartbeat_period_s '
                            f'({self.heartbeat_period_s})')
        if self.watchdog_s < 2.0 / self.motor_rate_hz:
            problems.append(f'watchdog_s ({self.watchdog_s}) must cover at least two motor periods')
        if not 0.0 <= self.starve_grace_s < self.watchdog_s:
            problems.append(f'starve_grace_s ({self.starve_grace_s}) must lie in 0..watchdog_s ({self.watchdog_s})')
        if self.feedback_timeout_s < 2.0 / self.motor_rate_hz:
            problems.append(f'feedback_timeout_s ({self.feedback_timeout_s}) must cover at least two motor periods')
        try:
            interpolation_period(1.0 / self.motor_rate_hz)
        except ValueError as exc:
            problems.append(f'motor_rate_hz {self.motor_rate_hz}: {exc}')
        if problems:
            raise ValueError('; '.join(problems))

    @property
    def period(self) -> float:
        return 1.0 / self.motor_rate_hz

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)


@dataclass
class Axis:
    """What the bridge knows of one drive; feedback fields are written by the notifier thread."""

    cal: JointCalibration
    statusword: int = 0
    position_counts: int = 0
    velocity_counts: int = 0
    position: float = 0.0  # rad, unwrapped
    velocity: float = 0.0  # rad/s
    feedback_t: float | None = None  # monotonic time of the last TPDO1
    tpdos: int = 0
    sync_at_feedback: int = 0  # SYNCs sent when the last TPDO1 came
    feedback_stamp: float = 0.0  # wall time (s) of the SYNC the last TPDO1 answered
    heartbeat_t: float | None = None
    nmt_state: int | None = None
    last_emcy: str = ''
    controlword: int = Command.DISABLE_VOLTAGE
    target: float = 0.0  # rad, last target sent
    booted: threading.Event = field(default_factory=threading.Event)

    @property
    def state(self) -> DriveState:
        return decode_state(self.statusword)

    @property
    def following_error(self) -> float:
        return self.target - self.position


@dataclass
class BusStats:
    frames: int = 0
    bits: int = 0
    error_frames: int = 0
    syncs: int = 0
    late_syncs: int = 0
    missed_syncs: int = 0
    starved_periods: int = 0  # periods run on past the look-ahead (starve_grace_s)
    period_errors: deque[float] = field(default_factory=lambda: deque(maxlen=5000))
    # Per RPDO while following: SYNC time minus the stamp of the newest setpoint window (s), how
    # old the setpoint information on the bus is.
    setpoint_ages: deque[float] = field(default_factory=lambda: deque(maxlen=5000))
    window_t: float = field(default_factory=time.monotonic)
    window_bits: int = 0
    load: float = 0.0


class _BusListener(can.Listener):
    """Counts every frame for the bus load and turns error frames and bus errors into faults."""

    def __init__(self, bridge: CanBridge):
        self.bridge = bridge

    def on_message_received(self, msg: can.Message) -> None:
        b = self.bridge
        b.stats.frames += 1
        b.stats.bits += frame_bits(min(len(msg.data), 8))
        if msg.is_error_frame:
            b.stats.error_frames += 1
            b.fault(f'error frame on the bus (id 0x{msg.arbitration_id:X})')

    def on_error(self, exc: Exception) -> None:
        self.bridge.fault(f'CAN bus error: {exc}')


class _FrameLog(can.Listener):
    """python-can's own logger (.log, .asc, .blf by extension) shared by the notifier thread
    (received frames) and the senders (sent frames), so one lock keeps the writer whole."""

    def __init__(self, path: str):
        self._writer = can.Logger(path)
        self._lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            self._writer.on_message_received(msg)

    def stop(self) -> None:
        with self._lock:
            self._writer.stop()


class _Network(canopen.Network):
    """canopen's Network, counting every frame it sends and logging it with its send time.

    Logging our own frames here rather than having the bus echo them back (receive_own_messages)
    halves the notifier's traffic in the process that runs the cyclic loop.
    """

    def __init__(self, bus: can.BusABC | None, stats: BusStats, channel: str):
        super().__init__(bus)
        self.stats = stats
        self.channel = channel  # for the log lines, as the bus names received frames
        self.frame_log: _FrameLog | None = None

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        if not self.bus:
            raise RuntimeError('not connected to the CAN bus')
        msg = can.Message(is_extended_id=can_id > 0x7FF, arbitration_id=can_id, data=data, is_remote_frame=remote,
                          channel=self.channel, is_rx=False)
        with self.send_lock:
            msg.timestamp = time.time()
            self.bus.send(msg)
        self.stats.frames += 1
        self.stats.bits += frame_bits(len(msg.data))
        if self.frame_log is not None:
            self.frame_log.on_message_received(msg)
        self.check()


class CanBridge:
    """Drives two CiA 402 drives in CSP from setpoint windows."""

    def __init__(self, cfg: BridgeConfig, bus: can.BusABC | None = None,
                 on_state: Callable[[BridgeState, str], None] | None = None,
                 after_sync: Callable[[], None] | None = None, before_loop: Callable[[], None] | None = None):
        """after_sync: called on the loop thread right after each SYNC (the simulated drives'
        step, so that they answer every SYNC before the next one); before_loop: called once
        before the loop starts (the simulated drives leave their notifier thread there)."""
        self.cfg = cfg
        self.after_sync = after_sync
        self.before_loop = before_loop
        self.state = BridgeState.INIT
        self.reason = ''
        self.on_state = on_state
        self.axes = [Axis(cal=j) for j in cfg.joints]
        self.stats = BusStats()
        self.refused = 0
        self.last_refusal = ''
        self.waiting = ''  # why READY still holds
        self._bus = bus
        self._network: canopen.Network | None = None
        self._nodes: list[canopen.RemoteNode] = []
        self._log: _FrameLog | None = None
        self._lock = threading.RLock()
        self._feedback_cv = threading.Condition()
        self._inbox: SetpointWindow | None = None
        self._window: SetpointWindow | None = None
        self._fresh_t = 0.0
        self._quick_stop = False
        self._enabling = False
        self._running = False
        self._thread: threading.Thread | None = None
        self._counter = 0
        self._wall_offset = time.time() - time.monotonic()
        self._pending_fault: str | None = None
        self._polled: list[can.Listener] = []
        self._commanded_velocity = np.zeros(2)  # rad/s, of the last sampled setpoint
        self._sync_wall = time.time()  # when the last SYNC went out
        self.realtime = False  # whether the loop thread got SCHED_FIFO

    # -- bring-up -----------------------------------------------------------------------------
    def open(self) -> None:
        """Connect, configure both drives over SDO, start NMT, start the loop, enable the drives.

        Raises BringUpError naming the drive and the step; the bus is closed again then.
        """
        try:
            self._connect()
            for axis, node in zip(self.axes, self._nodes, strict=True):
                self._configure(axis, node)
            for node in self._nodes:
                node.nmt.state = 'OPERATIONAL'
            self._start_loop()
            self._wait_for_feedback()
            self._enable_all()
            with self._lock:
                if self.state == BridgeState.INIT:
                    self._set_state(BridgeState.READY, 'drives enabled, holding')
        except BringUpError:
            self.close()
            raise
        except (can.CanError, canopen.SdoCommunicationError, canopen.SdoAbortedError, OSError) as exc:
            self.close()
            raise BringUpError(f'bring-up failed: {exc}') from exc

    def _connect(self) -> None:
        cfg = self.cfg
        self._network = net = _Network(self._bus, self.stats, cfg.channel)
        if self._bus is None:
            self._bus = can.Bus(interface=cfg.interface, channel=cfg.channel, bitrate=cfg.bitrate)
            net.bus = self._bus
        net.connect()
        assert net.notifier is not None
        net.notifier.add_listener(_BusListener(self))
        if cfg.can_log_file:
            Path(cfg.can_log_file).parent.mkdir(parents=True, exist_ok=True)
            self._log = net.frame_log = _FrameLog(cfg.can_log_file)
            net.notifier.add_listener(self._log)
        for axis in self.axes:
            node = net.add_node(axis.cal.node_id, str(cfg.eds))
            node.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout_s
            node.sdo.MAX_RETRIES = 1  # one try: the step's error should come after sdo_timeout_s
            node.nmt.add_heartbeat_callback(self._heartbeat_callback(axis))
            node.emcy.add_callback(self._emcy_callback(axis))
            net.subscribe(0x180 + axis.cal.node_id, self._tpdo1_callback(axis))
            net.subscribe(0x280 + axis.cal.node_id, self._tpdo2_callback(axis))
            self._nodes.append(node)

    def _step(self, axis: Axis, step: str, fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except canopen.SdoAbortedError as exc:
            raise BringUpError(f'{axis.cal.name} (node {axis.cal.node_id}): {step}: SDO abort {exc}') from exc
        except (canopen.SdoCommunicationError, canopen.nmt.NmtError) as exc:
            raise BringUpError(f'{axis.cal.name} (node {axis.cal.node_id}): {step}: {exc}') from exc

    def _configure(self, axis: Axis, node: canopen.RemoteNode) -> None:
        cfg, cal = self.cfg, axis.cal

        # canopen's wait_for_bootup() arms itself only after the command went out and can miss a
        # boot-up that comes back at once (as the in-process simulated drive's does).
        axis.booted.clear()
        self._step(axis, 'NMT reset', lambda: setattr(node.nmt, 'state', 'RESET'))
        if not axis.booted.wait(cfg.bootup_timeout_s):
            raise BringUpError(f'{cal.name} (node {cal.node_id}): NMT reset: no boot-up message within '
                               f'{cfg.bootup_timeout_s} s')
        value, index = interpolation_period(cfg.period)
        writes = [
            ('modes of operation 0x6060 = 8 (CSP)', 0x6060, 0, MODE_CSP),
            ('interpolation time period 0x60C2:01', 0x60C2, 1, value),
            ('interpolation time index 0x60C2:02', 0x60C2, 2, index),
            ('communication cycle period 0x1006', 0x1006, 0, round(cfg.period * 1e6)),
            ('SYNC counter overflow 0x1019', 0x1019, 0, SYNC_OVERFLOW),
            ('following error window 0x6065', 0x6065, 0,
             round(abs(cal.counts_per_rad) * cfg.following_error_limit)),
            ('following error time out 0x6066', 0x6066, 0, round(2 * cfg.period * 1e3)),
            ('quick stop option code 0x605A = 6', 0x605A, 0, 6),
            ('quick stop deceleration 0x6085', 0x6085, 0, round(abs(cal.counts_per_rad) * cfg.quick_stop_deceleration)),
            ('heartbeat producer time 0x1017', 0x1017, 0, round(cfg.heartbeat_period_s * 1e3)),
        ]
        for step, idx, sub, v in writes:
            def download(idx: int = idx, sub: int = sub, v: int = v) -> None:
                obj = node.object_dictionary[idx]
                var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]
                node.sdo.download(idx, sub, var.encode_raw(v))
            self._step(axis, step, download)

        def map_pdos() -> None:
            rp, tp1, tp2 = node.rpdo[1], node.tpdo[1], node.tpdo[2]
            rp.clear()
            rp.add_variable(0x6040)
            rp.add_variable(0x607A)
            tp1.clear()
            tp1.add_variable(0x6041)
            tp1.add_variable(0x6064)
            tp2.clear()
            tp2.add_variable(0x606C)
            for m, cob in ((rp, 0x200), (tp1, 0x180), (tp2, 0x280)):
                m.cob_id = cob + cal.node_id
                m.trans_type = 1
                m.enabled = True
                m.save()
        self._step(axis, 'PDO mapping', map_pdos)
        mode = self._step(axis, 'reading back 0x6060', lambda: node.sdo[0x6060].raw)
        if mode != MODE_CSP:
            raise BringUpError(f'{cal.name} (node {cal.node_id}): mode of operation reads {mode}, not 8 (CSP)')

    def _wait_for_feedback(self) -> None:
        deadline = time.monotonic() + self.cfg.state_timeout_s
        for axis in self.axes:
            while axis.feedback_t is None:
                if time.monotonic() > deadline:
                    raise BringUpError(f'{axis.cal.name} (node {axis.cal.node_id}): no TPDO after NMT start '
                                       f'within {self.cfg.state_timeout_s} s')
                with self._feedback_cv:
                    self._feedback_cv.wait(0.01)

    def _enable_all(self) -> None:
        """Walk both drives to Operation Enabled through the RPDO controlword, targets at the
        actual positions so nothing jumps."""
        with self._lock:
            self._enabling = True
            self._quick_stop = False
            for axis in self.axes:
                axis.target = axis.position
        try:
            for axis in self.axes:
                self._walk(axis)
        finally:
            with self._lock:
                self._enabling = False

    def _walk(self, axis: Axis) -> None:
        timeout = self.cfg.state_timeout_s
        for _ in range(len(ENABLE_PATH) + 2):
            state = axis.state
            if state == DriveState.OPERATION_ENABLED:
                return
            if state not in ENABLE_PATH:
                self._wait_state(axis, lambda s: s in ENABLE_PATH or s == DriveState.OPERATION_ENABLED, timeout,
                                 f'leaving {state}')
                continue
            cmd, goal, step = ENABLE_PATH[state]
            if cmd == Command.FAULT_RESET:
                axis.controlword = Command.DISABLE_VOLTAGE  # the reset acts on a rising edge of bit 7
                self._wait_syncs(2)
            axis.controlword = cmd
            self._wait_state(axis, goal.__eq__, timeout, step)
        raise BringUpError(f'{axis.cal.name} (node {axis.cal.node_id}): did not reach operation enabled')

    def _wait_state(self, axis: Axis, ok: Callable[[DriveState], bool], timeout: float, step: str) -> None:
        deadline = time.monotonic() + timeout
        while not ok(axis.state):
            if time.monotonic() > deadline:
                extra = f'; last EMCY {axis.last_emcy}' if axis.last_emcy else ''
                raise BringUpError(f'{axis.cal.name} (node {axis.cal.node_id}): {step}: no transition within '
                                   f'{timeout} s (statusword 0x{axis.statusword:04X}, {axis.state}{extra})')
            with self._feedback_cv:
                self._feedback_cv.wait(0.01)

    def _wait_syncs(self, n: int) -> None:
        start = self.stats.syncs
        deadline = time.monotonic() + 1.0
        while self.stats.syncs < start + n and time.monotonic() < deadline:
            with self._feedback_cv:
                self._feedback_cv.wait(self.cfg.period)

    # -- feedback callbacks (notifier thread) -------------------------------------------------
    def _tpdo1_callback(self, axis: Axis) -> Callable[[int, bytearray, float], None]:
        def cb(can_id: int, data: bytearray, timestamp: float) -> None:
            if len(data) < TPDO1.size:
                return
            sw, counts = TPDO1.unpack_from(data)
            axis.statusword, axis.position_counts = sw, counts
            axis.position = axis.cal.to_rad(counts, near=axis.position if axis.tpdos else None)
            axis.feedback_t = time.monotonic()
            # CSP drives latch their actual values at the SYNC; the TPDO answers the last one sent.
            axis.feedback_stamp = self._sync_wall
            axis.sync_at_feedback = self.stats.syncs
            axis.tpdos += 1
            with self._feedback_cv:
                self._feedback_cv.notify_all()
        return cb

    def _tpdo2_callback(self, axis: Axis) -> Callable[[int, bytearray, float], None]:
        def cb(can_id: int, data: bytearray, timestamp: float) -> None:
            if len(data) >= TPDO2.size:
                (axis.velocity_counts,) = TPDO2.unpack_from(data)
                axis.velocity = axis.cal.velocity_to_rad(axis.velocity_counts)
        return cb

    def _heartbeat_callback(self, axis: Axis) -> Callable[[int], None]:
        def cb(state: int) -> None:
            axis.heartbeat_t = time.monotonic()
            axis.nmt_state = state
            if state == 0:
                axis.booted.set()
        return cb

    def _emcy_callback(self, axis: Axis) -> Callable[[Any], None]:
        def cb(err: Any) -> None:
            if err.code == 0:
                axis.last_emcy = axis.last_emcy + ' (reset)' if axis.last_emcy else ''
                return
            axis.last_emcy = f'0x{err.code:04X} {err.get_desc()}'.strip()
            self.fault(f'EMCY {axis.last_emcy} from {axis.cal.name} (node {axis.cal.node_id})')
        return cb

    # -- setpoints ----------------------------------------------------------------------------
    def submit(self, window: SetpointWindow) -> None:
        """The newest checked setpoint window (from the ROS side); the loop takes it."""
        self._inbox = window

    def refuse(self, reason: str) -> None:
        self.refused += 1
        self.last_refusal = reason

    # -- the cyclic loop ----------------------------------------------------------------------
    def _start_loop(self) -> None:
        # From here on the loop thread reads the bus itself, at the start of each period, instead
        # of python-can's notifier thread: one thread fewer asking for the GIL, and the TPDOs of
        # the last SYNC are always handled before the next (a notifier thread starved of the GIL
        # on a busy machine was seen running 40 ms behind).
        net = self._network
        assert net is not None
        self._polled = take_over_notifier(net)  # ours and canopen's
        if self.before_loop is not None:
            self.before_loop()
        self._running = True
        self._thread = threading.Thread(target=self._loop, name='can_cyclic', daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        period = self.cfg.period
        self.realtime = realtime_priority(LOOP_PRIORITY)
        next_t = time.monotonic()
        while self._running:
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            now = time.monotonic()
            late = now - next_t
            if late > period:  # whole periods lost: count them, keep the grid
                skipped = int(late // period)
                self.stats.missed_syncs += skipped
                next_t += skipped * period
                late -= skipped * period
            if late > 0.25 * period:
                self.stats.late_syncs += 1
            self.stats.period_errors.append(late)
            try:
                self._cycle(now, next_t)
            except (can.CanError, RuntimeError) as exc:
                if not self._running:
                    break
                self.fault(f'CAN send failure: {exc}')

    def _receive(self) -> None:
        """Everything that arrived since the last period, to canopen, the bus counters and the log."""
        bus = self._bus
        assert bus is not None
        try:
            poll(bus, self._polled)
        except can.CanError as exc:
            self.fault(f'CAN receive failure: {exc}')

    def _cycle(self, now: float, deadline: float) -> None:
        """One period: feedback read, faults checked at `now`, targets sampled at `deadline`,
        the SYNC instant the drives apply them at (sampling at the wake-up time would put the
        loop's jitter into the targets)."""
        self._receive()
        with self._lock:
            self._check_faults(now)
            if self._enabling or self.state == BridgeState.INIT:
                for axis in self.axes:
                    axis.target = axis.position
            elif self.state in (BridgeState.FAULT, BridgeState.CLOSED):
                for axis in self.axes:
                    if self._quick_stop:
                        axis.controlword = Command.QUICK_STOP
                        axis.target = axis.position  # ignored while quick-stopping; no jump after
            else:
                self._follow(deadline + self._wall_offset)
            frames = [(0x200 + a.cal.node_id, RPDO1.pack(a.controlword, a.cal.to_counts(a.target)))
                      for a in self.axes]
        net = self._network
        assert net is not None
        for cob, data in frames:
            net.send_message(cob, data)
        self._counter = self._counter % SYNC_OVERFLOW + 1
        net.send_message(SYNC_COB, bytes([self._counter]))
        self._sync_wall = time.time()
        self.stats.syncs += 1
        if self.after_sync is not None:
            self.after_sync()

    def _follow(self, t_bus: float) -> None:
        """READY/FOLLOWING: adopt the newest window if safe, then set the targets from it."""
        last = np.array([a.target for a in self.axes])
        actual = np.array([a.position for a in self.axes])
        new, self._inbox = self._inbox, None
        if new is not None and new.stamp > t_bus + 2 * self.cfg.period:
            # A stream's first point is now, never periods after this SYNC. Taken, such a window
            # would hold the targets at its first point (a stop with no ramp) and refuse the real
            # stream as out of order until the watchdog stops the cell.
            self.refuse(f'from the future: stamped {new.stamp - t_bus:.4f} s after the bus time')
        elif new is not None and (self._window is None or new.stamp > self._window.stamp):
            try:
                if self.state == BridgeState.READY:
                    # Re-arming: only a stream that starts where the cranks are (the trajectory
                    # node's jerk-limited start from the fed-back position) is taken up.
                    s = new.sample(t_bus)
                    off = math.inf if s is None else float(np.abs(s[0] - actual).max())
                    if off <= self.cfg.rearm_tolerance:
                        self._window, self._fresh_t = new, t_bus
                        self._set_state(BridgeState.FOLLOWING, 'following the setpoint stream')
                    else:
                        self.waiting = f'stream is {off:.4f} rad from the actual position; holding'
                else:
                    check_continuity(new, t_bus, last, self.cfg.limits, self.cfg.period, self.cfg.names)
                    self._window, self._fresh_t = new, t_bus
            except SetpointError as exc:
                self.refuse(str(exc))
        elif new is not None:
            self.refuse('out of order: stamp not newer than the window in force')
        for a in self.axes:
            a.controlword = Command.ENABLE_OPERATION
        if self.state != BridgeState.FOLLOWING or self._window is None:
            return
        s = self._window.sample(t_bus)
        self.stats.setpoint_ages.append(t_bus - self._window.stamp)
        if s is not None:
            for a, q in zip(self.axes, s[0], strict=True):
                a.target = float(q)
            self._commanded_velocity = s[1]
        elif np.abs(self._commanded_velocity).max() > MOVING_RAD_S:
            gap = t_bus - self._window.end
            if gap <= self.cfg.starve_grace_s:
                # A late message (a stall of the publishing process): carry on at the last
                # velocity for a few periods; the next window must then join up (continuity).
                self.stats.starved_periods += 1
                for a, v in zip(self.axes, self._commanded_velocity, strict=True):
                    a.target += float(v) * self.cfg.period
            else:
                # Holding the last target would stop the cranks with no ramp at all; the
                # drives' quick stop ramps down instead.
                self._enter_fault(f'setpoint stream starved while moving: the look-ahead ended {gap:.4f} s ago '
                                  f'(grace {self.cfg.starve_grace_s} s)')

    def _check_faults(self, now: float) -> None:
        """Every fault condition, once per period (lock held)."""
        if self._pending_fault is not None:
            reason, self._pending_fault = self._pending_fault, None
            self._enter_fault(reason)
        if self.state in (BridgeState.FAULT, BridgeState.CLOSED) or self._enabling:
            return
        cfg = self.cfg
        if self.state == BridgeState.INIT:
            return
        for a in self.axes:
            who = f'{a.cal.name} (node {a.cal.node_id})'
            if a.statusword & SW_FAULT:
                self._enter_fault(f'{who} reports a fault (statusword 0x{a.statusword:04X}'
                                  + (f', EMCY {a.last_emcy})' if a.last_emcy else ')'))
                return
            if a.heartbeat_t is None or now - a.heartbeat_t > cfg.heartbeat_timeout_s:
                age = 'never' if a.heartbeat_t is None else f'{now - a.heartbeat_t:.3f} s ago'
                self._enter_fault(f'heartbeat timeout: {who} last heard {age} (limit {cfg.heartbeat_timeout_s} s)')
                return
            # Counted in SYNCs sent, not in wall time: a stall of the whole process (GIL) delays
            # the SYNCs as much as the answers and is not the drive's fault.
            if self.stats.syncs - a.sync_at_feedback > max(2, round(cfg.feedback_timeout_s / cfg.period)):
                self._enter_fault(f'TPDO silence: no feedback from {who} for '
                                  f'{self.stats.syncs - a.sync_at_feedback} SYNC periods '
                                  f'(limit {cfg.feedback_timeout_s} s)')
                return
            if abs(a.following_error) > cfg.following_error_limit:
                self._enter_fault(f'following error {a.following_error:+.4f} rad on {who} '
                                  f'(limit {cfg.following_error_limit} rad)')
                return
        if self.state == BridgeState.FOLLOWING and (now + self._wall_offset) - self._fresh_t > cfg.watchdog_s:
            if np.abs(self._commanded_velocity).max() > MOVING_RAD_S:
                self._enter_fault(f'watchdog: no fresh setpoint within {cfg.watchdog_s} s')
            else:  # a pause at rest stopped nothing: hold, and follow again once the stream is back
                self._window = None
                self.waiting = f'watchdog: no fresh setpoint within {cfg.watchdog_s} s, holding at rest'
                self._set_state(BridgeState.READY, self.waiting)
            return
        bus_state = getattr(self._bus, 'state', can.BusState.ACTIVE)
        if bus_state == can.BusState.ERROR:
            self._enter_fault('bus-off (CAN controller in error state)')

    def fault(self, reason: str) -> None:
        """Raise a fault from any thread; the loop acts on it in its next period."""
        if self.state not in (BridgeState.FAULT, BridgeState.CLOSED) and self._pending_fault is None:
            self._pending_fault = reason

    def _enter_fault(self, reason: str) -> None:
        moving = any(abs(a.velocity) > MOVING_RAD_S for a in self.axes)
        self._quick_stop = moving
        for a in self.axes:
            if moving:
                a.controlword = Command.QUICK_STOP
            # at rest: hold at the last target with the drive enabled (the faulted one is off anyway)
        self._window = None
        self._inbox = None
        self._commanded_velocity = np.zeros(2)
        self._set_state(BridgeState.FAULT, reason + ('; quick stop on both axes' if moving else '; holding both axes'))

    def _set_state(self, state: BridgeState, reason: str) -> None:
        with self._lock:  # the loop may fault at the same moment: one order for state and report
            self.state, self.reason = state, reason
            if self.on_state is not None:
                self.on_state(state, reason)

    # -- recovery -----------------------------------------------------------------------------
    def recover(self) -> str:
        """Fault reset and re-enable both drives at their actual positions; the bridge then holds
        (READY) until the setpoint stream starts at those positions. Raises BringUpError naming
        what still fails; the bridge stays in FAULT then."""
        if self._thread is None or not self._thread.is_alive():
            self.close()
            self.state = BridgeState.INIT
            self.axes = [Axis(cal=j) for j in self.cfg.joints]
            self._nodes, self._network, self._bus = [], None, None
            self.open()
            return 'brought up again'
        if self.state != BridgeState.FAULT:
            return f'nothing to recover: {self.state}'
        # A drive that was just cleared may need one heartbeat period to be heard again.
        cfg = self.cfg
        deadline = time.monotonic() + cfg.heartbeat_timeout_s
        while True:
            now = time.monotonic()
            silent = [f'{a.cal.name} (node {a.cal.node_id}): still no heartbeat' for a in self.axes
                      if a.heartbeat_t is None or now - a.heartbeat_t > cfg.heartbeat_timeout_s]
            silent += [f'{a.cal.name} (node {a.cal.node_id}): still no TPDO' for a in self.axes
                       if self.stats.syncs - a.sync_at_feedback > max(2, round(cfg.feedback_timeout_s / cfg.period))]
            if not silent:
                break
            if now > deadline:
                raise BringUpError('; '.join(silent))
            with self._feedback_cv:
                self._feedback_cv.wait(0.01)
        self._enable_all()
        with self._lock:
            self._quick_stop = False
            for a in self.axes:
                a.last_emcy = ''
            self._window = None
            self._set_state(BridgeState.READY, 'recovered: drives enabled, holding at the actual position')
        return 'recovered'

    # -- status -------------------------------------------------------------------------------
    def bus_load(self) -> float:
        """Fraction of the bitrate used since the last call (frames seen, worst-case stuffing)."""
        now = time.monotonic()
        dt = now - self.stats.window_t
        if dt > 0.2:
            self.stats.load = (self.stats.bits - self.stats.window_bits) / dt / self.cfg.bitrate
            self.stats.window_t, self.stats.window_bits = now, self.stats.bits
        return self.stats.load

    def heartbeat_age(self, axis: Axis) -> float:
        return math.inf if axis.heartbeat_t is None else time.monotonic() - axis.heartbeat_t

    def snapshot(self, timing: bool = True) -> dict[str, Any]:
        """Everything the ROS side reports (joint states, diagnostics), as plain values; without
        `timing` the costly SYNC statistics are left out (for the fast feedback stream)."""
        st = self.stats
        doc: dict[str, Any] = {
            'state': self.state.value, 'reason': self.reason, 'waiting': self.waiting,
            'refused': self.refused, 'last_refusal': self.last_refusal, 'realtime': self.realtime,
            'frames': st.frames, 'error_frames': st.error_frames, 'syncs': st.syncs, 'late_syncs': st.late_syncs,
            'missed_syncs': st.missed_syncs, 'starved_periods': st.starved_periods,
            'axes': [{
                'name': a.cal.name, 'node_id': a.cal.node_id, 'statusword': a.statusword, 'cia402_state': a.state.value,
                'position': a.position, 'velocity': a.velocity, 'following_error': a.following_error,
                'last_emcy': a.last_emcy, 'heartbeat_age_s': self.heartbeat_age(a), 'nmt_state': a.nmt_state,
                'tpdos': a.tpdos, 'has_feedback': a.feedback_t is not None,
                # wall-clock time (s since the epoch, like ROS stamps) of the SYNC the position is for
                'feedback_time': a.feedback_stamp} for a in self.axes],
        }
        if timing:
            errs = sorted(st.period_errors)
            doc['bus_load'] = self.bus_load()
            doc['sync_p99_late_ms'] = errs[int(0.99 * (len(errs) - 1))] * 1e3 if errs else 0.0
            ages = sorted(st.setpoint_ages)
            for q in (50, 99):
                doc[f'setpoint_age_p{q}_ms'] = ages[int(q / 100 * (len(ages) - 1))] * 1e3 if ages else 0.0
        return doc

    # -- shutdown -----------------------------------------------------------------------------
    def close(self, stop_timeout_s: float = 1.0) -> None:
        """Stop motion (quick stop, wait for rest), disable the drives, NMT stop, close bus and log."""
        if self.state == BridgeState.CLOSED:
            return
        if self._running and self._thread is not None and self._thread.is_alive():
            with self._lock:
                moving = any(abs(a.velocity) > MOVING_RAD_S for a in self.axes)
                self._quick_stop = self._quick_stop or moving
                self._window = self._inbox = None
                self._set_state(BridgeState.CLOSED, 'shutting down' + (': quick stop' if moving else ''))
            deadline = time.monotonic() + stop_timeout_s
            while any(abs(a.velocity) > MOVING_RAD_S for a in self.axes) and time.monotonic() < deadline:
                with self._feedback_cv:
                    self._feedback_cv.wait(0.01)
            with self._lock:
                self._quick_stop = False
                for a in self.axes:
                    a.controlword = Command.DISABLE_VOLTAGE
                    a.target = a.position
            self._wait_syncs(3)
            self._running = False
            self._thread.join(timeout=1.0)
        self._running = False
        try:
            for node in self._nodes:
                node.nmt.state = 'STOPPED'
        except (can.CanError, RuntimeError):
            pass
        if self._network is not None:
            try:
                self._network.disconnect()
            except (can.CanError, RuntimeError):
                pass
        if self._log is not None:
            self._log.stop()
            self._log = None
        self.state = BridgeState.CLOSED
