"""CanBridge over the native motor core and its simulated drives, on a SteppedClock.

Bring-up and its errors, CSP following in calibrated units through the drives' lag, every fault on
each axis (quick stop of both drives in the very next period, found frame by frame in the CAN log),
recovery and the restart protocol, refused windows, the log itself, and the drives' own quick stop
when the master dies. Deterministic: no threads, no sleeps, no wall clock; every time is the
SteppedClock's, a period per `bridge.step()`.
"""

from __future__ import annotations

import itertools
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

import fivebar_packing._motor_core as mc
from fivebar_packing.drives.bridge import (
    MASTER_NODE_ID,
    BridgeConfig,
    BridgeState,
    BringUpError,
    CanBridge,
    SimSpec,
    SteppedClock,
    sim_bus,
)
from fivebar_packing.drives.setpoints import JointCalibration, JointLimits, SetpointWindow
from fivebar_packing.drives.sim_od import od_entries

EDS = Path(__file__).resolve().parents[2] / 'config' / 'hybrid_servo.eds'
JOINTS = (JointCalibration('crank_ab', 1, counts_per_rev=10000, gear_ratio=2.0),
          JointCalibration('crank_fe', 2, counts_per_rev=4096, direction=-1, zero_offset=1000))
NAMES = tuple(j.name for j in JOINTS)
RATE = 500
PERIOD = 1.0 / RATE
PERIOD_NS = 1_000_000_000 // RATE
PHASE = 0.37  # the stream's publisher stamps its windows this far into a period, between two SYNCs
NMT, SYNC, MASTER_HEARTBEAT = 0x000, 0x080, 0x700 + MASTER_NODE_ID
DISABLE_VOLTAGE, QUICK_STOP, SHUTDOWN, SWITCH_ON, ENABLE_OPERATION = 0x00, 0x02, 0x06, 0x07, 0x0F
SOD, RTSO, SWITCHED_ON, OP_ENABLED, QUICK_STOP_ACTIVE = 0x40, 0x21, 0x23, 0x27, 0x07  # statusword & 0x6F


def state_bits(sw: int) -> int:
    return sw & 0x6F


# ---- the cell: a bridge, a setpoint stream, a record of each period ------------------------------
class Sine:
    """Setpoints of a sine that starts at rest at `start` at time t0, crank_fe mirroring crank_ab:
    theta = start +- a (1 - cos w (t - t0)), with its velocity and acceleration. `window(now)`
    is a window like trajectory_node's: t = now + k * period, k = 0..points-1."""

    def __init__(self, start: Any, t0: float, amplitude: float = 0.3, omega: float = math.pi, points: int = 11):
        self.start, self.t0, self.a, self.w, self.points = np.asarray(start, float), t0, amplitude, omega, points
        self.sign = np.array([1.0, -1.0])

    def at(self, t: np.ndarray) -> SetpointWindow:
        tau = np.maximum(np.asarray(t, float) - self.t0, 0.0)[:, None]
        a, w, s = self.a, self.w, self.sign
        return SetpointWindow(np.asarray(t, float), self.start + s * a * (1 - np.cos(w * tau)),
                              s * a * w * np.sin(w * tau), s * a * w**2 * np.cos(w * tau))

    def window(self, now: float) -> SetpointWindow:
        return self.at(now + np.arange(self.points) * PERIOD)


@dataclass(frozen=True)
class Period:
    k: int  # period number: the SYNC time in periods of the clock
    state: str
    reason: str
    tag: int  # window in force (0: none)


@dataclass(frozen=True)
class Frame:
    k: int
    id: int
    data: bytes
    rx: bool
    error: bool


class Cell:
    """A bridge on simulated drives and a stepped clock; `run` submits the stream's window
    before each period, as trajectory_node does at the motor rate."""

    def __init__(self, tmp_path: Path, log: str = 'can.log', sim: SimSpec | None = None, bus: Any = None,
                 open_: bool = True, **cfg: Any):
        self.cfg = BridgeConfig(joints=JOINTS, eds=EDS, motor_rate_hz=RATE, can_log_file=str(tmp_path / log), **cfg)
        self.bridge = CanBridge(self.cfg, sim=SimSpec() if sim is None and bus is None else sim,
                                clock=SteppedClock(), bus=bus)
        self.stream: Sine | None = None
        self.windows: dict[int, SetpointWindow] = {}  # every window submitted, by tag
        self.history: list[Period] = []
        self.tag = 0
        if open_:
            self.bridge.open()

    @property
    def k(self) -> int:
        return self.bridge.clock.now_ns // PERIOD_NS

    def stamp(self) -> float:
        return self.bridge.clock.now + PHASE * PERIOD

    def start_stream(self, start: Any = None, **kw: Any) -> Sine:
        """A stream that starts now, at rest at `start` (default: the fed-back positions)."""
        self.stream = Sine(self.bridge.positions() if start is None else start, self.stamp(), **kw)
        return self.stream

    def submit(self, window: SetpointWindow) -> str:
        self.tag += 1
        self.windows[self.tag] = window
        return self.bridge.submit(window, self.tag)

    def run(self, n: int = 1) -> None:
        for _ in range(n):
            if self.stream is not None:
                assert self.submit(self.stream.window(self.stamp())) == ''
            self.bridge.step()
            s = self.bridge.poll()
            self.history.append(Period(self.k, s.state.name.lower(), s.reason, s.following_tag))

    def follow_at_speed(self, **kw: Any) -> Sine:
        """A stream from the fed-back positions, followed for 100 periods: both cranks moving."""
        stream = self.start_stream(**kw)
        self.run_until(self.in_state(BridgeState.FOLLOWING), 3, 'following')
        self.run(100)
        assert self.bridge.state == BridgeState.FOLLOWING
        assert max(abs(a.velocity) for a in self.bridge.poll().axes) > 0.3
        return stream

    def run_until(self, done: Callable[[], bool], limit: int, what: str) -> int:
        """Periods until done(), at most `limit`."""
        for n in range(limit):
            if done():
                return n
            self.run()
        raise AssertionError(f'not within {limit} periods: {what} ({self.bridge.state}: {self.bridge.reason})')

    def in_state(self, state: BridgeState) -> Callable[[], bool]:
        return lambda: self.bridge.state == state

    def sim_pos(self) -> np.ndarray:
        return np.array([self.bridge.sim_position(n) for n in NAMES])

    def sim_vel(self) -> list[float]:
        return [self.bridge.bus.drive(j.node_id).velocity_counts for j in JOINTS]

    def first(self, state: str) -> int:
        """The first period the bridge reported `state` in."""
        return next(p.k for p in self.history if p.state == state)

    def frames(self) -> list[Frame]:
        """Close the bridge and read its CAN log back."""
        self.bridge.close()
        return read_log(self.cfg.can_log_file)


