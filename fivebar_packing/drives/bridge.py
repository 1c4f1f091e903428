"""The CAN bridge: CiA 301/402 bring-up of both crank drives over the native motor-rate core.

The cyclic CSP loop (SYNC, RPDOs, feedback, every fault check, the setpoint window) runs in the
native core (`fivebar_packing._motor_core`, sources in fivebar_packing/native/) on a thread of its
own that never takes the GIL. Python only configures it and reads it:

* Bring-up (`CanBridge.open`) uses the canopen library over `CoreBus`, a python-can bus whose
  frames go through the core: NMT reset of each drive, its boot-up, SDO configuration (0x6060 = 8
  CSP, 0x60C2 interpolation period = the motor period, 0x1006 cycle period, 0x1019 SYNC counter
  overflow, 0x6065/0x6066 following-error window, 0x605A quick stop option 6, 0x6085 quick stop
  deceleration, 0x1017 heartbeat producer time, 0x1016 consumer of this master's heartbeat and
  0x6007 = 3: a drive that loses the master quick-stops on its own), the PDO mapping (RPDO1:
  controlword 0x6040 + target position 0x607A; TPDO1: statusword 0x6041 + position actual 0x6064;
  TPDO2: velocity actual 0x606C; all synchronous), then NMT start. The core then starts SYNC and
  walks the CiA 402 state machine to Operation Enabled.
* Setpoint windows go to the core (`submit`), which checks them and takes the newest each period.
* The CAN log: the core hands every frame, sent and received, through a ring. For candump `.log`
  the core drains it itself, on a native thread of its own (native/canlog.hpp), in python-can's
  lines; for `.asc` and `.blf` a Python thread drains it into python-can's writers. Frames the
  ring had no room for are counted and written into the log as such (a `.lost` note beside a `.log`).

Faults stop BOTH axes, because the linkage couples them: quick stop on both while moving, or hold
at the last target when at rest. Nothing moves again until `recover()`.

With a `SteppedClock` there is no loop thread: each `step()` is one period of simulated time, and
bring-up, following and every fault run deterministically, frame by frame.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np

from ..config import shipped_config
from ..realtime import realtime_priority
from .corebus import CandumpLog, CoreBus, FrameLog, open_frame_log
from .driver import Driver, SteppedClock, SteppedDriver, ThreadedDriver
from .native import mc
from .setpoints import JointCalibration, JointLimits, SetpointWindow, interpolation_period
from .sim_load import LoadTable, cell_load_table, sim_load_doc
from .sim_od import od_entries

MODE_CSP = 8  # 0x6060 modes of operation: cyclic synchronous position

SYNC_OVERFLOW = mc.SYNC_OVERFLOW  # 0x1019: the SYNC counter runs 1..240
MASTER_NODE_ID = 127  # this master's heartbeat id (0x77F), which the drives consume (0x1016)
ABORT_QUICK_STOP = 3  # 0x6007 abort connection option code: quick stop on a communication error
LOG_DRAIN_S = 0.05  # both writers drain the log ring this often (the native one on its own thread)
# The Python log writer's thread (.asc, .blf) holds the GIL for a few ms every LOG_DRAIN_S; it runs SCHED_FIFO (where
# permitted) so that an ordinary task never preempts it while it holds the GIL that the node's
# owner thread (bring-up, recover) waits for (priority inversion).
LOG_PRIORITY = 14
SIM_INJECTIONS = ('set_fault', 'drop_heartbeat', 'delay_tpdo', 'silence_tpdo', 'silence_sdo', 'set_lag')


class BridgeState(StrEnum):
    INIT = 'init'  # not brought up (or bring-up failed: see the fault reason)
    READY = 'ready'  # drives enabled, holding; waits for a stream that starts at the actual position
    FOLLOWING = 'following'
    FAULT = 'fault'
    CLOSED = 'closed'


class BringUpError(RuntimeError):
    """Bring-up or recovery failed; the message names the drive and the step."""


@dataclass(frozen=True)
class SimSpec:
    """Simulated drives on the core's in-process bus, in place of SocketCAN. load: the linkage's
    dynamics and the servo's peak curve (sim_load.py); the drives' torque is held at the curve,
    so a too-fast profile lags into a following-error fault. None: the lag alone."""

    lag_s: float = 0.004
    initial_rad: tuple[float, float] = (0.0, 0.0)
    load: LoadTable | None = None


def sim_spec(lag_s: float = 0.004, load_file: str = '', servo_file: str = '') -> SimSpec:
    """A SimSpec with the load of a mechanism file (sim_load.mechanism_file: YAML with a mechanism
    section or a synthesis state.json; a bare name is a shipped config file) under servo_file
    (config/servo.yaml when ''); load_file '': no load model. ValueError names a bad file."""
    return SimSpec(lag_s=lag_s, load=cell_load_table(_config_path(load_file), _config_path(servo_file) or None)
                   if load_file else None)


def _config_path(name: str) -> str:
    """name itself when it is a file (or ''), else the shipped config file of that name."""
    if not name or Path(name).is_file() or Path(name).is_absolute():
        return name
    try:
        return str(shipped_config(name))
    except FileNotFoundError as exc:
        raise ValueError(f'{name}: no such file here, and {exc}') from None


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
        if MASTER_NODE_ID in {j.node_id for j in self.joints}:
            problems.append(f'node id {MASTER_NODE_ID} is this master\'s own (its heartbeat)')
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


def sim_bus(cfg: BridgeConfig, sim: SimSpec, node_ids: tuple[int, ...] | None = None) -> Any:
    """The simulated drives of `cfg`'s joints (or only those with `node_ids`) on the core's bus."""
    od = od_entries(cfg.eds)
    drives = [dict(node_id=j.node_id, lag_s=sim.lag_s, initial_counts=j.to_counts(q0), od=od)
              for j, q0 in zip(cfg.joints, sim.initial_rad, strict=True) if node_ids is None or j.node_id in node_ids]
    both = len(drives) == len(cfg.joints)  # the load couples both cranks: none on a partial bus
    return mc.SimBus(drives, sim_load_doc(sim.load, cfg.joints) if sim.load is not None and both else None)


def core_config(cfg: BridgeConfig, wall_offset_s: float) -> Any:
    """The core's settings from a BridgeConfig."""
    c = mc.Config()
    for i, j in enumerate(cfg.joints):
        c.set_axis(i, j.name, j.node_id, j.counts_per_rad, j.zero_offset)
    lim = cfg.limits
    c.set_limits(tuple(lim.position_min), tuple(lim.position_max), lim.max_velocity, lim.max_acceleration)
    c.period_s = cfg.period
    c.watchdog_s = cfg.watchdog_s
    c.following_error_limit = cfg.following_error_limit
    c.heartbeat_timeout_s = cfg.heartbeat_timeout_s
    c.feedback_timeout_s = cfg.feedback_timeout_s
    c.rearm_tolerance = cfg.rearm_tolerance
    c.starve_grace_s = cfg.starve_grace_s
    c.state_timeout_s = cfg.state_timeout_s
    c.master_heartbeat_s = cfg.heartbeat_period_s
    c.master_node_id = MASTER_NODE_ID
    c.bitrate = cfg.bitrate
    c.wall_offset_s = wall_offset_s
    return c


