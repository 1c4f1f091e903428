"""The CAN bridge and the simulated drives on python-can's virtual bus, in this process.

Bring-up sequence and its errors, following in CSP, each fault on each axis, recovery, and
unsafe setpoints, read back from the bus and the CAN log.
"""

import threading
import time
from pathlib import Path

import can
import canopen
import numpy as np
import pytest

from fivebar_packing.canbus.bridge import BridgeConfig, BridgeState, BringUpError, CanBridge
from fivebar_packing.canbus.sim_drive import SimulatedDrives
from fivebar_packing.core.cia402 import Command, DriveState, StateMachine
from fivebar_packing.core.drive import JointCalibration, SetpointWindow

EDS = Path(__file__).resolve().parents[1] / 'config' / 'hybrid_servo.eds'
JOINTS = (JointCalibration('crank_ab', 1, counts_per_rev=10000, gear_ratio=2.0),
          JointCalibration('crank_fe', 2, counts_per_rev=4096, direction=-1, zero_offset=1000))
RATE = 250  # Hz: in a test process beside pytest a lower rate keeps timing slack


def wait_until(cond, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.005)
    raise AssertionError(f'timed out after {timeout} s: {what}')


class Streamer:
    """Setpoint windows like trajectory_node's, at the motor rate, on a thread: a sine around
    `start` that begins at rest-position `start` (the way a restart from feedback begins)."""

    def __init__(self, bridge, start, amplitude=0.3, omega=2.0, lookahead=10):
        self.bridge, self.start, self.a, self.w, self.n = bridge, np.asarray(start, float), amplitude, omega, lookahead
        self.t0 = time.time()
        self.running = True
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def window(self, t):
        ts = t + np.arange(self.n + 1) / RATE
        s = np.sin(self.w * (ts - self.t0))[:, None] * np.array([1.0, -1.0])
        c = np.cos(self.w * (ts - self.t0))[:, None] * np.array([1.0, -1.0])
        return SetpointWindow(ts, self.start + self.a * s, self.a * self.w * c, -self.a * self.w**2 * s)

    def _run(self):
        while self.running:
            self.last_submit = time.time()
            self.bridge.submit(self.window(self.last_submit))
            time.sleep(1.0 / RATE)

    def stop(self):
        self.running = False
        self.thread.join(1.0)


@pytest.fixture
def channel(request):
    return f'test_{request.node.name}'


def make(channel, tmp_path=None, drives=True, **cfg):
    sim = SimulatedDrives(channel, EDS, JOINTS, lag_s=0.004) if drives else None
    log = str(tmp_path / 'can.log') if tmp_path is not None else ''
    bridge = CanBridge(BridgeConfig(joints=JOINTS, eds=EDS, channel=channel, motor_rate_hz=RATE, can_log_file=log,
                                    **cfg))
    return bridge, sim


@pytest.fixture
def running(channel, tmp_path):
    bridge, sim = make(channel, tmp_path)
    bridge.open()
    streamer = Streamer(bridge, [a.position for a in bridge.axes])
    wait_until(lambda: bridge.state == BridgeState.FOLLOWING, 2.0, 'following')
    time.sleep(0.3)
    yield bridge, sim, streamer
    streamer.stop()
    bridge.close()
    sim.close()