def read_log(path: str) -> list[Frame]:
    return [Frame(round(m.timestamp * RATE), m.arbitration_id, bytes(m.data), m.is_rx, m.is_error_frame)
            for m in can.LogReader(path)]


def read_log_unclosed(b: CanBridge) -> list[Frame]:
    """The log so far of a bridge still open (its writer flushed)."""
    b._drain_log()  # the native candump writer writes out at each drain
    return read_log(b.cfg.can_log_file)


def cw(f: Frame) -> int:
    return int.from_bytes(f.data[:2], 'little')


def rpdo_counts(f: Frame) -> int:
    return struct.unpack_from('<i', f.data, 2)[0]


def index_at(frames: list[Frame], k: int) -> int:
    """The first frame of period k (or after it)."""
    return next(i for i, f in enumerate(frames) if f.k >= k)


def assert_quick_stop_in_the_next_period(cell: Cell, frames: list[Frame], i: int, delay: int, what: str) -> int:
    """frames[i] made the fault visible (a frame the core read, or the first frame of the period
    whose time check ran out). The next RPDO of BOTH drives after it carries quick stop and the one
    before it enable operation: no period in between. `delay`: 0 when the core read frames[i] at the
    start of its period (the fault acts at once), 1 for a TPDO answer, which the stepped bridge reads
    right after its SYNC and the core acts on at the start of the next period. That period is the
    first the bridge reports FAULT in. Returns it."""
    periods = set()
    for cal in JOINTS:
        rpdo = 0x200 + cal.node_id
        before = next(f for f in reversed(frames[:i]) if f.id == rpdo)
        after = next(f for f in frames[i:] if f.id == rpdo)
        assert cw(before) == ENABLE_OPERATION, (what, cal.name, hex(cw(before)))
        assert cw(after) == QUICK_STOP, (what, cal.name, hex(cw(after)))
        periods.add(after.k)
    assert periods == {frames[i].k + delay}, (what, periods, frames[i])
    (k,) = periods
    assert cell.first('fault') == k, what
    return k


# ---- 1. bring-up on the bus -----------------------------------------------------------------------
def sdo_downloads(frames: list[Frame], node: int) -> list[tuple[int, int, int]]:
    """(index, subindex, value) of each expedited download to `node`, in order, each confirmed."""
    out = []
    for i, f in enumerate(frames):
        if f.id == 0x600 + node and f.data[0] >> 5 == 1:
            n = 4 - ((f.data[0] >> 2) & 3)
            index, sub = struct.unpack_from('<HB', f.data, 1)
            answer = next(g for g in frames[i + 1:] if g.id == 0x580 + node)
            assert answer.data[:4] == bytes([0x60]) + f.data[1:4], (hex(index), answer)
            out.append((index, sub, int.from_bytes(f.data[4:4 + n], 'little')))
    return out