class CanBridge:
    """Drives two CiA 402 drives in CSP from setpoint windows, through the native core."""

    def __init__(self, cfg: BridgeConfig, sim: SimSpec | None = None, clock: SteppedClock | None = None,
                 on_state: Callable[[BridgeState, str], None] | None = None, bus: Any = None):
        """sim: simulated drives on the core's own bus; clock: no loop thread, `step()` runs the
        periods; bus: a bus of the core's made elsewhere (a test's SimBus or ScriptedBus)."""
        self.cfg = cfg
        self.clock = clock
        self.driver: Driver = SteppedDriver(clock) if clock is not None else ThreadedDriver()
        self.on_state = on_state
        self.sim_spec = sim
        if bus is not None:
            self.bus = bus
        elif sim is not None:
            self.bus = sim_bus(cfg, sim)
        elif cfg.interface == 'socketcan':
            self.bus = mc.SocketCanBus(cfg.channel)  # opened by the bring-up
        else:
            raise ValueError(f"interface {cfg.interface!r} with no simulated drives: 'virtual' is the simulated "
                             "drives' bus (simulate: true); a real cell needs interface: socketcan")
        self.wall_offset = self.driver.wall_offset
        self._new_core()
        self.state = BridgeState.INIT
        self.reason = ''
        self._load_mark = (0, 0)
        self.load = 0.0

    def _new_core(self) -> None:
        self.core = mc.Core(self.bus, core_config(self.cfg, self.wall_offset))
        self.loop = self.driver.make_loop(self.core)
        self._state_seq = 0
        self._log: FrameLog | CandumpLog | None = None
        self._log_thread: threading.Thread | None = None
        self._log_stop = threading.Event()
        self._network: canopen.Network | None = None
        self._core_bus: CoreBus | None = None
        self._nodes: list[canopen.RemoteNode] = []
        self._booted = [threading.Event() for _ in self.cfg.joints]

    # -- time -----------------------------------------------------------------------------------
    def now_ns(self) -> int:
        return self.driver.now_ns()

    def step(self, periods: int = 1, late_ns: int = 0) -> None:
        """Stepped clock only: run `periods` periods of the core, each woken late_ns after its
        slot (0 <= late_ns < a period: a busy host; the targets are still the slot's)."""
        assert self.clock is not None, 'step() is for a bridge on a SteppedClock'
        period_ns = round(self.cfg.period * 1e9)
        if not 0 <= late_ns < period_ns:
            raise ValueError(f'late_ns must lie in [0, {period_ns}), got {late_ns}')
        for _ in range(periods):
            self.clock.now_ns += period_ns
            self.core.step(self.clock.now_ns + late_ns, self.clock.now_ns)
            self._dispatch()
        self._drain_log()

    def _dispatch(self) -> None:
        """Stepped clock: the core's frames for Python to canopen's listeners, on this thread."""
        assert self.clock is not None
        self.core.flush(self.clock.now_ns)
        net, bus = self._network, self._core_bus
        if net is None or bus is None:
            return
        for msg in bus.take():
            for listener in net.listeners:
                listener.on_message_received(msg)
        self._poll_state()

    def _wait(self, done: Callable[[], bool], timeout: float, what: Callable[[], str]) -> None:
        """Until done(), at most `timeout` s (simulated time on a SteppedClock)."""
        end = self.now_ns() + round(timeout * 1e9)
        while not done():
            if self.now_ns() > end:
                raise BringUpError(what())
            self.driver.wait_tick(self)

    # -- bring-up -------------------------------------------------------------------------------
    def open(self) -> None:
        """configure() then enable(): the whole bring-up. Raises BringUpError naming the drive and
        the step; the bus is closed again then."""
        self.configure()
        self.enable()

    def configure(self) -> None:
        """Connect, configure both drives over SDO, start NMT and the cycle (SYNC, RPDOs holding the
        actual positions, the drives disabled) and wait for their feedback. From CLOSED, on a new
        core. Raises BringUpError naming the drive and the step; the bus is closed again then."""
        if self.state == BridgeState.CLOSED:
            self._new_core()
            self.state = BridgeState.INIT
        with self._closing_on_failure():
            self._connect()
            for i, node in enumerate(self._nodes):
                self._configure(i, node)
            for node in self._nodes:
                node.nmt.state = 'OPERATIONAL'
            self.core.command(mc.Command.START_CYCLIC)
            self._wait(lambda: all(a.has_feedback for a in self.core.snapshot(False).axes),
                       self.cfg.state_timeout_s, self._no_feedback)

    def enable(self) -> None:
        """Walk both drives to Operation Enabled: READY, holding until a stream starts at the actual
        positions. Raises BringUpError with the walk's reason; the bus is closed again then."""
        with self._closing_on_failure():
            ok, text = self._command(mc.Command.ENABLE, self.cfg.state_timeout_s * 8 + 1.0)
            if not ok:
                raise BringUpError(text)

    def disable(self, stop_timeout_s: float = 1.0) -> str:
        """Stop following (quick stop while moving, within stop_timeout_s), disable both drives and
        keep the cycle going (INIT): enable() may follow. Refused in FAULT (recover first)."""
        ok, text = self._command(mc.Command.DISABLE, stop_timeout_s + 1.0)
        if not ok:
            raise BringUpError(text)
        return text

    @contextmanager
    def _closing_on_failure(self) -> Iterator[None]:
        try:
            yield
        except BringUpError:
            self.close()
            raise
        except (can.CanError, canopen.SdoCommunicationError, canopen.SdoAbortedError, OSError) as exc:
            self.close()
            raise BringUpError(f'bring-up failed: {exc}') from exc

    def _no_feedback(self) -> str:
        axes = self.core.snapshot(False).axes
        return '; '.join(f'{j.name} (node {j.node_id}): no TPDO after NMT start within {self.cfg.state_timeout_s} s'
                         for j, a in zip(self.cfg.joints, axes, strict=True) if not a.has_feedback)

    def _connect(self) -> None:
        cfg = self.cfg
        if isinstance(self.bus, mc.SocketCanBus):
            try:
                self.bus.open()
            except ValueError as exc:
                raise BringUpError(f'bring-up failed: {exc}') from None
        self._core_bus = bus = CoreBus(self.core, cfg.channel, self.wall_offset, self.driver.bus_dispatch(self))
        self._network = net = canopen.Network(bus)
        self.driver.connect(net)
        if cfg.can_log_file:
            threaded = self.driver.drains_log_on_a_thread()
            try:
                self._log = open_frame_log(self.core, cfg.can_log_file, self.wall_offset, cfg.channel,
                                           LOG_DRAIN_S if threaded else 0.0)
            except OSError as exc:
                detail = exc.strerror or str(exc)
                if exc.filename and str(exc.filename) != cfg.can_log_file:  # its folder
                    detail += f' ({exc.filename})'
                raise BringUpError(f'bring-up failed: can_log_file {cfg.can_log_file!r}: {detail}') from exc
            except ValueError as exc:  # a format python-can does not write, a channel no log line can carry
                raise BringUpError(f'bring-up failed: can_log_file {cfg.can_log_file!r}: {exc}') from exc
            if threaded and not self._log.native:
                self._log_thread = threading.Thread(target=self._log_loop, name='can_log', daemon=True)
                self._log_thread.start()
        for i, cal in enumerate(cfg.joints):
            node = net.add_node(cal.node_id, str(cfg.eds))
            node.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout_s
            node.sdo.MAX_RETRIES = 1  # one try: the step's error should come after sdo_timeout_s
            node.nmt.add_heartbeat_callback(self._on_heartbeat(self._booted[i]))
            self._nodes.append(node)
        if self.loop is not None:
            self.loop.start()

    @staticmethod
    def _on_heartbeat(booted: threading.Event) -> Callable[[int], None]:
        def cb(state: int) -> None:
            if state == 0:  # the boot-up message
                booted.set()
        return cb

    def _step(self, i: int, step: str, fn: Callable[[], Any]) -> Any:
        cal = self.cfg.joints[i]
        try:
            return fn()
        except canopen.SdoAbortedError as exc:
            raise BringUpError(f'{cal.name} (node {cal.node_id}): {step}: SDO abort {exc}') from exc
        except (canopen.SdoCommunicationError, canopen.nmt.NmtError) as exc:
            raise BringUpError(f'{cal.name} (node {cal.node_id}): {step}: {exc}') from exc

    def _configure(self, i: int, node: canopen.RemoteNode) -> None:
        cfg, cal = self.cfg, self.cfg.joints[i]
        booted = self._booted[i]
        booted.clear()
        self._step(i, 'NMT reset', lambda: setattr(node.nmt, 'state', 'RESET'))
        self._wait(booted.is_set, cfg.bootup_timeout_s,
                   lambda: f'{cal.name} (node {cal.node_id}): NMT reset: no boot-up message within '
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
            ('consumer heartbeat time 0x1016:01 (this master)', 0x1016, 1,
             (MASTER_NODE_ID << 16) | round(cfg.heartbeat_timeout_s * 1e3)),
            ('abort connection option code 0x6007 = 3 (quick stop)', 0x6007, 0, ABORT_QUICK_STOP),
        ]
        for step, idx, sub, v in writes:
            def download(idx: int = idx, sub: int = sub, v: int = v) -> None:
                obj = node.object_dictionary[idx]
                var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]
                node.sdo.download(idx, sub, var.encode_raw(v))
            self._step(i, step, download)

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
        self._step(i, 'PDO mapping', map_pdos)
        mode = self._step(i, 'reading back 0x6060', lambda: node.sdo[0x6060].raw)
        if mode != MODE_CSP:
            raise BringUpError(f'{cal.name} (node {cal.node_id}): mode of operation reads {mode}, not 8 (CSP)')

    def _command(self, command: mc.Command, timeout: float, text: str = '') -> tuple[bool, str]:
        seq = self.core.command(command, text)
        res = self.driver.command_result(self, seq, timeout)
        if res is None:
            return False, f'the motor core did not complete {command.name.lower()} within {timeout} s'
        return res

    # -- setpoints and commands -------------------------------------------------------------------
    def submit(self, window: SetpointWindow, tag: int = 0, stream: int = 0) -> str:
        """Check the window and hand it to the core; '' when taken, else the reason it was refused.
        stream: the publisher's number; while the core follows one, it refuses any other."""
        return str(self.core.submit_window(window.t, window.pos, window.vel, window.acc, tag, stream))

    def update_config(self, cfg: BridgeConfig) -> None:
        """Limits and timeouts; the core takes them whole at its next period."""
        self.cfg = cfg
        self.core.configure(core_config(cfg, self.wall_offset))

    def recover(self, timeout: float = 10.0) -> str:
        """Fault reset and re-enable both drives at their actual positions; the bridge then holds
        (READY) until the setpoint stream starts at those positions. Raises BringUpError naming
        what still fails; the bridge stays in FAULT then."""
        if self.state == BridgeState.CLOSED or self._network is None:
            self.open()
            return 'brought up again'
        ok, text = self._command(mc.Command.RECOVER, timeout)
        if not ok:
            raise BringUpError(text)
        return text

    # -- simulation --------------------------------------------------------------------------------
    def sim(self, joint: str, method: str, *args: Any) -> tuple[bool, str]:
        """A fault injection on a simulated drive (set_fault, drop_heartbeat, delay_tpdo,
        silence_tpdo, set_lag), or on the bus (error_frame, fail_sends)."""
        if not isinstance(self.bus, mc.SimBus):
            return False, 'no simulated drives'
        if method == 'error_frame':
            self.bus.inject_error_frame()
            return True, 'error frame'
        if method == 'fail_sends':
            self.bus.fail_sends(*args)
            return True, f'fail_sends{tuple(args)}'
        cal = next((j for j in self.cfg.joints if j.name == joint), None)
        if cal is None or method not in SIM_INJECTIONS:
            return False, f'no fault injection {method} on {joint}'
        getattr(self.bus.drive(cal.node_id), method)(*args)
        return True, f'{joint}: {method}{tuple(args)}'

    def sim_position(self, joint: str) -> float:
        """A simulated crank's real angle, rad."""
        cal = next(j for j in self.cfg.joints if j.name == joint)
        return (self.bus.drive(cal.node_id).position_counts - cal.zero_offset) / cal.counts_per_rad

    # -- status ---------------------------------------------------------------------------------
    def _poll_state(self, snap: mc.Snapshot | None = None) -> None:
        """Report a state change of the core (on_state), at most one call per change seen; snap:
        the core's light snapshot, where the caller has just taken one."""
        snap = self.core.snapshot(False) if snap is None else snap
        if snap.state_seq != self._state_seq:
            self._state_seq = snap.state_seq
            self.state, self.reason = BridgeState[snap.state.name], snap.reason
            if self.on_state is not None:
                self.on_state(self.state, self.reason)

    def poll(self) -> mc.Snapshot:
        """The core's light snapshot (no histograms), after reporting a state change it shows."""
        snap = self.core.snapshot(False)
        self._poll_state(snap)
        return snap

    def positions(self) -> list[float]:
        return [a.position for a in self.core.snapshot(False).axes]

    def snapshot(self, timing: bool = True) -> dict[str, Any]:
        """Everything the ROS side reports (joint states, diagnostics), as plain values."""
        # One reference for the whole report: recover from CLOSED replaces the core (on the
        # owner's thread), and a report from another thread reads one core or the other, whole.
        core, loop = self.core, self.loop
        s = core.snapshot(timing)
        now = s.t_ns
        doc: dict[str, Any] = {'state': s.state.name.lower()}  # 'following', as BridgeState's values
        doc.update({k: getattr(s, k) for k in (
            'reason', 'waiting', 'refused', 'last_refusal', 'frames', 'error_frames', 'syncs', 'late_syncs',
            'missed_syncs', 'starved_periods', 'bad_frames', 'unknown_frames', 'last_bad_frame', 'log_dropped')})
        doc['realtime'] = bool(loop is not None and loop.realtime)
        doc['axes'] = [{
            'name': cal.name, 'node_id': cal.node_id, 'statusword': a.statusword,
            'cia402_state': a.cia402_state.name.lower().replace('_', ' '),  # 'operation enabled'
            'position': a.position, 'velocity': a.velocity, 'following_error': a.following_error,
            'last_emcy': f"0x{a.last_emcy:04X}" if a.last_emcy else '',
            'heartbeat_age_s': math.inf if a.heartbeat_ns < 0 else (now - a.heartbeat_ns) * 1e-9,
            'nmt_state': None if a.nmt_state < 0 else a.nmt_state, 'tpdos': a.tpdos,
            'has_feedback': a.has_feedback, 'feedback_time': a.feedback_time}
            for cal, a in zip(self.cfg.joints, s.axes, strict=True)]
        if s.period_hist is not None and s.age_hist is not None:  # timing: a full snapshot
            doc['bus_load'] = self._bus_load(s.bits, now)
            doc['sync_p99_late_ms'] = _percentile(s.period_hist, s.period_hist_bin_s, 99) * 1e3
            for q in (50, 99):
                doc[f'setpoint_age_p{q}_ms'] = _percentile(s.age_hist, s.age_hist_bin_s, q) * 1e3
        return doc

    def _bus_load(self, bits: int, now_ns: int) -> float:
        """Fraction of the bitrate used since the last call (frames seen, worst-case stuffing)."""
        bits0, t0 = self._load_mark
        if now_ns - t0 > 200_000_000:
            if t0:
                self.load = (bits - bits0) / ((now_ns - t0) * 1e-9) / self.cfg.bitrate
            self._load_mark = (bits, now_ns)
        return self.load

    # -- the log --------------------------------------------------------------------------------
    def _drain_log(self) -> None:
        if self._log is not None:
            self._log.drain()

    def _log_loop(self) -> None:
        realtime_priority(LOG_PRIORITY)
        while not self._log_stop.wait(LOG_DRAIN_S):
            self._drain_log()

    # -- shutdown -------------------------------------------------------------------------------
    def close(self, stop_timeout_s: float = 1.0) -> None:
        """Stop motion (quick stop, wait for rest), disable the drives, NMT stop, close the log."""
        if self.state == BridgeState.CLOSED and self._network is None:
            return
        if self.core.snapshot(False).cyclic:
            self._command(mc.Command.CLOSE, stop_timeout_s + 1.0)
        try:
            for node in self._nodes:
                node.nmt.state = 'STOPPED'
            self.driver.settle(self)
        except (can.CanError, RuntimeError):
            pass
        if self._network is not None:
            try:
                self._network.disconnect()
            except (can.CanError, RuntimeError):
                pass
            self._network = self._core_bus = None
        if self.loop is not None:
            self.loop.stop()
        if isinstance(self.bus, mc.SocketCanBus):
            self.bus.close()
        self._log_stop.set()
        if self._log_thread is not None:
            self._log_thread.join(2.0)
        if self._log is not None:
            self._drain_log()
            self._log.stop()
            self._log = None
        self._nodes = []
        self._poll_state()
        self.state = BridgeState.CLOSED


def _percentile(hist: np.ndarray, bin_s: float, q: float) -> float:
    """The q-th percentile of a histogram (upper edge of its bin), s; 0 when empty."""
    total = int(hist.sum())
    if total == 0:
        return 0.0
    k = int(np.searchsorted(np.cumsum(hist), math.ceil(q / 100 * total)))
    return (k + 1) * bin_s
