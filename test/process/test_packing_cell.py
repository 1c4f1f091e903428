"""packing_cell, the README's run command, from outside (issue 5's done list, items 1-3).

Behaviour only (issue 11): the events in order and the counters exact, every topic there, the exit
codes and the CAN log's last frames. The deadlines are for a hang; rates belong to bench/.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
from contextlib import ExitStack
from pathlib import Path

import can
import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

from fivebar_packing.config import cell_dir

from ..support.domains import process_domain
from ..support.rclpy_harness import outside_client, spin_for, stop_process

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent


def _env(tmp_path, offset):
    return dict(os.environ, ROS_DOMAIN_ID=process_domain(offset), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')


def _cell_args(tmp_path):
    return ['--plain', '--log-dir', str(tmp_path / 'logs'), '--ros-args', '-p', f'can_log_file:={tmp_path / "can.log"}',
            '-p', f'state_dir:={tmp_path / "state"}']


@pytest.fixture
def client():
    """make(domain) -> (node, executor) of an outside client; closed after the test."""
    with ExitStack() as stack:
        yield lambda domain: stack.enter_context(outside_client(domain))


def _logs(tmp_path, out='', log_dir=None):
    """For a failure's message: the end of packing_cell's output and of each node's log."""
    parts = [out[-1500:]]
    for log in sorted((log_dir or tmp_path / 'logs').glob('*.log')):
        parts.append(f'--- {log.name}: ' + log.read_text(errors='replace')[-800:])
    return '\n'.join(parts)