def test_bring_up_sequence_on_the_bus(tmp_path):
    cell = Cell(tmp_path)
    b = cell.bridge
    assert b.state == BridgeState.READY and b.reason == 'drives enabled, holding'
    for cal in JOINTS:
        drive = b.bus.drive(cal.node_id)
        assert state_bits(drive.statusword) == OP_ENABLED and drive.nmt_state == 5
    cell.run(300)  # past the SYNC counter's wrap at 240 and three master heartbeats
    frames = cell.frames()
    ids = [(f.id, f.data) for f in frames]

    def first(frame: tuple[int, bytes]) -> int:
        return ids.index(frame)

    starts = {}
    for cal in JOINTS:
        n = cal.node_id
        reset, bootup, start = first((NMT, bytes([0x81, n]))), first((0x700 + n, b'\x00')), first((NMT, bytes([1, n])))
        first_sdo = first(next(x for x in ids if x[0] == 0x600 + n))
        assert reset < bootup < first_sdo < start
        starts[n] = start
        cpr = abs(cal.counts_per_rad)
        writes = sdo_downloads(frames, n)
        assert writes[:12] == [
            (0x6060, 0, 8), (0x60C2, 1, 2), (0x60C2, 2, 0xFD), (0x1006, 0, 2000), (0x1019, 0, 240),
            (0x6065, 0, round(cpr * 0.2)), (0x6066, 0, 4), (0x605A, 0, 6), (0x6085, 0, round(cpr * 80.0)),
            (0x1017, 0, 100), (0x1016, 1, MASTER_NODE_ID << 16 | 350), (0x6007, 0, 3)]
        mapping = writes[12:]
        # RPDO1 0x1600: controlword then target position; TPDO1 0x1A00: statusword, position actual;
        # TPDO2 0x1A01: velocity actual; COB-IDs enabled again after the mapping, synchronous
        for pdo, com, cob, entries in ((0x1600, 0x1400, 0x200, [0x60400010, 0x607A0020]),
                                       (0x1A00, 0x1800, 0x180, [0x60410010, 0x60640020]),
                                       (0x1A01, 0x1801, 0x280, [0x606C0020])):
            seq = [w for w in mapping if w[0] in (pdo, com)]
            assert seq == [(com, 1, 0x80000000 | cob + n), (com, 2, 1), (pdo, 0, 0),
                           *[(pdo, s + 1, e) for s, e in enumerate(entries)], (pdo, 0, len(entries)), (com, 1, cob + n)]
        readback = first((0x600 + n, bytes([0x40, 0x60, 0x60, 0, 0, 0, 0, 0])))
        assert ids[readback + 1] == (0x580 + n, bytes([0x4F, 0x60, 0x60, 0, 8, 0, 0, 0]))
        assert readback < start
    # node 1 is configured whole before node 2 is reset; both are started after that
    assert first((NMT, bytes([0x81, 2]))) > first((0x581, bytes([0x4F, 0x60, 0x60, 0, 8, 0, 0, 0])))
    assert starts[1] < starts[2]
    syncs = [i for i, (cob, _) in enumerate(ids) if cob == SYNC]
    assert syncs[0] > starts[2]
    counters = [frames[i].data[0] for i in syncs]
    assert counters == [i % 240 + 1 for i in range(len(counters))]
    assert [frames[i].k for i in syncs] == list(range(frames[syncs[0]].k, frames[syncs[0]].k + len(syncs)))
    # the walk to operation enabled on the RPDOs, and the drives' statusword answering it
    for cal in JOINTS:
        n = cal.node_id
        cws = [cw(f) for f in frames if f.id == 0x200 + n]
        assert [c for i, c in enumerate(cws) if i == 0 or c != cws[i - 1]] == [
            DISABLE_VOLTAGE, SHUTDOWN, SWITCH_ON, ENABLE_OPERATION, DISABLE_VOLTAGE]
        sws = [state_bits(int.from_bytes(f.data[:2], 'little')) for f in frames if f.id == 0x180 + n]
        assert [s for i, s in enumerate(sws) if i == 0 or s != sws[i - 1]] == [SOD, RTSO, SWITCHED_ON, OP_ENABLED, SOD]
        # close: disable voltage on the last RPDOs, then NMT stop after the last SYNC
        assert cws[-3:] == [DISABLE_VOLTAGE] * 3
        assert first((NMT, bytes([0x02, n]))) > syncs[-1]
    # this master's heartbeat (the drives consume it, 0x1016): operational, every 100 ms of the clock
    beats = [f for f in frames if f.id == MASTER_HEARTBEAT]
    assert [f.data for f in beats] == [b'\x05'] * len(beats) and len(beats) >= 3
    assert beats[0].k == frames[syncs[0]].k
    assert {b.k - a.k for a, b in itertools.pairwise(beats)} == {50}


# ---- 2. bring-up errors ----------------------------------------------------------------------------
def test_a_missing_drive_names_the_node_and_the_step_and_closes(tmp_path):
    cfg = BridgeConfig(joints=JOINTS, eds=EDS, motor_rate_hz=RATE, bootup_timeout_s=0.2,
                       can_log_file=str(tmp_path / 'can.log'))
    cell = Cell(tmp_path, bus=sim_bus(cfg, SimSpec(), node_ids=(2,)), open_=False, bootup_timeout_s=0.2)
    with pytest.raises(BringUpError, match=r'^crank_ab \(node 1\): NMT reset: no boot-up message within 0.2 s'):
        cell.bridge.open()
    assert cell.bridge.state == BridgeState.CLOSED and cell.bridge._network is None
    frames = read_log(cell.cfg.can_log_file)
    assert (NMT, bytes([0x81, 1])) in [(f.id, f.data) for f in frames]
    assert not any(f.id == 0x701 for f in frames) and not any(f.id == 0x601 for f in frames)
    assert 100 <= frames[-1].k - frames[0].k <= 102  # it waited bootup_timeout_s of the clock, no more


def test_an_sdo_abort_names_the_drive_and_the_step(tmp_path):
    od = od_entries(EDS)
    bus = mc.SimBus([dict(node_id=1, initial_counts=0, od=od),
                     dict(node_id=2, initial_counts=1000, od=[e for e in od if e[0] != 0x6060])])
    cell = Cell(tmp_path, bus=bus, open_=False)
    with pytest.raises(BringUpError, match=r'^crank_fe \(node 2\): modes of operation 0x6060 = 8 \(CSP\): SDO abort'):
        cell.bridge.open()
    assert cell.bridge.state == BridgeState.CLOSED
    frames = read_log(cell.cfg.can_log_file)
    aborts = [f for f in frames if f.id == 0x582 and f.data[0] == 0x80]
    assert [a.data for a in aborts] == [bytes([0x80, 0x60, 0x60, 0]) + struct.pack('<I', 0x06020000)]
    assert not any(f.id == SYNC for f in frames)  # never started


def test_an_sdo_timeout_names_the_drive_and_the_step(tmp_path):
    cell = Cell(tmp_path, open_=False, sdo_timeout_s=0.05)
    cell.bridge.sim('crank_fe', 'silence_sdo', True)
    with pytest.raises(BringUpError, match=r'^crank_fe \(node 2\): modes of operation 0x6060 = 8 \(CSP\): '
                                           r'No SDO response'):
        cell.bridge.open()
    assert cell.bridge.state == BridgeState.CLOSED
    ids = [(f.id, f.data) for f in read_log(cell.cfg.can_log_file)]
    assert ids.index((0x702, b'\x00')) > ids.index((NMT, bytes([0x81, 2])))  # the boot-up still came
    assert not any(cob == 0x582 for cob, _ in ids)


