"""synthesis_node, trajectory_node and can_bridge_node as processes, checked from outside through
the CAN log (read independently, with python-can) and an rclpy client (issue 4's done list).

Behaviour only, never host timing: bring-up as the log shows it, feedback on joint_states, a
fault on one axis stops both (the log's targets and TPDO positions stand still until the fault
reset), recover resumes cycling, unsafe setpoints are refused with a reason in /diagnostics and
never reach the bus, a second setpoint publisher is named in /diagnostics and its windows never
reach the bus, a bridge killed with SIGKILL leaves nothing running, and trajectory_node ends on
Ctrl-C with exit code 0. Deadlines are generous: only a hang fails them.
"""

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

from ..ros.test_nodes import LATCHED
from ..support.domains import process_domain
from ..support.rclpy_harness import STREAM_SLACK, interrupt_all, outside_client, ros_params, spin_for
from ..support.setpoints import echo

BIN = Path(sys.executable).parent
PERIOD = 0.002
COUNTS_PER_RAD = 10000 / (2 * math.pi)
POSITION_LIMIT = 50.0  # rad, set on the bridge so that an out-of-limit setpoint is easy to spot
LAG_S = 0.004
# What 1-3 test is feedback, the publisher filter, faults and refusals, not the stream's timing:
# the bridge runs with STREAM_SLACK (the node defaults stop it after 0.1 s without a fresh
# setpoint, which CI's run of ca14521 most likely met at start-up). A stall stop that still comes
# is recovered and the stretch measured again; 4 stops the stream itself, and the slack's
# seconds still stop the bridge.


def _bridge_args(log):
    args = ['--ros-args', '-p', f'can_log_file:={log}', '-p', f'sim_lag_s:={LAG_S}']
    args += ros_params(STREAM_SLACK)
    for axis in ('crank_ab', 'crank_fe'):
        args += ['-p', f'{axis}.position_min:={-POSITION_LIMIT}', '-p', f'{axis}.position_max:={POSITION_LIMIT}']
    return args