def _check_order(events, recoveries_none):
    """Every place right after a pick; P -> M -> P -> N over and over when nothing interrupted
    the cycle (a restart goes back to the cycle's start at P). The client, listening before the
    cell starts, may still lose the race with the very first pick (discovery): then it sees place:M first."""
    if events[:1] == ['place:M']:
        events = ['pick:P', *events]
    for i, e in enumerate(events):
        if e.startswith('place'):
            assert i > 0 and events[i - 1] == 'pick:P', events
    if recoveries_none:
        n = len(events) // 4 * 4
        assert events[:n] == ['pick:P', 'place:M', 'pick:P', 'place:N'] * (n // 4), events


@pytest.mark.slow
def test_run_command_packs_three_cycles_while_the_monitor_and_a_client_watch(tmp_path, client):
    env = _env(tmp_path, 60)
    cell_out = tmp_path / 'cell.out'
    node, ex = client(env['ROS_DOMAIN_ID'])  # listening before the cell starts: its first pick comes early
    events, joints, diags, states, arrivals, markers = [], [], [], [], [], []
    node.create_subscription(String, '/fivebar/cycle_event', lambda m: events.append(m.data), 50)
    node.create_subscription(String, '/fivebar/cycle_state', lambda m: states.append(json.loads(m.data)), 10)
    node.create_subscription(JointState, '/fivebar/joint_states', joints.append, 50)
    node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    node.create_subscription(JointTrajectory, '/fivebar/joint_trajectory', lambda m: arrivals.append(m),
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE), raw=True)
    node.create_subscription(MarkerArray, '/fivebar/markers', markers.append, 5)
    with cell_out.open('w') as f:
        cell = subprocess.Popen([str(ROOT / 'scripts' / 'run'), '--cycles', '3', *_cell_args(tmp_path)], env=env,
                                stdout=f, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    monitor = None
    try:
        assert spin_for(ex, 120.0, lambda: events), 'no cycle event\n' + _logs(tmp_path, cell_out.read_text())
        # 6 s: the three cycles end about 13 s after the first event at the servo model's ~4.7 s
        # cycle, and a window reaching past the cell's end would find every topic silent; 4 s once
        # left the 1 Hz /diagnostics silent (the monitor's own start-up eats into its window)
        monitor = subprocess.Popen([str(BIN / 'fivebar-monitor'), '--duration', '6', '--plain', '--check'], env=env,
                                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                   start_new_session=True)
        n0, m0 = len(arrivals), len(markers)
        # the stream, the feedback and the markers are there, as this client receives them
        assert spin_for(ex, 60.0, lambda: len(arrivals) > n0 + 10 and len(markers) > m0 + 2 and len(joints) > 10), \
            (len(arrivals) - n0, len(markers) - m0, len(joints))
        out, _ = monitor.communicate(timeout=120)
        # every expected topic seen by fivebar-monitor, the stream among them; cycle_event may be
        # silent over its window only where a stream-stall stop (recovered by packing_cell in
        # simulation) paused the cycle, and then --check says so with exit code 1
        status = [line for line in out.splitlines() if '| silent ' in line]
        assert status, out
        silent = status[-1].split('| silent ')[1].split(', ')
        assert silent in (['none'], ['/fivebar/cycle_event']), out
        assert monitor.returncode == (0 if silent == ['none'] else 1), out
        # the client goes on listening until the cell is done: every event of the three cycles
        assert spin_for(ex, 300.0, lambda: cell.poll() is not None), 'packing_cell did not end'
        spin_for(ex, 1.0)  # what was still on its way
    finally:
        stop_process(cell, timeout=30.0)
        if monitor is not None:
            stop_process(monitor)
    out = cell_out.read_text()
    assert cell.returncode == 0, _logs(tmp_path, out)
    last = out.strip().splitlines()[-1]
    assert last.startswith('packing_cell: done after 3 cycles, 6 packages placed'), _logs(tmp_path, out)
    assert "node exit codes {'trajectory_node': 0, 'can_bridge_node': 0, 'synthesis_node': 0}" in last, last
    # can_bridge_node's lifecycle, made by packing_cell: up before the cycle, down before the stop
    transitions = [line.split('can_bridge_node ', 1)[1] for line in out.splitlines()
                   if line.startswith('packing_cell: can_bridge_node ')]
    assert transitions == ['configure: done', 'activate: done', 'deactivate: done', 'cleanup: done'], out[-3000:]
    # counters exact: the six places seen once each, and the node's own count the same
    assert sum(e.startswith('place') for e in events) == 6, events
    # trajectory_node's count as packing_cell read it, holding after the stop (this client's last
    # cycle_state may be older: the node goes right after)
    assert "(trajectory_node's cycle_state: 3 cycles, 6 packages)" in last, last
    assert states and max(st['packages_placed'] for st in states) <= 6, states[-1:]
    _check_order(events, ' 0 stream-stall recoveries' in last)
    # the drives moved: fed-back velocities, and the bridge's diagnostics said OK while it ran
    assert np.abs([j.velocity for j in joints]).max() > 0
    bus = [st for d in diags for st in d.status if st.name.endswith('CAN bus')]
    assert bus and any(st.level == DiagnosticStatus.OK for st in bus), [st.message for st in bus[-3:]]
    # packing_cell's view reads a SYNC stream from the bridge's diagnostics (its rate is bench's)
    motor = [float(line.split('| motor ')[1].split(' Hz')[0]) for line in out.splitlines() if '| motor ' in line]
    assert motor and max(motor) > 0, motor
    # the linkage as the markers draw it, and the static parts with it
    drawn = {m.ns for m in markers[-1].markers}
    assert {'links', 'coupler_bcd', 'joints'} <= drawn, drawn
    static = [a for a in markers if any(m.ns == 'desired_path' for m in a.markers)]
    assert static and {'labels', 'crate', 'key_points'} <= {m.ns for m in static[-1].markers}


@pytest.mark.slow
def test_ctrl_c_stops_the_cell_and_the_can_log_ends_disabled(tmp_path, client):
    """In a namespace of its own (--namespace, issue 20), its logs in that cell's default folder;
    the CAN log where -p can_log_file says (explicit options win)."""
    env = _env(tmp_path, 80)
    ns = f'cell_{os.getpid()}'
    logs = cell_dir(f'/{ns}', int(env['ROS_DOMAIN_ID'])) / 'logs'
    shutil.rmtree(logs.parent, ignore_errors=True)
    node, ex = client(env['ROS_DOMAIN_ID'])
    events, default_cell = [], []
    node.create_subscription(String, f'/{ns}/cycle_event', lambda m: events.append(m.data), 50)
    node.create_subscription(String, '/fivebar/cycle_event', lambda m: default_cell.append(m.data), 50)
    cell_out = tmp_path / 'cell.out'
    with cell_out.open('w') as f:
        cell = subprocess.Popen([str(BIN / 'packing_cell'), '--namespace', ns, '--plain', *_cell_args(tmp_path)[3:]],
                                env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        try:
            assert spin_for(ex, 120.0, lambda: len(events) >= 2), \
                f'no cycle events: {events}\n' + _logs(tmp_path, cell_out.read_text(), logs)
            cell.send_signal(signal.SIGINT)  # Ctrl-C: to packing_cell alone, as a terminal's would
            # a generous deadline: only a hang fails it (the stop is timed in bench/)
            cell.wait(timeout=60)
        finally:
            stop_process(cell, timeout=10.0)
        out = cell_out.read_text()
        assert cell.returncode == 0, _logs(tmp_path, out, logs)
        assert f'packing_cell: cell /{ns}: synthesis_node started (logs in {logs}, CAN log {tmp_path / "can.log"}, ' \
               f'state in {tmp_path / "state"})' in out, out[:2000]
        assert {p.name for p in logs.iterdir()} == {'synthesis_node.log', 'trajectory_node.log',
                                                    'can_bridge_node.log', 'fivebar_web.log'}
        assert 'crank profile received' in out
    finally:
        shutil.rmtree(logs.parent, ignore_errors=True)
    assert not default_cell  # nothing under /fivebar
    last = out.strip().splitlines()[-1]
    assert last.startswith('packing_cell: interrupted after'), last
    assert "node exit codes {'trajectory_node': 0, 'can_bridge_node': 0, 'synthesis_node': 0}" in last, last
    _check_order(events, False)
    # the CAN bridge stopped the drives in order: each one's last controlword disables, NMT stop last
    frames = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(tmp_path / 'can.log')]
    for nid in (1, 2):
        rpdo = [d for c, d in frames if c == 0x200 + nid]
        assert rpdo and int.from_bytes(rpdo[-1][:2], 'little') == 0, rpdo[-3:]  # disable voltage
        assert (0x000, bytes([0x02, nid])) in frames[-10:], frames[-10:]  # NMT stop at the end
    nmt = [i for i, f in enumerate(frames) if f[0] == 0x000 and f[1][0] == 0x02]
    last_rpdo = max(i for i, (c, _) in enumerate(frames) if c in (0x201, 0x202))
    assert nmt and min(nmt) > last_rpdo, 'a setpoint after the NMT stop'
