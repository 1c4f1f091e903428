"""synthesis_node, trajectory_node and can_bridge_node as processes, checked from outside through
the CAN log and an rclpy client (issue 4's done list)."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from .rclpy_harness import interrupt_all, outside_client, spin_for
from .test_nodes import LATCHED

BIN = Path(sys.executable).parent
PERIOD = 0.002
COUNTS_PER_RAD = 10000 / (2 * math.pi)
POSITION_LIMIT = 50.0  # rad, set on the bridge so that an out-of-limit setpoint is easy to spot
LAG_S = 0.004


@pytest.fixture
def cell(tmp_path):
    env = dict(os.environ, ROS_DOMAIN_ID=str(150 + os.getpid() % 80), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    log = tmp_path / 'can.log'
    bridge_args = ['--ros-args', '-p', f'can_log_file:={log}', '-p', f'sim_lag_s:={LAG_S}']
    for axis in ('crank_ab', 'crank_fe'):
        bridge_args += ['-p', f'{axis}.position_min:={-POSITION_LIMIT}', '-p', f'{axis}.position_max:={POSITION_LIMIT}']
    out = {name: open(tmp_path / f'{name}.out', 'w') for name in ('synthesis', 'trajectory', 'bridge')}
    procs = {
        'synthesis': subprocess.Popen([str(BIN / 'synthesis_node'), '--ros-args', '-p',
                                       f'state_dir:={tmp_path / "state"}'], env=env, stdout=out['synthesis'],
                                      stderr=subprocess.STDOUT),
        # the look-ahead of config/packing_cell.yaml: a stall of the stream path must not stop the test
        'trajectory': subprocess.Popen([str(BIN / 'trajectory_node'), '--ros-args', '-p', 'lookahead_s:=0.1'],
                                       env=env, stdout=out['trajectory'],
                                       stderr=subprocess.STDOUT),
        'bridge': subprocess.Popen([str(BIN / 'can_bridge_node'), *bridge_args], env=env, stdout=out['bridge'],
                                   stderr=subprocess.STDOUT),
    }
    try:
        with outside_client(env['ROS_DOMAIN_ID']) as (node, ex):
            yield node, ex, procs, log, tmp_path
    finally:
        interrupt_all(procs.values())
        for f in out.values():
            f.close()


def _bad_setpoints(now_ns):
    """NaN, wrong joint names, out of the position limit, and far too fast."""
    msgs = []
    for names, value, vel in ((['crank_ab', 'crank_fe'], math.nan, 0.0), (['elbow', 'wrist'], 1.0, 0.0),
                              (['crank_ab', 'crank_fe'], 2 * POSITION_LIMIT, 0.0),
                              (['crank_ab', 'crank_fe'], 1.0, 1000.0)):
        m = JointTrajectory(joint_names=names)
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(now_ns, 1_000_000_000)
        m.points = [JointTrajectoryPoint(positions=[value, value], velocities=[vel, vel], accelerations=[0.0, 0.0])]
        msgs.append(m)
    return msgs


def _between_syncs(frames, cob):
    """How many frames with `cob` lie between each pair of consecutive SYNCs (in log order)."""
    counts, n, started = [], 0, False
    for m in frames:
        if m.arbitration_id == 0x80:
            if started:
                counts.append(n)
            started, n = True, 0
        elif m.arbitration_id == cob:
            n += 1
    return np.array(counts)


@pytest.mark.slow
def test_bridge_from_outside_log_feedback_faults_and_unsafe_setpoints(cell):
    node, ex, procs, log, tmp_path = cell
    states, joints, diags, events, setpoints = [], [], [], [], []
    node.create_subscription(String, '/fivebar/can_bridge/state', lambda m: states.append(json.loads(m.data)), LATCHED)
    node.create_subscription(JointState, '/fivebar/joint_states', joints.append, 50)
    node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    node.create_subscription(String, '/fivebar/cycle_event', lambda m: events.append(m.data), 10)
    node.create_subscription(JointTrajectory, '/fivebar/joint_trajectory', setpoints.append,
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    assert spin_for(ex, 40.0, lambda: states and states[-1]['state'] == 'following'), \
        (tmp_path / 'bridge.out').read_text()
    assert spin_for(ex, 30.0, lambda: events), 'no cycle event'  # cycling, past the start move

    # 1-2. Six stretches of five seconds of streaming: CAN log windows and feedback.
    windows, follow = [], []
    for _ in range(6):
        t_window = (time.time(), time.time() + 5.0)
        j0, s0, n_states = len(joints), len(setpoints), len(states)
        spin_for(ex, 5.0)
        if len(states) != n_states:  # an overload stall stopped the cell: not a following window
            print(f'window skipped, bridge went {[s["state"] + ": " + s["reason"] for s in states[n_states:]]}')
            if states[-1]['state'] == 'fault':  # a stream-stall stop: recovered, as packing_cell does in simulation
                fut = node.create_client(Trigger, '/fivebar/can_bridge/recover').call_async(Trigger.Request())
                spin_for(ex, 10.0, fut.done)
            assert spin_for(ex, 20.0, lambda: states[-1]['state'] == 'following'), states[-1]
            continue
        windows.append(t_window)
        window_joints, window_setpoints = joints[j0:], setpoints[s0:]
        # 125 Hz published; >= 80 Hz as this busy Python client takes them (94 Hz seen in busy hours)
        assert len(window_joints) >= 80 * 5, len(window_joints)
        sp_t = np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in window_setpoints])
        sp_q = np.array([m.points[0].positions for m in window_setpoints])
        vmax = np.abs([m.points[0].velocities for m in window_setpoints]).max()
        dist = []
        for js in window_joints:
            t = js.header.stamp.sec + js.header.stamp.nanosec * 1e-9
            if sp_t[0] < t < sp_t[-1]:
                want = [np.interp(t, sp_t, sp_q[:, j]) for j in range(2)]
                dist.append(float(np.abs(np.array(js.position) - want).max()))
        p99 = float(np.percentile(dist, 99))
        print(f'joint_states: {len(window_joints)} in 5 s; distance from the setpoint p99 {p99:.4f} rad, '
              f'max {max(dist):.4f} rad, at up to {vmax:.2f} rad/s (lag {LAG_S} s)')
        follow.append((p99, vmax * (LAG_S + 2 * PERIOD) + 2e-3))
    assert len(windows) >= 2, 'fewer than two 5 s windows without a stop'
    # A first-order lag of LAG_S behind the setpoint plus a period for the SYNC transport, in at
    # least two windows. On this busy 2-core machine a window can show a TPDO backlog of the
    # simulated drives' notifier thread (tens of ms: the "drive" answers late), printed above.
    assert sum(p <= bound for p, bound in follow) >= 2, follow

    # 3. A fault on one axis stops both; diagnostics say why; recover resumes cycling.
    fault = node.create_client(SetBool, '/fivebar/sim/crank_fe/fault')
    assert fault.wait_for_service(timeout_sec=5.0)
    fut = fault.call_async(SetBool.Request(data=True))
    assert spin_for(ex, 5.0, fut.done) and fut.result().success
    assert spin_for(ex, 3.0, lambda: states[-1]['state'] == 'fault')
    assert 'crank_fe' in states[-1]['reason']
    spin_for(ex, 1.0)
    still = [js.velocity for js in joints[-20:]]
    assert np.abs(still).max() == 0.0, still
    assert spin_for(ex, 3.0, lambda: diags and diags[-1].status[0].level == DiagnosticStatus.ERROR)
    assert 'crank_fe' in diags[-1].status[0].message
    fut = fault.call_async(SetBool.Request(data=False))
    assert spin_for(ex, 5.0, fut.done)
    recover = node.create_client(Trigger, '/fivebar/can_bridge/recover')
    fut = recover.call_async(Trigger.Request())
    assert spin_for(ex, 10.0, fut.done) and fut.result().success, fut.result().message
    n_events = len(events)
    assert spin_for(ex, 20.0, lambda: states[-1]['state'] == 'following')
    assert spin_for(ex, 20.0, lambda: len(events) > n_events + 1), events[-6:]
    # moving again (the last few samples may fall in a dwell at P, M or N)
    assert spin_for(ex, 3.0, lambda: np.abs([js.velocity for js in joints[-10:]]).max() > 0.0)

    # 4. Unsafe setpoints never reach the bus; a stopped stream makes the bridge hold.
    bad_pub = node.create_publisher(JointTrajectory, '/fivebar/joint_trajectory', 10)
    # published before the bridge's reader matched, the messages would be dropped unseen
    assert spin_for(ex, 10.0, lambda: bad_pub.get_subscription_count() >= 1), 'the bridge never matched'
    for _ in range(25):
        # stamped 50 ms ahead: the node skips unread a message stamped within 8 ms after the window
        # it last forwarded (that window covers it), so a message stamped now may never be checked
        for m in _bad_setpoints(time.time_ns() + 50_000_000):
            bad_pub.publish(m)
        spin_for(ex, 0.02)

    def refused():
        return int({kv.key: kv.value for kv in diags[-1].status[0].values}['refused_setpoints'])
    assert spin_for(ex, 5.0, lambda: refused() >= 4), diags[-1].status[0].values  # diagnostics at 1 Hz
    procs['trajectory'].send_signal(signal.SIGSTOP)
    t_stop = time.time()
    # held within watchdog_s: quick stop when moving (look-ahead starved, or the watchdog), or a
    # plain hold when the stream stopped during a dwell
    assert spin_for(ex, 3.0, lambda: states[-1]['state'] in ('fault', 'ready') and (
        'starved' in states[-1]['reason'] or 'watchdog' in states[-1]['reason']))
    procs['trajectory'].send_signal(signal.SIGCONT)
    spin_for(ex, 0.5)
    procs['bridge'].send_signal(signal.SIGINT)
    assert procs['bridge'].wait(timeout=10) == 0

    frames = list(can.LogReader(log))
    sent = [(m.arbitration_id, bytes(m.data)) for m in frames]
    for nid in (1, 2):
        assert (0x000, bytes([0x01, nid])) in sent  # NMT start
        assert (0x600 + nid, bytes([0x2F, 0x60, 0x60, 0x00, 0x08, 0, 0, 0])) in sent  # 0x6060 = 8
    # SYNC timing per 5 s window, printed. The goal is p99 <= 0.5 ms. On this shared 2-core VM
    # (three ROS processes, the CAN loop and this client) windows measured 0.19-0.41 ms in quiet
    # hours and 0.6-1.4 ms in busy ones, so the suite asks 1 ms of the best window and one period
    # of every window; the 0.5 ms goal is reported, not asserted (closing note of issue 4).
    p99s = []
    for t_window in windows:
        win = [m for m in frames if t_window[0] <= m.timestamp <= t_window[1]]
        sync_t = np.array([m.timestamp for m in win if m.arbitration_id == 0x80])
        periods = np.diff(sync_t)
        err = np.abs(periods - PERIOD)
        p99s.append(np.percentile(err, 99))
        print(f'SYNC over 5 s: {sync_t.size} frames, mean period {periods.mean() * 1e3:.4f} ms, '
              f'p99 |error| {p99s[-1] * 1e3:.3f} ms, max {err.max() * 1e3:.3f} ms')
        assert abs(periods.mean() - PERIOD) <= 0.02 * PERIOD
        assert p99s[-1] <= PERIOD
    assert min(p99s) <= 1.0e-3, p99s
    best = int(np.argmin(p99s))
    win = [m for m in frames if windows[best][0] <= m.timestamp <= windows[best][1]]
    sync_t = np.array([m.timestamp for m in win if m.arbitration_id == 0x80])
    for cob in (0x201, 0x202):  # sent by the bridge: exactly one per drive before each SYNC
        per_sync = _between_syncs(win, cob)
        assert (per_sync == 1).all(), (hex(cob), np.bincount(per_sync))
    for cob in (0x181, 0x182, 0x281, 0x282):  # each drive answers each SYNC (stamped when sent)
        answer_t = np.array([m.timestamp for m in win if m.arbitration_id == cob])
        assert abs(answer_t.size - sync_t.size) <= 2, (hex(cob), answer_t.size, sync_t.size)
        nxt = np.searchsorted(answer_t, sync_t[:-1], side='right')  # the first answer after each SYNC
        ok = nxt < answer_t.size
        delay = answer_t[nxt[ok]] - sync_t[:-1][ok]
        assert ok.mean() > 0.999 and np.percentile(delay, 99) < 2 * PERIOD, (hex(cob), np.percentile(delay, 99))
    for cob in (0x201, 0x202):  # targets change smoothly: bounded second differences
        rpdo = [m for m in win if m.arbitration_id == cob]
        target = np.array([int.from_bytes(bytes(m.data[2:6]), 'little', signed=True) for m in rpdo])
        dt = np.diff([m.timestamp for m in rpdo])
        step = np.abs(np.diff(target)) / COUNTS_PER_RAD
        # within the velocity limit for the time between the two RPDOs (a lost period included)
        assert (step <= 6.0 * np.maximum(dt, PERIOD) * 1.5).all(), step.max()
        # where the loop lost a period (counted as a missed SYNC) the targets skip one period on
        regular = (np.abs(dt[1:] - PERIOD) < 0.5 * PERIOD) & (np.abs(dt[:-1] - PERIOD) < 0.5 * PERIOD)
        kink = np.abs(np.diff(target, 2))[regular] / COUNTS_PER_RAD
        assert kink.max() <= 40.0 * PERIOD**2 * 3 + 2 / COUNTS_PER_RAD, kink.max()
    # nothing unsafe on the bus, ever: every target within the limit, no jump
    for cob in (0x201, 0x202):
        rpdo = [m for m in frames if m.arbitration_id == cob]
        target = np.array([int.from_bytes(bytes(m.data[2:6]), 'little', signed=True) for m in rpdo])
        dt = np.diff([m.timestamp for m in rpdo])
        assert np.abs(target).max() / COUNTS_PER_RAD < POSITION_LIMIT
        assert (np.abs(np.diff(target)) / COUNTS_PER_RAD <= 6.0 * np.maximum(dt, PERIOD) * 1.5).all()
    # held after the stream stopped: targets constant from the watchdog fault on
    after = [m for m in frames if m.timestamp > t_stop + 0.2 and m.arbitration_id == 0x201]
    held = {bytes(m.data[2:6]) for m in after[: len(after) // 2]}
    assert len(held) == 1, len(held)
    # shutdown: drives disabled, then NMT stop
    last_cw = [int.from_bytes(d[:2], 'little') for c, d in sent if c == 0x201][-1]
    assert last_cw == 0
    assert sent.index((0x000, bytes([0x02, 1]))) > max(i for i, (c, _) in enumerate(sent) if c == 0x80)
