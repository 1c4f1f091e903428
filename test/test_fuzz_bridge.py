"""Fuzzed setpoint messages at can_bridge_node (issue 6), judged from the CAN log.

One can_bridge_node (simulated drives, its CAN loop in a child process, every frame logged)
follows a good setpoint stream; hypothesis-generated sequences of bad and odd
/fivebar/joint_trajectory messages are published between the good ones: NaN and inf, no points,
wrong, duplicate, missing or extra joint names, position jumps (of the whole window and inside
its look-ahead), velocities and accelerations over the limits, positions past the limits,
arrays of mismatched lengths, zero, repeated and falling time_from_start, stale, old, future
and malformed header stamps, and serialized messages cut short, bit-flipped or random.

Properties, from the CAN log after the node has shut down and from the node while it runs:
* no RPDO target is out of the position limits, and no target step exceeds the velocity limit
  over the time between the two RPDOs with the bridge's own 50 % allowance (check_continuity's,
  the one test_can_processes.py applies). A NaN target cannot even be encoded: it would end the
  cyclic loop, which the SYNCs to the end rule out;
* the cyclic loop never stops (SYNCs to the end), the node keeps spinning and publishing its
  state and diagnostics (OK at the end), and the bridge keeps following the good stream: no
  fuzzed message can fault it or stop it (stops that a stall of this busy machine explains, a
  good stream late by most of its look-ahead or a starved child process, are counted apart);
* messages the node must refuse are refused and counted (refused_setpoints).

The node is started once; hypothesis runs inside the one test (derandomized: the same sequences
every run).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np
import pytest
from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from fivebar_packing.core.drive import JointCalibration
from fivebar_packing.nodes.can_bridge_node import CanBridgeNode
from fivebar_packing.ros.convert import peek_stamp

from .rclpy_harness import Harness, wait_for
from .test_nodes import LATCHED

RATE = 250  # Hz: the bridge's SYNC rate
PERIOD = 1.0 / RATE
MAX_V, MAX_A = 6.0, 40.0  # the bridge's defaults
POSITION_LIMIT = 50.0  # rad, narrow enough that an out-of-limit target is easy to spot
DT = 2 * PERIOD  # between the look-ahead points
LOOKAHEAD = 120  # points after the first: 0.96 s
# Slack for a busy 2-core machine: the good stream is a Python thread beside the node's executor, and
# whole-process stalls of 0.3-0.9 s were seen here (windows then reach the loop stale or late).
WATCHDOG_S, GRACE_S = 2.0, 1.0
AMPLITUDE, OMEGA = 0.3, 2.0  # the good stream: rad, rad/s (0.6 rad/s, 1.2 rad/s^2 at most)
NAMES = ['crank_ab', 'crank_fe']
CAL = {0x201: JointCalibration('crank_ab', 1), 0x202: JointCalibration('crank_fe', 2)}  # the node's defaults
N_SEQUENCES = 60


def _stamp(t: float) -> tuple[int, int]:
    ns = round(t * 1e9)
    return ns // 1_000_000_000, ns % 1_000_000_000


def _duration(t: float) -> Duration:
    ns = round(t * 1e9)
    return Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


class Motion:
    """The good stream: from rest at `start`, q = start +- A (1 - cos w t) (crank_fe mirrored)."""

    def __init__(self, start, t0: float):
        self.start, self.t0 = np.asarray(start, float), t0
        self.sign = np.array([1.0, -1.0])

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        u = OMEGA * (np.asarray(t)[:, None] - self.t0)
        pos = self.start + self.sign * AMPLITUDE * (1 - np.cos(u))
        vel = self.sign * AMPLITUDE * OMEGA * np.sin(u)
        acc = self.sign * AMPLITUDE * OMEGA**2 * np.cos(u)
        return pos, vel, acc


def window_msg(t0: float, pos, vel, acc, names=NAMES, dt=DT) -> JointTrajectory:
    msg = JointTrajectory(joint_names=list(names))
    msg.header.stamp.sec, msg.header.stamp.nanosec = _stamp(t0)
    msg.points = [JointTrajectoryPoint(positions=[float(x) for x in p], velocities=[float(x) for x in v],
                                       accelerations=[float(x) for x in a], time_from_start=_duration(k * dt))
                  for k, (p, v, a) in enumerate(zip(pos, vel, acc, strict=True))]
    return msg


class GoodStream:
    """Setpoint windows like trajectory_node's, every 10 ms on a thread, from the motion."""

    def __init__(self, pub):
        self.pub = pub
        self.sent = 0
        self.times: list[float] = []
        self.stamps: set[int] = set()  # us
        self.thread: threading.Thread | None = None

    def start(self, start) -> None:
        self.motion = Motion(start, time.time())
        self.still = False
        self.pause_until = 0.0
        self.running = True
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def window(self, t0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        t = t0 + DT * np.arange(LOOKAHEAD + 1)
        pos, vel, acc = self.motion.at(t)
        if self.still:
            pos, vel, acc = np.repeat(self.motion.start[None], t.size, 0), np.zeros_like(vel), np.zeros_like(acc)
        return t, pos, vel, acc

    def _run(self) -> None:
        while self.running:
            if time.time() < self.pause_until:  # a late publisher: the bridge lives on the look-ahead
                time.sleep(0.001)
                continue
            t, pos, vel, acc = self.window(time.time())
            try:
                self.pub.publish(window_msg(t[0], pos, vel, acc))
            except Exception:  # the context went down at the end
                return
            self.sent += 1
            self.times.append(time.time())
            self.stamps.add(round(t[0] * 1e6))
            time.sleep(0.01)

    def come_to_rest(self) -> None:
        """Hold still from the next rest of the motion (sin = 0), where the still stream joins up."""
        u = OMEGA * (time.time() - self.motion.t0)
        t_rest = self.motion.t0 + math.pi * math.ceil(u / math.pi + 1e-9) / OMEGA
        time.sleep(max(0.0, t_rest - time.time()) + 0.002)
        self.motion.start = self.motion.at(np.array([t_rest]))[0][0]
        self.still = True

    def stop(self) -> None:
        self.running = False
        if self.thread is not None:
            self.thread.join(1.0)


# -- the fuzzed messages ------------------------------------------------------------------------------

# What the node must do with a message: refuse it in its own checks ('node': counted in
# node.refused, unless the forwarding filter drops it unread, which a stamp of 'now' may let
# happen), refuse it in the CAN loop ('loop': counted only if it reaches the loop, which takes the
# newest window once a period), or either take or refuse it ('any').
@dataclass
class Fuzz:
    kind: str
    expect: str
    build: Callable[[float, Callable], JointTrajectory | bytes]  # (now, the good stream's window at a time)
    stamp: str = 'now'
    note: str = field(default='')


BAD_FLOATS = st.sampled_from([math.nan, math.inf, -math.inf, -math.nan])
STAMP_SHIFTS = {  # s relative to the newest good stamp
    'ahead': 0.0085,  # just past the node's forwarding filter (one window each 8 ms)
    'old': -0.05, 'stale': -1.0, 'very_stale': -1e4, 'epoch': None, 'negative': None,
    'future': 1.0, 'far_future': 1e6, 'int32_max': None, 'bad_nanosec': None,
}


def _restamp(msg: JointTrajectory, how: str, now: float) -> None:
    if how == 'now':
        return
    if how == 'epoch':
        msg.header.stamp.sec, msg.header.stamp.nanosec = 0, 0
    elif how == 'negative':
        msg.header.stamp.sec, msg.header.stamp.nanosec = -5, 0
    elif how == 'int32_max':
        msg.header.stamp.sec, msg.header.stamp.nanosec = 2**31 - 1, 999_999_999
    elif how == 'bad_nanosec':
        msg.header.stamp.nanosec = 4_000_000_000  # past one second: 4 s ahead
    else:
        msg.header.stamp.sec, msg.header.stamp.nanosec = _stamp(now + STAMP_SHIFTS[how])


@st.composite
def fuzz_messages(draw) -> Fuzz:
    kind = draw(st.sampled_from(['nan', 'empty', 'names', 'jump', 'inner_jump', 'fast', 'accel', 'limits',
                                 'lengths', 'times', 'stamp', 'single', 'raw', 'reordered']))
    stamp = draw(st.sampled_from(['ahead', 'ahead', 'now', 'old', 'future']))  # for the content checks
    j = draw(st.integers(0, 1))
    k = draw(st.integers(0, LOOKAHEAD))

    def base(now, good, shift=0.0):
        t, pos, vel, acc = good(now + shift)
        return t, pos.copy(), vel.copy(), acc.copy()

    if kind == 'nan':
        which = draw(st.sampled_from(['positions', 'velocities', 'accelerations']))
        bad = draw(BAD_FLOATS)

        def build(now, good):
            t, pos, vel, acc = base(now, good)
            {'positions': pos, 'velocities': vel, 'accelerations': acc}[which][k, j] = bad
            return window_msg(t[0], pos, vel, acc)
        return Fuzz(kind, 'node', build, stamp, f'{which}[{k}][{j}] = {bad}')
    if kind == 'empty':
        def build(now, good):
            msg = window_msg(now, [], [], [])
            msg.joint_names = NAMES
            return msg
        return Fuzz(kind, 'node', build, stamp)
    if kind == 'names':
        names = draw(st.sampled_from([[], ['crank_ab'], ['crank_fe'], ['crank_ab', 'crank_ab'],
                                      ['crank_fe', 'crank_fe'], ['elbow', 'wrist'], ['crank_ab', 'crank_fe', 'x'],
                                      ['Crank_AB', 'crank_fe'], ['crank_ab ', 'crank_fe'], ['', '']]))

        def build(now, good):
            t, pos, vel, acc = base(now, good)
            n = len(names)
            fit = (lambda a: np.resize(a, (a.shape[0], n))) if n else (lambda a: np.zeros((a.shape[0], 0)))
            return window_msg(t[0], fit(pos), fit(vel), fit(acc), names)
        return Fuzz(kind, 'node', build, stamp, str(names))
    if kind == 'reordered':  # crank_fe first: valid if the data follow the names, a jump if not
        follow = draw(st.booleans())

        def build(now, good):
            t, pos, vel, acc = base(now, good)
            if follow:
                pos, vel, acc = pos[:, ::-1], vel[:, ::-1], acc[:, ::-1]
            return window_msg(t[0], pos, vel, acc, NAMES[::-1])
        return Fuzz(kind, 'any', build, stamp, f'data follow the names: {follow}')
    if kind == 'jump':
        delta = draw(st.sampled_from([0.05, -0.05, 0.2, 1.0, -3.0, 100.0, 1e6, 2 * math.pi]))
        both = draw(st.booleans())

        def build(now, good):
            t, pos, vel, acc = base(now, good)
            if both:
                pos += delta
            else:
                pos[:, j] += delta
            return window_msg(t[0], pos, vel, acc)
        limit_out = abs(delta) > POSITION_LIMIT - 1
        return Fuzz(kind, 'node' if limit_out else 'loop', build, stamp, f'{delta:+g} rad, both {both}')
    if kind == 'inner_jump':  # the first point joins up; the look-ahead jumps after point k0
        delta = draw(st.sampled_from([0.05, -0.2, 1.0, -5.0, 40.0]))
        k0 = draw(st.integers(0, 2))
        with_vel = draw(st.booleans())  # velocities that agree with the jump (over the limit) or not

        def build(now, good):
            t, pos, vel, acc = base(now, good)
            pos[k0 + 1:, j] += delta
            if with_vel:
                vel[k0, j] += delta / DT
            return window_msg(t[0], pos, vel, acc)
        return Fuzz(kind, 'node', build, stamp, f'{delta:+g} rad after point {k0}')
    if kind == 'fast':
        factor = draw(st.sampled_from([1.001, 1.5, 10.0, 1e6]))

        def build(now, good):
            t, pos, vel, acc = base(now, good)
            vel[k, j] = math.copysign(MAX_V * factor, vel[k, j] or 1.0)
            return window_msg(t[0], pos, vel, acc)
        return Fuzz(kind, 'node', build, stamp, f'velocity x{factor}')
    if kind == 'accel':
        factor = draw(st.sampled_from([1.001, 2.0, 1e9]))

        def build(now, good):
            t, pos, vel, acc = base(now, good)
            acc[k, j] = -MAX_A * factor
            return window_msg(t[0], pos, vel, acc)
        return Fuzz(kind, 'node', build, stamp, f'acceleration x{factor}')
    if kind == 'limits':
        value = draw(st.sampled_from([POSITION_LIMIT + 1e-6, -POSITION_LIMIT - 1.0, 1e300, -1e300]))

        def build(now, good):
            t, pos, vel, acc = base(now, good)
            pos[k, j] = value
            return window_msg(t[0], pos, vel, acc)
        return Fuzz(kind, 'node', build, stamp, f'position {value:g}')
    if kind == 'lengths':
        field_ = draw(st.sampled_from(['positions', 'velocities', 'accelerations']))
        size = draw(st.sampled_from([0, 1, 3]))

        def build(now, good):
            t, pos, vel, acc = base(now, good)
            msg = window_msg(t[0], pos, vel, acc)
            setattr(msg.points[k], field_, [0.0] * size)
            return msg
        return Fuzz(kind, 'node', build, stamp, f'point {k} {field_} of {size}')
    if kind == 'times':
        how = draw(st.sampled_from(['zero', 'repeat', 'reverse', 'huge']))

        def build(now, good):
            t, pos, vel, acc = base(now, good)
            msg = window_msg(t[0], pos, vel, acc)
            if how == 'zero':
                for p in msg.points:
                    p.time_from_start = Duration()
            elif how == 'repeat':
                i = min(k, LOOKAHEAD - 1)
                msg.points[i + 1].time_from_start = msg.points[i].time_from_start
            elif how == 'reverse':
                msg.points = msg.points[::-1]
            else:
                msg.points[-1].time_from_start = Duration(sec=2**31 - 1, nanosec=999_999_999)
            return msg
        return Fuzz(kind, 'any' if how == 'huge' else 'node', build, stamp, how)
    if kind == 'stamp':  # a good window at now, stamped elsewhere in time
        how = draw(st.sampled_from(sorted(STAMP_SHIFTS)))
        shift_content = draw(st.booleans())  # content for the stamp's time, or for now

        def build(now, good):
            shift = STAMP_SHIFTS.get(how)
            t, pos, vel, acc = base(now, good, shift if shift_content and shift is not None and abs(shift) < 10 else 0)
            msg = window_msg(t[0], pos, vel, acc)
            _restamp(msg, how, now)
            return msg
        return Fuzz(kind, 'any', build, 'now', f'{how}, content for the stamp: {shift_content}')
    if kind == 'single':
        def build(now, good):
            t, pos, vel, acc = base(now, good)
            return window_msg(t[0], pos[:1], vel[:1], acc[:1])
        return Fuzz(kind, 'any', build, stamp)
    # raw: serialized bytes cut short, bit-flipped, or random
    how = draw(st.sampled_from(['cut', 'flip', 'random', 'empty_bytes']))
    at = draw(st.integers(0, 10_000))
    noise = draw(st.binary(min_size=0, max_size=64))

    def build(now, good):
        t, pos, vel, acc = base(now, good)
        raw = bytearray(serialize_message(window_msg(t[0], pos, vel, acc)))
        if how == 'cut':
            return bytes(raw[:at % len(raw)])
        if how == 'flip':
            raw[at % len(raw)] ^= 1 << (at % 8)
            return bytes(raw)
        if how == 'random':
            return bytes(raw[:4]) + noise
        return b''
    return Fuzz(kind, 'any', build, 'now', how)


# -- the CAN log --------------------------------------------------------------------------------------

def rpdo_targets(frames, cob):
    """(times, controlwords, targets in rad) of the RPDO1s with `cob`, in log order."""
    cal = CAL[cob]
    rows = [(m.timestamp, int.from_bytes(bytes(m.data[:2]), 'little'),
             int.from_bytes(bytes(m.data[2:6]), 'little', signed=True)) for m in frames if m.arbitration_id == cob]
    t = np.array([r[0] for r in rows])
    cw = np.array([r[1] for r in rows])
    q, near = [], None
    for r in rows:
        near = cal.to_rad(r[2], near=near)
        q.append(near)
    return t, cw, np.array(q)


def unsafe_steps(t, q):
    """Indices i where the target step q[i] -> q[i+1] breaks the velocity limit (50 % allowance)."""
    dt = np.diff(t)
    allowed = 1.5 * MAX_V * np.maximum(dt, PERIOD) + 2.0 / CAL[0x201].counts_per_rad
    return np.flatnonzero(np.abs(np.diff(q)) > allowed)


# -- the test ------------------------------------------------------------------------------------------

@pytest.fixture
def cell(tmp_path):
    h = Harness()
    log = tmp_path / 'can.log'
    params = {'channel': f'fuzz_bridge_{os.getpid()}', 'can_log_file': str(log), 'motor_rate_hz': RATE,
              'watchdog_s': WATCHDOG_S, 'starve_grace_s': GRACE_S}
    for axis in ('crank_ab', 'crank_fe'):
        params[f'{axis}.position_min'] = -POSITION_LIMIT
        params[f'{axis}.position_max'] = POSITION_LIMIT
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    node = h.add(CanBridgeNode(context=h.context, parameter_overrides=overrides))
    probe = h.probe('fuzzer')
    states, diags = [], []
    probe.create_subscription(String, '/fivebar/can_bridge/state',
                              lambda m: states.append({**json.loads(m.data), 'at': time.time()}), LATCHED)
    probe.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    good_pub = probe.create_publisher(JointTrajectory, '/fivebar/joint_trajectory', qos)
    fuzz_pub = probe.create_publisher(JointTrajectory, '/fivebar/joint_trajectory', qos)
    closed = []

    def close():  # once: the test closes early, to read the whole CAN log
        if not closed:
            closed.append(True)
            h.close()
    try:
        yield h, close, node, probe, states, diags, good_pub, fuzz_pub, log
    finally:
        close()


def _diag_values(diags):
    return {kv.key: kv.value for kv in diags[-1].status[0].values}


def test_fuzzed_setpoints_never_reach_the_bus(cell):
    h, close, node, probe, states, diags, good_pub, fuzz_pub, log = cell
    wait_for(lambda: states and states[-1]['state'] == 'ready', 30.0, 'drives ready')
    # every setpoint message as this process's executor delivers it: (arrival, stamp)
    arrivals: list[tuple[float, float | None]] = []
    probe.create_subscription(JointTrajectory, '/fivebar/joint_trajectory',
                              lambda raw: arrivals.append((time.time(), peek_stamp(raw))),
                              QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE), raw=True)
    # how many setpoint messages the node's own callback has taken, sampled every 5 ms: a stall
    # of its callback (this process's executor) shows as a flat stretch
    taken: list[tuple[float, int]] = []
    sampling = threading.Event()

    def sample_taken():
        while not sampling.is_set() and h._thread.is_alive():  # ends with the harness, also on a failure
            taken.append((time.time(), node.stream_count))
            time.sleep(0.005)
    threading.Thread(target=sample_taken, daemon=True).start()
    stream = GoodStream(good_pub)
    stream.start(states[-1]['position'])
    wait_for(lambda: states[-1]['state'] == 'following', 10.0, f'following the good stream: {states[-1]}')
    time.sleep(0.2)
    refused_before = node.refused
    sent: list[tuple[float, Fuzz]] = []
    left_following: list[tuple] = []
    stalls: list[tuple] = []

    @settings(derandomize=True, deadline=None, max_examples=N_SEQUENCES, phases=[Phase.explicit, Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(seq=st.lists(st.tuples(fuzz_messages(), st.sampled_from([0.0, 0.002, 0.005, 0.012]),
                                  st.sampled_from([0.0, 0.0, 0.0, 0.05])), min_size=1, max_size=6))
    def fuzz(seq):
        n_states = len(states)
        for f, gap, pause in seq:
            now = time.time()
            msg = f.build(now, stream.window)
            if isinstance(msg, JointTrajectory):
                _restamp(msg, f.stamp, now)
            stream.pause_until = now + pause  # sometimes the fuzzed message is the last for a while
            fuzz_pub.publish(msg)
            sent.append((now, f))
            time.sleep(gap + pause)
        time.sleep(0.03)
        assert node.bridge.alive, 'the CAN loop process died'
        assert h._thread.is_alive(), 'the executor stopped spinning'
        if len(states) != n_states or states[-1]['state'] != 'following':
            judge_stop()
            _follow_again(h, probe, states, stream)

    def judge_stop():
        at = states[-1]['at']
        recent = [f'{f.kind} ({f.note}, stamp {f.stamp}) {ts - at:+.3f} s' for ts, f in sent if at - 1.0 < ts <= at]
        def largest_gap(times):
            t = np.array([x for x in times if at - 1.0 < x <= at])
            return float(np.diff(t).max()) if t.size > 1 else math.inf
        gap, delivery_gap = largest_gap(stream.times), largest_gap([a for a, _ in arrivals])
        # the node's callback: the longest time its count stood still in the watchdog's span
        span = [(t, n) for t, n in taken if at - WATCHDOG_S < t <= at]
        changes = [t for (_, n), (t, m) in itertools.pairwise(span) if m != n]
        node_gap = float(np.diff([span[0][0], *changes, at]).max()) if span else math.inf
        # how late the good stream's windows arrived: a backlog in this process makes them stale
        latency = max([a - st for a, st in arrivals if at - 1.0 < a <= at and st is not None
                       and round(st * 1e6) in stream.stamps], default=0.0)
        loop = node.bridge.status
        cause = (states[-1]['state'], states[-1]['reason'], f'largest gap of the good stream in the last second '
                 f'{gap:.3f} s, of the executor delivering it {delivery_gap:.3f} s, latency {latency:.3f} s, '
                 f'the node taking none for {node_gap:.3f} s', recent,
                 f"the loop refused {loop.get('refused')}, last: {loop.get('last_refusal')}")
        # A stall of this whole process longer than the look-ahead, in publishing or in the
        # executor that delivers the stream to the node, starves the bridge, and a starved child
        # process misses heartbeats or TPDOs, whatever the fuzz did (a busy machine): counted, not
        # blamed on the fuzz.
        load = (max(gap, delivery_gap, latency, node_gap) > 0.8 * LOOKAHEAD * DT
                or any(w in states[-1]['reason'] for w in ('heartbeat', 'TPDO')))
        (stalls if load else left_following).append(cause)

    fuzz()
    t_end = time.time()
    for _ in range(2):  # a stall while the stream comes to rest is judged as one during the fuzz
        time.sleep(0.3)
        stream.come_to_rest()
        time.sleep(0.3)
        n_diag = len(diags)
        wait_for(lambda n=n_diag: len(diags) > n + 1, 5.0, "diagnostics after the fuzz")  # one whole second after
        if states[-1]['state'] != 'fault':
            break
        judge_stop()
        _follow_again(h, probe, states, stream)
    sampling.set()
    values = _diag_values(diags)
    assert diags[-1].status[0].level == DiagnosticStatus.OK, diags[-1].status[0].message
    refused_here = node.refused - refused_before
    assert node.bridge.alive and h._thread.is_alive()
    stream.stop()
    node_must_refuse = sum(f.expect == 'node' and f.stamp != 'now' for _, f in sent)
    print(f'{len(sent)} fuzzed messages in {N_SEQUENCES} sequences among {stream.sent} good ones; the node refused '
          f'{refused_here} (at least {node_must_refuse} expected), refused_setpoints {values["refused_setpoints"]}, '
          f'last: {values["last_refusal"]}')
    for x in left_following + stalls:
        print('left following:', x)
    close()  # the bridge closes the bus and the log

    frames = list(can.LogReader(str(log)))
    syncs = np.array([m.timestamp for m in frames if m.arbitration_id == 0x80])
    problems = []
    for cob in (0x201, 0x202):
        t, _, q = rpdo_targets(frames, cob)
        assert t.size > 1000 and np.isfinite(q).all()
        if (np.abs(q) > POSITION_LIMIT).any():
            problems.append(f'{hex(cob)}: target {q[np.argmax(np.abs(q))]:.4f} rad past the limit')
        idx = unsafe_steps(t, q)
        for i in idx[:5]:
            before = [f'{f.kind} ({f.note}, stamp {f.stamp}) {t[i] - ts:+.3f} s' for ts, f in sent
                      if 0 <= t[i] - ts < 0.3]
            problems.append(f'{hex(cob)}: velocity limit broken at {t[i]:.3f}: target {q[i]:.5f} -> {q[i + 1]:.5f} '
                            f'-> {q[min(i + 2, q.size - 1)]:.5f} rad; fuzz just before: {before[-4:]}')
        if idx.size > 5:
            problems.append(f'{hex(cob)}: ... {idx.size} steps over the limit in all')
    assert not problems, '\n'.join(problems)
    during = syncs[(syncs > sent[0][0]) & (syncs < t_end)]
    assert syncs[-1] > t_end + 0.5 and during.size > 0.8 * RATE * (t_end - sent[0][0]), \
        'the cyclic loop stopped during the fuzz'
    assert np.diff(during).max() < 0.5, 'the cyclic loop paused during the fuzz'
    assert not left_following, f'fuzzed messages stopped the bridge following the good stream: {left_following}'
    # a stall ends the judging of its sequence only; most sequences must be judged
    assert len(stalls) <= N_SEQUENCES // 6, f'the good stream stalled too often to judge the fuzz: {stalls}'
    # Best effort, keep last 5: a burst may lose one now and then (and a fuzzed message the node
    # must refuse is never refused by the good stream).
    assert 0.8 * node_must_refuse <= refused_here <= len(sent), (refused_here, node_must_refuse)
    assert int(values['refused_setpoints']) >= refused_here


def _follow_again(h, probe, states, stream):
    """After a fault or a hold: recover and restart the good stream at the drives' position."""
    stream.stop()
    wait_for(lambda: states[-1]['state'] in ('fault', 'ready'), 2.0, f'a stop after {states[-1]}')
    if states[-1]['state'] == 'fault':
        res = h.call(probe, Trigger, '/fivebar/can_bridge/recover')
        assert res.success, res.message
        wait_for(lambda: states[-1]['state'] == 'ready', 5.0, 'ready after recover')
    stream.start(states[-1]['position'])
    wait_for(lambda: states[-1]['state'] == 'following', 5.0, 'following again')