@pytest.mark.parametrize('emcy, message', [
    (False, r'^crank_fe \(node 2\): fault reset: no transition within 0.1 s \(statusword 0x..08, fault\)'),
    (True, r'^enable: in fault: EMCY 0x1000 Generic Error from crank_fe \(node 2\)'),
])
def test_a_drive_fault_before_the_enable_walk_names_the_drive(tmp_path, monkeypatch, emcy, message):
    """crank_fe faults once configured: the walk's fault reset times out (the fault bit alone), or
    its EMCY has faulted the bridge before the walk."""
    cell = Cell(tmp_path, open_=False, state_timeout_s=0.1)
    configure = CanBridge._configure

    def configure_then_fault(self, i, node):
        configure(self, i, node)
        if i == 1:
            self.sim('crank_fe', 'set_fault', True, emcy)
    monkeypatch.setattr(CanBridge, '_configure', configure_then_fault)
    with pytest.raises(BringUpError, match=message):
        cell.bridge.open()
    assert cell.bridge.state == BridgeState.CLOSED


def test_a_recover_walk_timeout_names_the_drive_and_the_transition(tmp_path):
    cell = Cell(tmp_path, state_timeout_s=0.1)
    b = cell.bridge
    b.sim('crank_ab', 'set_fault', True)
    cell.run(3)
    assert b.state == BridgeState.FAULT and 'EMCY 0x1000' in b.reason
    with pytest.raises(BringUpError, match=r'^crank_ab \(node 1\): fault reset: no transition within 0.1 s '
                                           r'\(statusword 0x..08, fault; last EMCY 0x1000'):
        b.recover()
    assert b.state == BridgeState.FAULT
    b.sim('crank_ab', 'set_fault', False)
    assert b.recover() == 'recovered: drives enabled, holding at the actual position'
    assert b.state == BridgeState.READY


# ---- 3. following in CSP ---------------------------------------------------------------------------
def hermite(w: SetpointWindow, t: float) -> np.ndarray:
    """Cubic Hermite position at t from the window's knots (independent of the core's sampler)."""
    k = int(np.searchsorted(w.t, t, side='right')) - 1
    h = w.t[k + 1] - w.t[k]
    s = (t - w.t[k]) / h
    return ((2 * s**3 - 3 * s**2 + 1) * w.pos[k] + (s**3 - 2 * s**2 + s) * h * w.vel[k]
            + (-2 * s**3 + 3 * s**2) * w.pos[k + 1] + (s**3 - s**2) * h * w.vel[k + 1])


@pytest.mark.parametrize('lag_s', [0.004, 0.02])
def test_csp_following_in_calibrated_units_through_the_lag(tmp_path, lag_s):
    cell = Cell(tmp_path, sim=SimSpec(lag_s=lag_s, initial_rad=(0.3, -0.2)))
    b = cell.bridge
    assert b.positions() == pytest.approx([0.3, -0.2], abs=1e-3)
    stream = cell.start_stream()
    vmax = stream.a * stream.w
    worst = 0.0
    for _ in range(400):
        cell.run()
        assert b.state == BridgeState.FOLLOWING
        target = hermite(cell.windows[cell.history[-1].tag], cell.k * PERIOD)
        actual = cell.sim_pos()
        # a first-order lag behind a target moving at up to vmax, the target a period ahead
        worst = max(worst, float(np.max(np.abs(actual - target))))
        assert np.all(np.abs(actual - target) <= vmax * (lag_s + PERIOD) + 1e-3), (actual, target)
        # the TPDO feedback is the drive's position in whole counts
        cpr = np.array([abs(j.counts_per_rad) for j in JOINTS])
        assert np.all(np.abs(np.array(b.positions()) - actual) <= 0.5 / cpr + 1e-12)
    assert worst > 0.5 * vmax * lag_s  # the lag is seen at all
    assert b.snapshot()['refused'] == 0
    frames = cell.frames()
    following = {p.k: p.tag for p in cell.history}
    checked = 0
    for cal in JOINTS:
        for f in frames:
            if f.id == 0x200 + cal.node_id and f.k in following:
                w = cell.windows[following[f.k]]
                t_sync = f.k * PERIOD_NS * 1e-9
                sample = w.sample(t_sync)
                assert sample is not None and w.t[0] < t_sync < w.t[1]  # between knots: the Hermite
                j = JOINTS.index(cal)
                assert rpdo_counts(f) == cal.to_counts(float(sample[0][j])), (f, cal.name)
                assert sample[0][j] == pytest.approx(hermite(w, t_sync)[j], abs=1e-9)
                checked += 1
    assert checked == 2 * 400


# ---- 4. the fault matrix ---------------------------------------------------------------------------
AXIS_FAULTS = ['emcy', 'statusword', 'heartbeat', 'tpdo', 'following']
BUS_FAULTS = ['error_frame', 'send_failure', 'stream_loss', 'watchdog']
REASON = {'emcy': ['EMCY 0x1000', 'quick stop on both axes'], 'statusword': ['reports a fault (statusword'],
          'heartbeat': ['heartbeat timeout'], 'tpdo': ['TPDO silence'], 'following': ['following error'],
          'error_frame': ['error frame'], 'send_failure': ['CAN send failure', 'transmit buffer full'],
          'stream_loss': ['starved while moving'], 'watchdog': ['watchdog', 'quick stop on both axes']}
LASTING = {'emcy': 'fault reset: no transition within', 'statusword': 'fault reset: no transition within',
           'heartbeat': 'still no heartbeat', 'tpdo': 'still no TPDO'}