@pytest.fixture
def cell(tmp_path):
    env = dict(os.environ, ROS_DOMAIN_ID=process_domain(150, 80), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    log = tmp_path / 'can.log'
    bridge_args = _bridge_args(log)
    out = {name: open(tmp_path / f'{name}.out', 'w') for name in ('synthesis', 'trajectory', 'bridge', 'bridge2')}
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
            yield node, ex, procs, log, tmp_path, env, out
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


ECHO = 'second_publisher'  # frame_id of the second publisher's windows
WORDS = ('non-finite', 'joint_names', 'limit', 'velocity', 'crank_ab', 'crank_fe')  # the content checks' reasons


def _stamp(m):
    return m.header.stamp.sec + m.header.stamp.nanosec * 1e-9


def _pairs(frames):
    """(SYNC time, crank_ab target, crank_fe target) in rad, per period with both RPDOs."""
    out, last = [], {}
    for m in frames:
        if m.arbitration_id in (0x201, 0x202):
            last[m.arbitration_id] = int.from_bytes(bytes(m.data[2:6]), 'little', signed=True) / COUNTS_PER_RAD
        elif m.arbitration_id == 0x80:
            if len(last) == 2:
                out.append((m.timestamp, last[0x201], last[0x202]))
            last = {}
    return np.array(out).reshape(-1, 3)


def _off_curve(pairs, setpoints, reach=0.05):
    """Each target pair's distance from the first stream's path: the look-ahead of the windows
    stamped within reach seconds before it, any of which the core may hold at that SYNC (the log
    stamps a SYNC when it is sent, a stalled period later than the time its targets were for).
    A window the client missed leaves no gap. Pairs that no window covers are left out."""
    stamps = np.array([_stamp(m) for m in setpoints])
    dist, gaps = [], 0
    for t, *q in pairs:
        hi = int(np.searchsorted(stamps, t, side='right'))
        windows = [m for m in setpoints[int(np.searchsorted(stamps, t - reach)):hi] if len(m.points) >= 2]
        if not windows:
            gaps += 1
            continue
        ends = [_stamp(m) + p.time_from_start.sec + p.time_from_start.nanosec * 1e-9
                for m in (windows[0], windows[-1]) for p in (m.points[0], m.points[-1])]
        if not ends[0] <= t <= ends[3]:
            gaps += 1
            continue
        pq = [np.array([p.positions for p in m.points]) for m in windows]
        a = np.concatenate([w[:-1] for w in pq])
        ab = np.concatenate([np.diff(w, axis=0) for w in pq])
        u = np.clip(np.einsum('ij,ij->i', np.asarray(q) - a, ab) / np.maximum(np.einsum('ij,ij->i', ab, ab), 1e-18),
                    0.0, 1.0)
        dist.append(float(np.linalg.norm(a + u[:, None] * ab - np.asarray(q), axis=1).min()))
    return np.array(dist), gaps


def _values(diags):
    return {kv.key: kv.value for kv in diags[-1].status[0].values} if diags else {}


def _call(node, ex, srv, name, request, timeout=15.0):
    client = node.create_client(srv, name)
    assert client.wait_for_service(timeout_sec=10.0), name
    fut = client.call_async(request)
    assert spin_for(ex, timeout, fut.done), f'no answer from {name}'
    return fut.result()


def _recover_to_following(node, ex, states):
    """After a stop (this busy machine may stall the stream): recover and wait for following."""
    if states[-1]['state'] == 'fault':
        _call(node, ex, Trigger, '/fivebar/can_bridge/recover', Trigger.Request())
    assert spin_for(ex, 30.0, lambda: states[-1]['state'] == 'following'), states[-1]


def _following_stretch(node, ex, states, seconds, turn=lambda: None, until=lambda: True, begin=lambda: None,
                       tries=3):
    """Spin for `seconds` and until `until()`, calling `turn()` after each spin, in a stretch in
    which the bridge followed throughout; a stall stop on the way is recovered and the stretch
    run again (`begin()` at the start of each). Returns its (time.time() at the start, at the end)."""
    for _ in range(tries):
        if states[-1]['state'] != 'following':
            _recover_to_following(node, ex, states)
        begin()
        n_states, t_a = len(states), time.time()
        end = time.monotonic() + seconds
        while time.monotonic() < end or not until():
            ex.spin_once(timeout_sec=0.002)
            turn()
            assert time.monotonic() < end + 10.0, f'not within 10 s after the {seconds} s stretch'
        if len(states) == n_states and states[-1]['state'] == 'following':
            return t_a, time.time()
        print(f'stretch skipped, bridge went {[s["state"] + ": " + s["reason"] for s in states[n_states:]]}')
        spin_for(ex, 0.5)
    raise AssertionError(f'the bridge never followed through a {seconds} s stretch: {states[-1]}')


def _children(pid):
    """Processes whose parent is pid (from /proc)."""
    kids = []
    for d in Path('/proc').iterdir():
        if d.name.isdigit():
            try:
                if int((d / 'stat').read_text().rsplit(')', 1)[1].split()[1]) == pid:
                    kids.append(int(d.name))
            except (OSError, IndexError, ValueError):
                pass
    return kids


@pytest.mark.slow
def test_bridge_from_outside_log_feedback_faults_and_unsafe_setpoints(cell):
    node, ex, procs, log, tmp_path, env, out = cell
    states, joints, diags, events, setpoints = [], [], [], [], []
    node.create_subscription(String, '/fivebar/can_bridge/state', lambda m: states.append(json.loads(m.data)), LATCHED)
    node.create_subscription(JointState, '/fivebar/joint_states', joints.append, 50)
    node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    node.create_subscription(String, '/fivebar/cycle_event', lambda m: events.append(m.data), 10)
    node.create_subscription(JointTrajectory, '/fivebar/joint_trajectory',
                             lambda m: m.header.frame_id != ECHO and setpoints.append(m),
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    assert spin_for(ex, 60.0, lambda: states and states[-1]['state'] == 'following'), \
        (tmp_path / 'bridge.out').read_text()
    assert spin_for(ex, 30.0, lambda: events), 'no cycle event'  # cycling, past the start move

    # 1. Feedback on joint_states: both joints, tracking the setpoints (a lag of LAG_S, generously).
    t_a, t_b = _following_stretch(node, ex, states, 3.0)
    window_joints = [js for js in joints if t_a <= _stamp(js) <= t_b]
    window_setpoints = [m for m in setpoints if t_a <= _stamp(m) <= t_b]
    assert window_joints and all(list(js.name) == ['crank_ab', 'crank_fe'] for js in window_joints)
    sp_t = np.array([_stamp(m) for m in window_setpoints])
    sp_q = np.array([m.points[0].positions for m in window_setpoints])
    dist = [float(np.abs(np.array(js.position) - [np.interp(t, sp_t, sp_q[:, j]) for j in range(2)]).max())
            for js in window_joints if sp_t[0] < (t := _stamp(js)) < sp_t[-1]]
    assert dist and np.median(dist) < 0.05, (len(dist), np.median(dist) if dist else None)

    # 2. A second setpoint publisher: the first stream echoed 12 mrad off (windows the core would
    # take, were they submitted). It is named in /diagnostics and never reaches the bus.
    echo_pub = node.create_publisher(JointTrajectory, '/fivebar/joint_trajectory', 10)
    assert spin_for(ex, 10.0, lambda: echo_pub.get_subscription_count() >= 2), 'the bridge never matched'
    seen = {'echoed': len(setpoints), 'diags': 0, 'named': None}

    def begin():  # two diagnostics in each stretch, so that the filter's report is among them
        seen['diags'] = len(diags)

    def echo_and_look():
        for m in setpoints[seen['echoed']:]:
            echo_pub.publish(echo(m, ECHO))
        seen['echoed'] = len(setpoints)
        v = _values(diags)
        if '2 publishers' in v.get('setpoint_publishers', ''):
            seen['named'] = v
    clean = _following_stretch(node, ex, states, 3.0, echo_and_look, lambda: len(diags) >= seen['diags'] + 2, begin)
    named = seen['named']
    assert named, _values(diags)
    pubs = named['setpoint_publishers']
    assert '/outside_client' in pubs and 'following /fivebar/trajectory_node (session ' in pubs, pubs
    assert "refused: a publisher without an identity (frame_id 'second_publisher')" in pubs, pubs
    assert 'another setpoint stream' in named['last_refusal'], named['last_refusal']
    node.destroy_publisher(echo_pub)

    # 3. A fault on one axis stops both; diagnostics say why; unsafe setpoints offered meanwhile
    # (the stream stopped: every message is checked) are refused with a reason; recover resumes.
    fault = node.create_client(SetBool, '/fivebar/sim/crank_fe/fault')
    assert fault.wait_for_service(timeout_sec=10.0)
    fut = fault.call_async(SetBool.Request(data=True))
    assert spin_for(ex, 10.0, fut.done) and fut.result().success
    assert spin_for(ex, 10.0, lambda: states[-1]['state'] == 'fault')
    assert 'crank_fe' in states[-1]['reason']
    assert spin_for(ex, 10.0, lambda: diags and diags[-1].status[0].level == DiagnosticStatus.ERROR)
    assert 'crank_fe' in diags[-1].status[0].message
    procs['trajectory'].send_signal(signal.SIGSTOP)
    try:
        bad_pub = node.create_publisher(JointTrajectory, '/fivebar/joint_trajectory', 10)
        assert spin_for(ex, 10.0, lambda: bad_pub.get_subscription_count() >= 2), 'the bridge never matched'
        refusals = set()

        def refused_enough():
            for m in _bad_setpoints(time.time_ns()):
                bad_pub.publish(m)
                spin_for(ex, 0.03)
            v = _values(diags)
            refusals.add(v.get('last_refusal', ''))
            return int(v.get('refused_setpoints', 0)) >= 4 and any(w in r for r in refusals for w in WORDS)
        assert spin_for(ex, 20.0, refused_enough), (refusals, _values(diags))
        node.destroy_publisher(bad_pub)
    finally:
        procs['trajectory'].send_signal(signal.SIGCONT)
    fut = fault.call_async(SetBool.Request(data=False))
    assert spin_for(ex, 10.0, fut.done)
    res = _call(node, ex, Trigger, '/fivebar/can_bridge/recover', Trigger.Request())
    assert res.success, res.message
    n_events = len(events)
    assert spin_for(ex, 30.0, lambda: states[-1]['state'] == 'following'), states[-1]
    assert spin_for(ex, 30.0, lambda: len(events) > n_events + 1), events[-6:]

    # 4. A stopped stream makes the bridge hold (quick stop if moving, or a plain hold in a dwell).
    procs['trajectory'].send_signal(signal.SIGSTOP)
    try:
        assert spin_for(ex, 10.0, lambda: states[-1]['state'] in ('fault', 'ready') and (
            'starved' in states[-1]['reason'] or 'watchdog' in states[-1]['reason'])), states[-1]
        spin_for(ex, 1.0)
    finally:
        procs['trajectory'].send_signal(signal.SIGCONT)
    procs['bridge'].send_signal(signal.SIGINT)
    assert procs['bridge'].wait(timeout=20) == 0

    frames = list(can.LogReader(log))
    sent = [(m.arbitration_id, bytes(m.data)) for m in frames]
    # bring-up, as the log shows it: NMT reset, boot-up, CSP mode, heartbeat consumer, NMT start
    for nid in (1, 2):
        for frame in ((0x000, bytes([0x81, nid])), (0x700 + nid, bytes([0x00])), (0x000, bytes([0x01, nid])),
                      (0x600 + nid, bytes([0x2F, 0x60, 0x60, 0x00, 0x08, 0, 0, 0]))):
            assert frame in sent, (hex(frame[0]), frame[1].hex())
        assert sent.index((0x000, bytes([0x81, nid]))) < sent.index((0x000, bytes([0x01, nid])))
    for cob in (0x201, 0x202, 0x181, 0x182):
        assert any(c == cob for c, _ in sent), hex(cob)
    # nothing unsafe on the bus, ever: every target within the limit, no step over the velocity limit
    for cob in (0x201, 0x202):
        rpdo = [m for m in frames if m.arbitration_id == cob]
        target = np.array([int.from_bytes(bytes(m.data[2:6]), 'little', signed=True) for m in rpdo])
        dt = np.diff([m.timestamp for m in rpdo])
        assert np.abs(target).max() / COUNTS_PER_RAD < POSITION_LIMIT
        allowed = 6.0 * np.maximum(dt, PERIOD) * 1.5 + 2 / COUNTS_PER_RAD
        assert (np.abs(np.diff(target)) / COUNTS_PER_RAD <= allowed).all()
    # the second publisher's windows never reached the bus: in the clean stretch every target
    # pair lies on the first stream's path (the echo is 17 mrad off it)
    pairs = _pairs([m for m in frames if clean[0] <= m.timestamp <= clean[1]])
    off, gaps = _off_curve(pairs, setpoints)
    assert off.size > 100, (pairs.shape, off.size, gaps)
    assert off.max() < 4e-3, (f'{(off >= 4e-3).sum()} of {off.size} targets off the first stream', off.max())
    # the fault stopped both axes: from crank_fe's EMCY to the fault reset, the targets and the
    # TPDO positions of both drives settle and then stand still
    emcy = next(i for i, (c, d) in enumerate(sent) if c == 0x082 and d[:2] != bytes(2))
    reset = next(i for i in range(emcy, len(sent)) if sent[i][0] in (0x201, 0x202) and sent[i][1][0] & 0x80)
    for cob in (0x201, 0x202, 0x181, 0x182):
        span = [d for c, d in sent[emcy:reset] if c == cob]
        assert len(span) > 20, (hex(cob), len(span))
        values = {d[2:6] for d in span[len(span) // 2:]}  # the target, or the position actual
        assert len(values) == 1, (hex(cob), len(values))
    # shutdown: drives disabled, then NMT stop after the last SYNC
    last_cw = [int.from_bytes(d[:2], 'little') for c, d in sent if c == 0x201][-1]
    assert last_cw == 0
    assert sent.index((0x000, bytes([0x02, 1]))) > max(i for i, (c, _) in enumerate(sent) if c == 0x80)

    # 5. Killed with SIGKILL while following: the process ends at once, nothing of it runs on.
    procs['bridge2'] = subprocess.Popen([str(BIN / 'can_bridge_node'), *_bridge_args(tmp_path / 'can2.log')], env=env,
                                        stdout=out['bridge2'], stderr=subprocess.STDOUT)
    n_states = len(states)
    assert spin_for(ex, 60.0, lambda: len(states) > n_states and states[-1]['state'] == 'following'), \
        (states[-1], (tmp_path / 'bridge2.out').read_text())
    pid = procs['bridge2'].pid
    kids = _children(pid)
    assert not kids, f'the bridge started processes of its own: {kids}'
    procs['bridge2'].send_signal(signal.SIGKILL)
    assert procs['bridge2'].wait(timeout=10) == -signal.SIGKILL
    assert not Path(f'/proc/{pid}').exists()
    assert not _children(pid)

    # 6. Ctrl-C ends trajectory_node cleanly, also after its restarts above (ruckig moves held):
    # exit code 0, and nothing the node held outlives its interpreter (nanobind names what does)
    procs['trajectory'].send_signal(signal.SIGINT)
    assert procs['trajectory'].wait(timeout=30) == 0
    out['trajectory'].flush()
    text = (tmp_path / 'trajectory.out').read_text(errors='replace')
    assert 'leaked' not in text, text[-2000:]
