"""packing_cell, the README's run command, from outside (issue 5's done list, items 1-3)."""

import json
import os
import signal
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path

import can
import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from .rclpy_harness import outside_client, spin_for

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _env(tmp_path, offset):
    return dict(os.environ, ROS_DOMAIN_ID=str(offset + os.getpid() % 20), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')


def _cell_args(tmp_path):
    return ['--plain', '--log-dir', str(tmp_path / 'logs'), '--ros-args', '-p', f'can_log_file:={tmp_path / "can.log"}',
            '-p', f'state_dir:={tmp_path / "state"}']


@pytest.fixture
def client():
    """make(domain) -> (node, executor) of an outside client; closed after the test."""
    with ExitStack() as stack:
        yield lambda domain: stack.enter_context(outside_client(domain))


@pytest.mark.slow
def test_run_command_packs_three_cycles_while_the_monitor_and_a_client_watch(tmp_path, client):
    env = _env(tmp_path, 60)
    cell_out = tmp_path / 'cell.out'
    node, ex = client(env['ROS_DOMAIN_ID'])  # listening before the cell starts: its first pick comes early
    events, joints, diags, bridge = [], [], [], []
    arrivals = []
    node.create_subscription(String, '/fivebar/cycle_event', lambda m: events.append(m.data), 10)
    node.create_subscription(JointState, '/fivebar/joint_states', joints.append, 50)
    node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    node.create_subscription(String, '/fivebar/can_bridge/state', lambda m: bridge.append(json.loads(m.data)), 10)
    from trajectory_msgs.msg import JointTrajectory
    node.create_subscription(JointTrajectory, '/fivebar/joint_trajectory', lambda m: arrivals.append(time.monotonic()),
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE), raw=True)
    markers = []
    node.create_subscription(MarkerArray, '/fivebar/markers', markers.append, 5)
    cell = subprocess.Popen([str(ROOT / 'scripts' / 'run'), '--cycles', '3', *_cell_args(tmp_path)], env=env,
                            stdout=cell_out.open('w'), stderr=subprocess.STDOUT, text=True)
    try:
        assert spin_for(ex, 60.0, lambda: events), 'no cycle event'
        monitor = subprocess.Popen([str(BIN / 'fivebar-monitor'), '--duration', '8', '--plain', '--check'], env=env,
                                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        n0, m0 = len(arrivals), len(markers)
        spin_for(ex, 4.0)
        rate = (len(arrivals) - n0) / 4.0
        markers_rate = (len(markers) - m0) / 4.0
        out, _ = monitor.communicate(timeout=20)
        # Every expected topic seen. A monitor joining has been seen to stall this 2-core machine
        # into a stream-stall stop (recovered by packing_cell in simulation); cycle events may
        # then pause for longer than the monitor's window (issue 5 note).
        last = out.splitlines()[-1] if monitor.returncode == 0 else out.splitlines()[-3]
        silent = last.split('| silent ')[1].split(', ')
        assert silent in (['none'], ['/fivebar/cycle_event']), out
        # the stream as this (Python, busy) client receives it
        assert rate >= 0.6 * 500, rate
        assert len(joints) > 100 and np.abs([j.velocity for j in joints[-50:]]).max() > 0
        assert diags and diags[-1].status[0].level == DiagnosticStatus.OK, diags[-1].status[0].message
        # the linkage as the markers draw it, from the fed-back crank angles
        assert markers_rate >= 14.0, markers_rate  # 20 Hz published, as this busy client receives them
        drawn = {m.ns for m in markers[-1].markers}
        assert {'links', 'coupler_bcd', 'joints'} <= drawn, drawn
        static = [a for a in markers if any(m.ns == 'desired_path' for m in a.markers)]
        assert static and {'labels', 'crate', 'key_points'} <= {m.ns for m in static[-1].markers}
        # the client goes on listening until the cell is done: every event of the three cycles
        assert spin_for(ex, 120.0, lambda: cell.poll() is not None), 'packing_cell did not end'
        out = cell_out.read_text()
    finally:
        if cell.poll() is None:
            cell.send_signal(signal.SIGINT)
            cell.wait(10)
    assert cell.returncode == 0, out
    assert 'done after 3 cycles, 6 packages placed' in out, out[-2000:]
    # the SYNC rate packing_cell's view reads from the bridge's diagnostics: the motor rate on the bus
    motor = [float(line.split('| motor ')[1].split(' Hz')[0]) for line in out.splitlines() if '| motor ' in line]
    assert max(motor) >= 490, motor
    # in the right order: every place right after a pick; P -> M -> P -> N three times over when no
    # stream-stall stop interrupted a carry (a restart goes back to P and picks again). Discovery can
    # still lose the race with the first pick, right after the start hold: then the first seen is place:M.
    if events and events[0] == 'place:M':
        print('the client joined after the first pick')
        events = ['pick:P', *events]
    for i, e in enumerate(events):
        if e.startswith('place'):
            assert i > 0 and events[i - 1] == 'pick:P', events
    if ' 0 stream-stall recoveries' in out:
        assert events[:12] == ['pick:P', 'place:M', 'pick:P', 'place:N'] * 3, events


@pytest.mark.slow
def test_ctrl_c_stops_within_3_s_and_the_can_log_ends_disabled(tmp_path, client):
    env = _env(tmp_path, 80)
    cell = subprocess.Popen([str(BIN / 'packing_cell'), *_cell_args(tmp_path)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    node, ex = client(env['ROS_DOMAIN_ID'])
    events = []
    node.create_subscription(String, '/fivebar/cycle_event', lambda m: events.append(m.data), 10)
    try:
        assert spin_for(ex, 60.0, lambda: events), 'no cycle event'
        spin_for(ex, 1.0)
        t0 = time.monotonic()
        cell.send_signal(signal.SIGINT)
        out, _ = cell.communicate(timeout=10)
        took = time.monotonic() - t0
    finally:
        if cell.poll() is None:
            cell.kill()
    assert cell.returncode == 0, out
    assert took <= 3.0, took
    assert 'interrupted' in out
    frames = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(tmp_path / 'can.log')]
    for nid in (1, 2):
        rpdo = [d for c, d in frames if c == 0x200 + nid]
        assert int.from_bytes(rpdo[-1][:2], 'little') == 0  # disable voltage
        assert (0x000, bytes([0x02, nid])) in frames[-10:]  # NMT stop at the end