def inject(cell: Cell, kind: str, joint: str | None) -> Callable[[], None]:
    """Inject the fault; returns what clears its cause."""
    sim = cell.bridge.sim
    drive_faults = {  # injection, and what clears it
        'emcy': (('set_fault', True), ('set_fault', False)),
        'statusword': (('set_fault', True, False), ('set_fault', False)),  # the bit alone: an EMCY lost
        'heartbeat': (('drop_heartbeat', True), ('drop_heartbeat', False)),
        'tpdo': (('silence_tpdo', True), ('silence_tpdo', False)),
        'following': (('set_lag', 5.0), ('set_lag', 0.004)),  # the motor no longer keeps up
    }
    if kind in drive_faults:
        on, off = drive_faults[kind]
        sim(joint, *on)
        return lambda: sim(joint, *off)
    if kind == 'error_frame':
        sim('', 'error_frame')
    elif kind == 'send_failure':
        sim('', 'fail_sends', 1, 'transmit buffer full')
    else:  # stream loss, watchdog: the stream stops while the cranks move
        cell.stream = None
    return lambda: None


def fault_frame(cell: Cell, frames: list[Frame], kind: str, joint: str | None, k0: int, tag0: int) -> tuple[int, int]:
    """The frame (index) that made the fault visible, as the core defines it, and the delay of its
    action (see assert_quick_stop_in_the_next_period). k0, tag0: the period the fault was injected
    after, the last window submitted before."""
    cfg = cell.cfg
    cal = next((j for j in JOINTS if j.name == joint), None)
    nid = cal.node_id if cal else 0
    late = [(i, f) for i, f in enumerate(frames) if f.k > k0]
    if kind == 'emcy':  # taken at the next period's start, read in it
        return next(i for i, f in late if f.id == 0x80 + nid and f.data[:2] != b'\0\0'), 0
    if kind == 'statusword':  # the first TPDO1 with the fault bit
        return next(i for i, f in late if f.id == 0x180 + nid and f.data[0] & 0x08), 1
    if kind == 'heartbeat':  # the first period more than heartbeat_timeout_s after the last heartbeat
        last = max(f.k for f in frames if f.id == 0x700 + nid and f.k <= k0)
        return index_at(frames, last + round(cfg.heartbeat_timeout_s * 1e9) // PERIOD_NS + 1), 0
    if kind == 'tpdo':  # the SYNC that makes the count of SYNCs without a TPDO1 pass the limit
        last = max(i for i, f in enumerate(frames) if f.id == 0x180 + nid and f.k <= k0 + 1)
        syncs = [i for i, f in enumerate(frames[last:], last) if f.id == SYNC]
        return syncs[max(2, round(cfg.feedback_timeout_s / cfg.period))], 1
    if kind == 'following':
        # As the core checks it at the start of each period: the target it sent last against the
        # newest TPDO1 position (the bus carries whole counts, the core its unrounded target); or
        # the drive's own following-error EMCY, whichever comes first.
        assert cal is not None
        target = None
        for i, f in late:
            if f.id == 0x80 + nid:
                return i, 0
            if f.id == 0x200 + nid:
                target = cal.to_rad(rpdo_counts(f))
            elif f.id == 0x180 + nid and target is not None:
                actual = cal.to_rad(struct.unpack_from('<i', f.data, 2)[0])
                if abs(target - actual) > cfg.following_error_limit - 0.5 / abs(cal.counts_per_rad):
                    return i, 1
        raise AssertionError('no following error in the log')
    if kind == 'error_frame':
        return next(i for i, f in late if f.error), 0
    if kind == 'send_failure':  # the period whose first send failed has no RPDO nor SYNC
        sync_ks = {f.k for _, f in late if f.id == SYNC}
        missing = next(k for k in range(k0 + 1, k0 + 10) if k not in sync_ks)
        return index_at(frames, missing + 1), 0
    if kind == 'stream_loss':  # the look-ahead's end plus the grace passed at this SYNC
        end = cell.windows[tag0].end
        k = next(k for k in range(k0, k0 + 1000) if k * PERIOD_NS * 1e-9 - end > cfg.starve_grace_s)
        return index_at(frames, k), 0
    if kind == 'watchdog':  # no fresh window for watchdog_s since the last one was taken
        taken = next(p.k for p in cell.history if p.tag == tag0)
        return index_at(frames, taken + round(cfg.watchdog_s * 1e9) // PERIOD_NS + 1), 0
    raise AssertionError(kind)


def assert_both_come_to_rest_and_hold(cell: Cell) -> None:
    """Both drives ramp to rest, and nothing moves while the stream goes on."""
    cell.run_until(lambda: cell.sim_vel() == [0.0, 0.0], 200, 'both drives at rest')
    held = cell.sim_pos()
    cell.run(100)
    assert np.array_equal(cell.sim_pos(), held)
    assert cell.bridge.state == BridgeState.FAULT


@pytest.mark.parametrize('kind, joint', [(k, j) for k in AXIS_FAULTS for j in NAMES] + [(k, None) for k in BUS_FAULTS])
def test_a_fault_quick_stops_both_in_the_next_period_until_recover(tmp_path, kind, joint):
    cell = Cell(tmp_path)
    b = cell.bridge
    stream = cell.follow_at_speed(points=101 if kind == 'watchdog' else 11)  # watchdog: a look-ahead past it
    k0, tag0 = cell.k, cell.tag
    clear = inject(cell, kind, joint)
    cell.run_until(cell.in_state(BridgeState.FAULT), 300, kind)
    for w in REASON[kind] + ([joint] if joint else []):
        assert w in b.reason, b.reason
    assert b.reason.endswith('quick stop on both axes')
    assert_both_come_to_rest_and_hold(cell)
    if kind in LASTING:  # refused while the cause lasts
        with pytest.raises(BringUpError, match=LASTING[kind]):
            b.recover()
        assert b.state == BridgeState.FAULT
    clear()
    assert b.recover() == 'recovered: drives enabled, holding at the actual position'
    assert b.state == BridgeState.READY
    # the old stream goes on elsewhere: not taken up; a stream restarting at the feedback is
    cell.stream = stream
    cell.run(5)
    assert b.state == BridgeState.READY and 'from the actual position' in b.poll().waiting
    cell.start_stream()
    cell.run_until(cell.in_state(BridgeState.FOLLOWING), 2, 'following after recover')
    before = cell.sim_pos()
    cell.run(150)
    assert b.state == BridgeState.FOLLOWING and np.all(np.abs(cell.sim_pos() - before) > 0.05)
    frames = cell.frames()
    i, delay = fault_frame(cell, frames, kind, joint, k0, tag0)
    k = assert_quick_stop_in_the_next_period(cell, frames, i, delay, f'{kind} on {joint}')
    # quick stop until the recovery's walk, the targets at the newest fed-back positions (no jump
    # after it; in its first period a starved stream's target is still its last, which the drives
    # ignore in quick stop)
    for cal in JOINTS:
        feedback, stopped = None, 0
        for f in frames:
            if f.id == 0x180 + cal.node_id:
                feedback = struct.unpack_from('<i', f.data, 2)[0]
            elif f.id == 0x200 + cal.node_id and f.k >= k:
                if cw(f) != QUICK_STOP:
                    break
                assert rpdo_counts(f) == feedback or f.k == k, (cal.name, f)
                stopped += 1
        assert stopped > 100


# ---- 5. the watchdog at rest -------------------------------------------------------------------------
def test_the_watchdog_at_rest_holds_and_the_stream_is_followed_again(tmp_path):
    cell = Cell(tmp_path)
    b = cell.bridge
    cell.start_stream(amplitude=0.0)  # standing still
    cell.run_until(cell.in_state(BridgeState.FOLLOWING), 2, 'following')
    cell.run(20)
    cell.stream = None
    taken = next(p.k for p in cell.history if p.tag == cell.tag)
    cell.run_until(cell.in_state(BridgeState.READY), 100, 'watchdog hold')
    assert cell.k == taken + 51  # more than watchdog_s (0.1 s) since the last window was taken
    assert 'watchdog' in b.reason and 'at rest' in b.reason
    held = cell.sim_pos()
    cell.run(50)
    assert b.state == BridgeState.READY and np.array_equal(cell.sim_pos(), held)
    cell.start_stream()
    cell.run_until(cell.in_state(BridgeState.FOLLOWING), 2, 'following again')
    cell.run(150)
    assert np.all(np.abs(cell.sim_pos() - held) > 0.05)
    frames = cell.frames()
    last = cell.history[-1].k  # then close() quick-stops the moving cranks
    assert not any(f.id in (0x201, 0x202) and cw(f) == QUICK_STOP for f in frames if f.k <= last)
    assert 'fault' not in {p.state for p in cell.history}


# ---- 6. refusals never reach the bus -------------------------------------------------------------------
def test_refused_windows_never_reach_the_bus(tmp_path):
    cell = Cell(tmp_path, limits=JointLimits(position_min=(-2.0, -2.0), position_max=(2.0, 2.0)))
    b = cell.bridge
    stream = cell.start_stream()
    cell.run_until(cell.in_state(BridgeState.FOLLOWING), 2, 'following')
    cell.run(60)
    bad: set[int] = set()

    def refused(window: SetpointWindow, words: str, at_submit: bool) -> None:
        n = b.snapshot(False)['refused']
        why = cell.submit(window)
        bad.add(cell.tag)
        assert (words in why) if at_submit else why == '', why
        cell.stream = None
        cell.run()  # the core takes it (or not) in this period; the window in force goes on
        cell.stream = stream
        s = b.poll()
        assert s.refused == n + 1 and words in s.last_refusal, s.last_refusal
        assert s.state is mc.State.FOLLOWING and s.following_tag not in bad
        cell.run(3)

    def now() -> SetpointWindow:
        return stream.window(cell.stamp())

    w = now()
    refused(SetpointWindow(w.t, w.pos + [0.05, 0.0], w.vel, w.acc), 'crank_ab jumps', False)
    w = now()
    refused(SetpointWindow(w.t - 1.0, w.pos, w.vel, w.acc), 'out of order', False)
    refused(stream.window(cell.stamp() + 3 * PERIOD), 'from the future', False)
    w = now()
    refused(SetpointWindow(w.t, w.pos, w.vel * 20, w.acc), 'crank_ab velocity', True)
    refused(SetpointWindow(w.t, w.pos, w.vel, w.acc + 50.0), 'crank_ab acceleration', True)
    refused(SetpointWindow(w.t, w.pos + [0.0, 3.0], w.vel, w.acc), 'crank_fe position', True)
    refused(SetpointWindow(w.t, w.pos * np.nan, w.vel, w.acc), 'non-finite positions', True)
    # stale: newer than the window in force, but its look-ahead ended before this SYNC
    cell.stream = None
    cell.run(3)
    cell.stream = stream
    refused(stream.at(cell.stamp() - np.array([2.0, 1.5]) * PERIOD), 'stale', False)
    cell.run(20)
    assert b.snapshot()['refused'] == 8
    frames = cell.frames()
    assert not bad & {p.tag for p in cell.history}
    for cal in JOINTS:
        j = JOINTS.index(cal)
        for f in frames:
            if f.id == 0x200 + cal.node_id and cell.first('following') < f.k <= cell.history[-1].k:
                assert cw(f) == ENABLE_OPERATION
                assert abs(cal.to_rad(rpdo_counts(f)) - stream.at(np.array([f.k * PERIOD])).pos[0, j]) < 1e-3


# ---- 7. the CAN log ---------------------------------------------------------------------------------
def test_every_frame_sent_and_received_is_in_the_log_in_order(tmp_path):
    cell = Cell(tmp_path)
    cell.start_stream()
    cell.run(200)
    cell.bridge.sim('crank_fe', 'set_fault', True)
    cell.run(20)
    frames = cell.frames()
    s = cell.bridge.snapshot(False)
    assert len(frames) == s['frames'] and s['log_dropped'] == 0
    assert [f.k for f in frames] == sorted(f.k for f in frames)
    assert sum(f.id == SYNC for f in frames) == s['syncs']
    for cal, a in zip(JOINTS, s['axes'], strict=True):
        assert sum(f.id == 0x180 + cal.node_id for f in frames) == a['tpdos']
        assert sum(f.id == 0x80 + cal.node_id for f in frames) == (1 if cal.name == 'crank_fe' else 0)
    assert all(not f.rx for f in frames if f.id in (NMT, SYNC, 0x201, 0x202, 0x601, 0x602, MASTER_HEARTBEAT))
    assert all(f.rx for f in frames if f.id in (0x181, 0x182, 0x281, 0x282, 0x581, 0x582, 0x701, 0x702, 0x82))
    # each period: both RPDOs, then the SYNC, then the answers to it
    syncs = [i for i, f in enumerate(frames) if f.id == SYNC]
    for i, nxt in itertools.pairwise(syncs):
        assert [f.id for f in frames[i - 2:i]] == [0x201, 0x202]
        assert {f.id for f in frames[i + 1:nxt] if f.k == frames[i].k} >= {0x181, 0x182, 0x281, 0x282}


@pytest.mark.parametrize('log', ['can.log', 'can.asc'])
def test_a_full_log_ring_is_written_as_frames_lost(tmp_path, log):
    cell = Cell(tmp_path, log=log)
    b = cell.bridge
    for _ in range(3000):  # no drain between periods: the ring fills
        b.clock.now_ns += PERIOD_NS
        b.core.step(b.clock.now_ns, b.clock.now_ns)
    b._dispatch()
    dropped = b.snapshot(False)['log_dropped']
    assert dropped > 0
    b._drain_log()
    cell.run(10)
    frames = cell.frames()
    s = b.snapshot(False)
    assert s['log_dropped'] == dropped and len(frames) + dropped == s['frames']
    text = f'fivebar motor core: {dropped} frames lost from this log (ring full)'
    if log.endswith('.log'):
        note = Path(str(tmp_path / log) + '.lost').read_text().splitlines()
        assert len(note) == 1 and note[0].endswith(text)
        stamp = float(note[0].split()[0])
        assert 1.0 < stamp <= frames[-1].k * PERIOD  # in the log's time base
    else:
        lines = [ln for ln in (tmp_path / log).read_text().splitlines() if 'frames lost' in ln]
        assert len(lines) == 1 and lines[0].endswith(text)
        assert 0.0 <= float(lines[0].split()[0]) <= (frames[-1].k - frames[0].k) * PERIOD  # relative, as the frames


# ---- 8. the drives stop on their own when the master dies ------------------------------------------
def test_the_drives_quick_stop_on_their_own_when_the_master_dies(tmp_path):
    cell = Cell(tmp_path)
    b = cell.bridge
    cell.start_stream()
    cell.run_until(cell.in_state(BridgeState.FOLLOWING), 2, 'following')
    cell.run(150)
    bus = b.bus
    drives = [bus.drive(j.node_id) for j in JOINTS]
    assert all(abs(d.velocity_counts) > 100 for d in drives)
    b._drain_log()
    last_beat = max(f.k for f in read_log_unclosed(b) if f.id == MASTER_HEARTBEAT)
    # the can_bridge_node process is killed: no SYNC, no RPDO, no heartbeat; the bus time goes on
    t = b.clock.now_ns
    emcys = []
    while not emcys:
        t += PERIOD_NS
        bus.advance(t)
        emcys = [f for f in iter(bus.recv, None) if f[1] in (0x81, 0x82)]
        assert all(state_bits(d.statusword) == OP_ENABLED for d in drives) or emcys
        assert t - last_beat * PERIOD_NS <= 400 * 1_000_000
    # at the first advance past the consumer time 0x1016 (heartbeat_timeout_s)
    assert (t - last_beat * PERIOD_NS) // PERIOD_NS == round(cell.cfg.heartbeat_timeout_s / PERIOD) + 1
    assert sorted((f[1], f[3]) for f in emcys) == [(0x81, bytes([0x30, 0x81, 0x10, 0, 0, 0, 0, 0])),
                                                   (0x82, bytes([0x30, 0x81, 0x10, 0, 0, 0, 0, 0]))]
    assert [state_bits(d.statusword) for d in drives] == [QUICK_STOP_ACTIVE] * 2
    # the drives ramp down on their own clock at 0x6085 (the sim moves at SYNCs: sent here for it)
    v0 = [abs(d.velocity_counts) for d in drives]
    n = 0
    while any(d.velocity_counts for d in drives):
        t += PERIOD_NS
        bus.advance(t)
        assert bus.send(SYNC, b'')
        n += 1
        for d, v, cal in zip(drives, v0, JOINTS, strict=True):
            dec = abs(cal.counts_per_rad) * cell.cfg.quick_stop_deceleration
            assert abs(d.velocity_counts) == pytest.approx(max(v - n * dec * PERIOD, 0.0), abs=1e-6 * dec)
        assert n < 100
    held = cell.sim_pos()
    for _ in range(20):
        t += PERIOD_NS
        bus.advance(t)
        bus.send(SYNC, b'')
    assert np.array_equal(cell.sim_pos(), held)
    assert [state_bits(d.statusword) for d in drives] == [QUICK_STOP_ACTIVE] * 2
    b.close()
    assert b.state == BridgeState.CLOSED


# ---- 9. the restart protocol ---------------------------------------------------------------------------
def test_after_recover_only_a_stream_from_the_actual_positions_is_taken_up(tmp_path):
    cell = Cell(tmp_path)
    b = cell.bridge
    cell.start_stream()
    cell.run_until(cell.in_state(BridgeState.FOLLOWING), 2, 'following')
    cell.run(100)
    b.sim('crank_ab', 'error_frame')
    cell.run_until(cell.in_state(BridgeState.FAULT), 2, 'fault')
    cell.stream = None
    cell.run_until(lambda: cell.sim_vel() == [0.0, 0.0], 200, 'rest')
    b.recover()
    assert b.state == BridgeState.READY
    here = np.array(b.positions())
    tol = cell.cfg.rearm_tolerance
    for off, taken in (([1.5 * tol, 0.0], False), ([0.0, -1.2 * tol], False), ([0.8 * tol, -0.8 * tol], True)):
        cell.start_stream(here + off)
        cell.run(3)
        if not taken:
            assert b.state == BridgeState.READY
            assert f'stream is {max(abs(o) for o in off):.4f} rad from the actual position' in b.poll().waiting
    assert b.state == BridgeState.FOLLOWING
    cell.run(100)
    assert np.all(np.abs(cell.sim_pos() - here) > 0.05)


# ---- the lifecycle's deactivate and activate ------------------------------------------------------
def test_disable_stops_and_disables_both_and_enable_follows_again(tmp_path):
    """disable() while following (can_bridge_node's deactivate): quick stop on both drives, then
    disable voltage, with SYNC and the master's heartbeat going on (INIT, cyclic); enable()
    (activate) walks both to READY again, and a stream from the actual positions is followed."""
    cell = Cell(tmp_path)
    b = cell.bridge
    cell.follow_at_speed()
    k0 = cell.k
    cell.stream = None
    assert b.disable() == 'disabled'
    assert b.state == BridgeState.INIT
    syncs = b.poll().syncs
    cell.run(20)
    s = b.poll()
    assert s.cyclic and s.syncs == syncs + 20
    assert all(a.cia402_state == mc.DriveState.SWITCH_ON_DISABLED for a in s.axes), [a.cia402_state for a in s.axes]
    assert b.disable() == 'already disabled'
    b.enable()
    assert b.state == BridgeState.READY
    cell.start_stream()
    cell.run_until(cell.in_state(BridgeState.FOLLOWING), 3, 'following after enable')
    before = cell.sim_pos()
    cell.run(150)
    assert b.state == BridgeState.FOLLOWING and np.all(np.abs(cell.sim_pos() - before) > 0.05)
    frames = cell.frames()
    for cal in JOINTS:  # each drive's controlwords: quick stop from the period after disable(), disabled, the walk
        rpdos = [f for f in frames if f.id == 0x200 + cal.node_id]
        assert cw([f for f in rpdos if f.k <= k0][-1]) == ENABLE_OPERATION, cal.name
        cws = [cw(f) for f in rpdos if f.k > k0]
        dv = cws.index(DISABLE_VOLTAGE)
        assert dv > 0 and set(cws[:dv]) == {QUICK_STOP}, (cal.name, cws[:dv + 1])
        # disabled only at rest: the drive's last velocity (TPDO2) before the first disable voltage
        k_dv = [f for f in rpdos if f.k > k0][dv].k
        vel = [f for f in frames if f.id == 0x280 + cal.node_id and f.k <= k_dv][-1]
        assert abs(struct.unpack_from('<i', vel.data, 0)[0] / cal.counts_per_rad) < 0.05, cal.name
        walk = cws[dv:]
        assert walk.index(SHUTDOWN) < walk.index(SWITCH_ON) < walk.index(ENABLE_OPERATION), cal.name
        assert set(walk[:walk.index(SHUTDOWN)]) == {DISABLE_VOLTAGE}, cal.name


def test_disable_is_refused_in_fault_and_closed(tmp_path):
    cell = Cell(tmp_path)
    b = cell.bridge
    ok, _ = b.sim('crank_fe', 'set_fault', True)
    assert ok
    cell.run_until(cell.in_state(BridgeState.FAULT), 50, 'fault')
    with pytest.raises(BringUpError, match=r'disable: fault: .*crank_fe'):
        b.disable()
    assert b.state == BridgeState.FAULT
    b.close()
    with pytest.raises(BringUpError, match='disable: closed'):
        b.disable()


def test_a_fault_during_disable_ends_it_failed_and_stands(tmp_path):
    """A drive fault while disable() waits for the cranks to stop: the disable fails with the
    fault's reason, and the bridge stays in FAULT (recover, not enable, brings it back)."""
    cell = Cell(tmp_path)
    b = cell.bridge
    cell.follow_at_speed()
    cell.stream = None
    ok, _ = b.sim('crank_fe', 'set_fault', True)
    assert ok
    with pytest.raises(BringUpError, match='crank_fe'):
        b.disable()
    assert b.state == BridgeState.FAULT and 'crank_fe' in b.reason
    cell.run(20)
    assert b.state == BridgeState.FAULT
    b.sim('crank_fe', 'set_fault', False)
    assert b.recover().startswith('recovered')
    assert b.state == BridgeState.READY