def test_bring_up_sequence_on_the_bus(channel, tmp_path):
    bridge, sim = make(channel, tmp_path)
    bridge.open()
    assert bridge.state == BridgeState.READY
    assert all(a.state == DriveState.OPERATION_ENABLED for a in bridge.axes)
    assert all(d.sm.state == DriveState.OPERATION_ENABLED and d.node.data_store[0x6060][0] == b'\x08'
               for d in sim.drives.values())
    time.sleep(0.1)
    bridge.close()
    sim.close()
    frames = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(tmp_path / 'can.log')]

    def first(frame):
        return frames.index(frame)

    for node in (1, 2):
        reset, start = first((0x000, bytes([0x81, node]))), first((0x000, bytes([0x01, node])))
        bootup = first((0x700 + node, b'\x00'))
        csp = first((0x600 + node, bytes([0x2F, 0x60, 0x60, 0x00, 0x08, 0, 0, 0])))
        period = first((0x600 + node, bytes([0x2F, 0xC2, 0x60, 0x01, 1000 // RATE, 0, 0, 0])))
        assert reset < bootup < csp < start and period < start
        # RPDO1 mapping 0x1600: controlword then target position
        assert (0x600 + node, bytes([0x23, 0x00, 0x16, 0x01, 0x10, 0x00, 0x40, 0x60])) in frames
        assert (0x600 + node, bytes([0x23, 0x00, 0x16, 0x02, 0x20, 0x00, 0x7A, 0x60])) in frames
    sync = [i for i, (cob, _) in enumerate(frames) if cob == 0x80]
    assert sync[0] > first((0x000, bytes([0x01, 2])))
    counters = [frames[i][1][0] for i in sync]
    assert counters[:3] == [1, 2, 3] and max(counters) <= 240
    # the walk to operation enabled through the RPDO controlword: 0x06, 0x07, 0x0F
    cws = [int.from_bytes(d[:2], 'little') for cob, d in frames if cob == 0x201]
    walk = [c for i, c in enumerate(cws) if i == 0 or c != cws[i - 1]]
    assert walk[:4] == [Command.DISABLE_VOLTAGE, Command.SHUTDOWN, Command.SWITCH_ON, Command.ENABLE_OPERATION]
    # shutdown: drives disabled, then NMT stop for both
    assert cws[-1] == Command.DISABLE_VOLTAGE
    assert frames.index((0x000, bytes([0x02, 1]))) > sync[-1]
    assert (0x000, bytes([0x02, 2])) in frames


def test_missing_drive_names_the_node_and_closes_the_bus(channel):
    net = canopen.Network()
    net.connect(interface='virtual', channel=channel)
    net.create_node(1, str(EDS))  # only crank_ab answers (an SDO server, no NMT boot-up)
    bridge, _ = make(channel, drives=False, bootup_timeout_s=0.2)
    with pytest.raises(BringUpError, match=r'crank_ab \(node 1\): NMT reset: no boot-up message'):
        bridge.open()
    assert bridge.state == BridgeState.CLOSED and bridge._network.bus is None
    net.disconnect()


def test_sdo_abort_names_the_step(channel):
    bridge, sim = make(channel)

    def refuse_csp(index, subindex, od, data):
        if index == 0x6060:
            raise canopen.SdoAbortedError(0x06090030)  # value range exceeded
    sim['crank_fe'].node.add_write_callback(refuse_csp)
    with pytest.raises(BringUpError, match=r'crank_fe \(node 2\): modes of operation 0x6060 = 8 \(CSP\): SDO abort'):
        bridge.open()
    assert bridge.state == BridgeState.CLOSED
    sim.close()


def test_sdo_timeout_names_the_step(channel):
    bridge, sim = make(channel, sdo_timeout_s=0.1)
    node = sim['crank_fe'].node
    sim.network.unsubscribe(node.sdo.rx_cobid, node.sdo.on_request)  # the drive stops answering SDO
    with pytest.raises(BringUpError, match=r'crank_fe \(node 2\): modes of operation .*SDO response'):
        bridge.open()
    sim.close()


def test_enable_walk_timeout_names_the_transition(channel, monkeypatch):
    bridge, sim = make(channel, state_timeout_s=0.2)
    monkeypatch.setattr(StateMachine, 'controlword', lambda self, cw: None)  # drives that never leave SOD
    with pytest.raises(BringUpError, match=r'crank_ab \(node 1\): shutdown: no transition within 0.2 s'):
        bridge.open()
    sim.close()


def test_csp_following_with_units_and_lag(running):
    bridge, sim, _ = running
    for axis in bridge.axes:
        drive = sim.drives[axis.cal.name]
        # the drive's target is the bridge's target in counts, one period older at most
        assert abs(drive.target - axis.cal.to_counts(axis.target)) <= abs(axis.cal.counts_per_rad) * 0.6 / RATE + 1
        actual = drive.position_rad(axis.cal)
        # a first-order lag of 4 ms at up to 0.6 rad/s, plus a period of transport
        assert abs(actual - axis.target) < 0.6 * (0.004 + 3.0 / RATE) + 1e-3
        assert axis.position == pytest.approx(actual, abs=0.6 * 3.0 / RATE + 1e-3)
    assert bridge.refused == 0 and bridge.stats.error_frames == 0


def _inject(kind, sim, bridge, joint):
    drive = sim[joint] if joint else None
    if kind == 'emcy':
        drive.set_fault(True)
        return lambda: drive.set_fault(False), ('EMCY', joint)
    if kind == 'statusword':
        drive.set_fault(True, emcy=False)  # the fault bit alone: an EMCY lost on the bus
        return lambda: drive.set_fault(False), ('reports a fault (statusword', joint)
    if kind == 'heartbeat':
        drive.drop_heartbeat(True)
        return lambda: drive.drop_heartbeat(False), ('heartbeat timeout', joint)
    if kind == 'tpdo':
        drive.silence_tpdo(True)
        return lambda: drive.silence_tpdo(False), ('TPDO silence', joint)
    if kind == 'following':
        lag = drive.lag_s
        drive.lag_s = 5.0  # the motor no longer keeps up
        return lambda: setattr(drive, 'lag_s', lag), ('following error', joint)
    raise AssertionError(kind)


def _assert_stops_both_and_holds(bridge, sim, reason_words):
    wait_until(lambda: bridge.state == BridgeState.FAULT, 2.0, 'fault')
    for w in reason_words:
        assert w in bridge.reason, bridge.reason
    wait_until(lambda: all(d.vel == 0.0 for d in sim.drives.values()), 2.0, 'both axes at rest')
    held = {n: d.pos for n, d in sim.drives.items()}
    time.sleep(0.2)  # the stream goes on; nothing moves until recover
    assert {n: d.pos for n, d in sim.drives.items()} == held


QUICK_STOP_RPDO = Command.QUICK_STOP.to_bytes(2, 'little')


def _fault_time(frames, kind, cal, t_inject, cfg):
    """When the fault became visible on the bus (log clock), by the bridge's own definition."""
    nid = cal.node_id
    after = [m for m in frames if m.timestamp >= t_inject]
    if kind == 'emcy':
        return next(m.timestamp for m in after if m.arbitration_id == 0x80 + nid)
    if kind == 'statusword':
        return next(m.timestamp for m in after if m.arbitration_id == 0x180 + nid and m.data[0] & 0x08)
    if kind == 'heartbeat':
        last = max(m.timestamp for m in frames if m.arbitration_id == 0x700 + nid and m.timestamp < t_inject + 0.2)
        return last + cfg.heartbeat_timeout_s
    if kind == 'tpdo':  # the SYNC at which the count of SYNCs without TPDO1 passes the limit
        last = max(m.timestamp for m in frames if m.arbitration_id == 0x180 + nid and m.timestamp < t_inject + 0.1)
        syncs = [m.timestamp for m in frames if m.arbitration_id == 0x80 and m.timestamp > last]
        return syncs[max(2, round(cfg.feedback_timeout_s / cfg.period))]
    if kind == 'following':
        # As the bridge checks it at the start of each period: the target it sent last against the
        # newest TPDO1 position; the fault is visible from that TPDO1 on. Or the drive's own
        # following-error EMCY (0x8611, window 0x6065 = the same limit), whichever comes first.
        target, tpdo = None, None
        for m in after:
            if m.arbitration_id == 0x80 + nid:
                return m.timestamp
            if m.arbitration_id == 0x180 + nid:
                tpdo = m
            elif m.arbitration_id == 0x200 + nid:
                if target is not None and tpdo is not None:
                    actual = cal.to_rad(int.from_bytes(bytes(tpdo.data[2:6]), 'little', signed=True), near=target)
                    # the bus carries whole counts (the target rounded by at most half of one), the
                    # bridge compares its unrounded target
                    if abs(target - actual) > cfg.following_error_limit - 0.5 / abs(cal.counts_per_rad):
                        return tpdo.timestamp
                target = cal.to_rad(int.from_bytes(bytes(m.data[2:6]), 'little', signed=True))
    raise AssertionError(f'no {kind} fault visible in the log')


def _assert_both_stopped_within_two_periods(bridge, t_fault, what):
    """Both drives get the quick-stop controlword within 2 motor periods of the fault (CAN log):
    in the first or second RPDO of each drive after the frame that showed the fault. Counted in
    the loop's periods, so the timing jitter of a busy test machine does not count twice; the
    time is printed."""
    bridge.close()
    frames = list(can.LogReader(bridge.cfg.can_log_file))
    delays, slots = [], []
    for cal in bridge.cfg.joints:
        rpdos = [m for m in frames if m.arbitration_id == 0x200 + cal.node_id and m.timestamp >= t_fault]
        k = next(i for i, m in enumerate(rpdos) if bytes(m.data[:2]) == QUICK_STOP_RPDO)
        slots.append(k + 1)
        delays.append(rpdos[k].timestamp - t_fault)
    print(f'{what}: quick stop on both axes {max(delays) * 1e3:.2f} ms after the fault, in RPDO period {max(slots)}')
    assert max(slots) <= 2, (what, slots, delays)


@pytest.mark.parametrize('joint', ['crank_ab', 'crank_fe'])
@pytest.mark.parametrize('kind', ['emcy', 'statusword', 'heartbeat', 'tpdo', 'following'])
def test_a_fault_on_one_axis_stops_both_until_recover(running, kind, joint):
    bridge, sim, streamer = running
    t_inject = time.time()
    clear, words = _inject(kind, sim, bridge, joint)
    _assert_stops_both_and_holds(bridge, sim, words)
    if kind != 'following':
        with pytest.raises(BringUpError):
            bridge.recover()  # the cause is still there
        assert bridge.state == BridgeState.FAULT
    clear()
    assert bridge.recover() == 'recovered'
    assert bridge.state == BridgeState.READY
    # Re-arming: the old stream does not start where the cranks are; a restart from there does.
    time.sleep(0.1)
    assert bridge.state == BridgeState.READY and 'from the actual position' in bridge.waiting
    streamer.stop()
    restart = Streamer(bridge, [a.position for a in bridge.axes])
    try:
        wait_until(lambda: bridge.state == BridgeState.FOLLOWING, 2.0, 'following after recover')
        time.sleep(0.3)
        assert any(abs(d.vel) > 0 for d in sim.drives.values())
    finally:
        restart.stop()
    cal = next(c for c in bridge.cfg.joints if c.name == joint)
    bridge.close()
    frames = list(can.LogReader(bridge.cfg.can_log_file))
    _assert_both_stopped_within_two_periods(bridge, _fault_time(frames, kind, cal, t_inject, bridge.cfg),
                                            f'{kind} on {joint}')


def test_error_frame_faults(running):
    bridge, sim, _ = running
    t_inject = time.time()
    sim.send_error_frame()
    _assert_stops_both_and_holds(bridge, sim, ['error frame'])
    assert bridge.stats.error_frames == 1
    bridge.close()
    t_fault = next(m.timestamp for m in can.LogReader(bridge.cfg.can_log_file)
                   if m.is_error_frame and m.timestamp >= t_inject - 0.01)
    _assert_both_stopped_within_two_periods(bridge, t_fault, 'error frame')


def test_send_failure_faults(running):
    bridge, sim, _ = running
    bus = bridge._network.bus
    real_send = bus.send
    failed = []

    def failing(msg, timeout=None):
        if not failed:
            failed.append(time.time())
            raise can.CanOperationError('transmit buffer full')
        return real_send(msg, timeout)
    bus.send = failing
    _assert_stops_both_and_holds(bridge, sim, ['CAN send failure', 'transmit buffer full'])
    _assert_both_stopped_within_two_periods(bridge, failed[0], 'send failure')


def test_a_stream_that_stops_while_moving_quick_stops_both(running):
    bridge, sim, streamer = running
    streamer.stop()
    t0 = time.monotonic()
    last_end = streamer.window(streamer.last_submit).end
    wait_until(lambda: bridge.state == BridgeState.FAULT, 1.0, 'starved')
    assert time.monotonic() - t0 <= bridge.cfg.watchdog_s
    assert all(a.controlword == Command.QUICK_STOP for a in bridge.axes)
    _assert_stops_both_and_holds(bridge, sim, ['starved while moving'])
    # the stream is lost once the look-ahead and the grace after it have run out
    _assert_both_stopped_within_two_periods(bridge, last_end + bridge.cfg.starve_grace_s, 'stream loss')


class _Still(Streamer):
    def window(self, t):
        ts = t + np.arange(self.n + 1) / RATE
        pos = np.repeat(self.start[None, :], ts.size, axis=0)
        return SetpointWindow(ts, pos, np.zeros_like(pos), np.zeros_like(pos))


def test_watchdog_at_rest_holds_and_follows_again_when_the_stream_returns(channel):
    bridge, sim = make(channel)
    bridge.open()
    still = _Still(bridge, [a.position for a in bridge.axes])
    try:
        wait_until(lambda: bridge.state == BridgeState.FOLLOWING, 2.0, 'following')
        still.stop()
        t0 = time.monotonic()
        wait_until(lambda: bridge.state == BridgeState.READY, 1.0, 'watchdog hold')
        assert time.monotonic() - t0 <= bridge.cfg.watchdog_s + 0.05
        assert 'watchdog' in bridge.reason and 'at rest' in bridge.reason
        still = _Still(bridge, [a.position for a in bridge.axes])
        wait_until(lambda: bridge.state == BridgeState.FOLLOWING, 1.0, 'following again')
    finally:
        still.stop()
        bridge.close()
        sim.close()


def test_jumps_and_old_windows_are_refused_and_never_sent(running):
    bridge, _, streamer = running
    streamer.stop()
    now = time.time()
    good = streamer.window(now)
    bridge.submit(good)
    time.sleep(0.01)
    jump = SetpointWindow(good.t + 0.004, good.pos + 1.0, good.vel, good.acc)
    bridge.submit(jump)
    time.sleep(0.01)
    assert bridge.refused >= 1 and 'jumps' in bridge.last_refusal
    bridge.submit(SetpointWindow(good.t - 1.0, good.pos, good.vel, good.acc))
    time.sleep(0.01)
    assert 'out of order' in bridge.last_refusal
    for a in bridge.axes:
        assert abs(a.target - good.pos[0, bridge.axes.index(a)]) < 0.1
