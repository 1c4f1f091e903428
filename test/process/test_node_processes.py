"""The nodes as their own processes, checked by an outside rclpy client (issue 3's done list)."""

import json
import os
import subprocess
import sys
from itertools import pairwise
from pathlib import Path

import pytest
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from ..support.domains import process_domain
from ..support.rclpy_harness import interrupt_all, outside_client, spin_for

BIN = Path(sys.executable).parent
LATCHED = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)


@pytest.fixture
def cell(tmp_path):
    env = dict(os.environ, ROS_DOMAIN_ID=process_domain(100, 100), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    procs = []
    try:  # stopped (and their children: the synthesis worker) even when a start or the test fails
        for cmd in ([str(BIN / 'synthesis_node'), '--ros-args', '-p', f'state_dir:={tmp_path / "state"}',
                     # a resynthesis of seconds, not the default's (test_cli_synth runs that)
                     '-p', 'population:=40', '-p', 'generations:=30'],
                    [str(BIN / 'trajectory_node')]):
            # to files, not pipes: a pipe nobody reads fills and blocks a node's logging
            with (tmp_path / f'{Path(cmd[0]).name}.log').open('w') as log:
                procs.append(subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT))
        with outside_client(env['ROS_DOMAIN_ID']) as client:
            yield client
    finally:
        interrupt_all(procs)


def spin_until(ex, cond, timeout):
    return spin_for(ex, timeout, cond)


@pytest.mark.slow
def test_stream_cycle_and_resynthesis_from_outside(cell):
    node, ex = cell
    arrivals = []
    events = []
    node.create_subscription(JointTrajectory, '/fivebar/joint_trajectory', arrivals.append,
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    node.create_subscription(String, '/fivebar/cycle_event', lambda m: events.append(m.data), 50)
    # 1. the setpoint stream is there: messages arrive, each with the look-ahead (its rate and
    # jitter are bench's: bench/stream_bench.py)
    assert spin_until(ex, lambda: len(arrivals) > 50, 120.0), 'no setpoint stream'
    msg = arrivals[-1]
    assert list(msg.joint_names) == ['crank_ab', 'crank_fe'] and len(msg.points) > 1
    assert all(len(p.positions) == 2 for p in msg.points)
    # 2. the cycle events repeat pick -> place:M -> pick -> place:N, in order (the client listens
    # from before the first pick is due, but discovery may still lose that race)
    assert spin_until(ex, lambda: sum(e.startswith('place') for e in events) >= 3, 120.0), events
    seen = list(events)
    for i, e in enumerate(seen):
        if e.startswith('place') and i > 0:
            assert seen[i - 1] == 'pick:P', seen
    places = [e for e in seen if e.startswith('place')]
    assert all(a != b for a, b in pairwise(places)), places  # M and N alternate
    # 3. resynthesize succeeds (the deadline is for a hang); a late subscriber gets the new profile
    client = node.create_client(Trigger, '/fivebar/synthesis/resynthesize')
    assert client.wait_for_service(timeout_sec=30.0)
    fut = client.call_async(Trigger.Request())
    assert spin_until(ex, fut.done, 300.0), 'resynthesize did not answer'
    assert fut.result().success, fut.result().message
    late = []
    node.create_subscription(JointTrajectory, '/fivebar/crank_profile', late.append, LATCHED)
    mech = []
    node.create_subscription(String, '/fivebar/mechanism', mech.append, LATCHED)
    assert spin_until(ex, lambda: late and mech, 30.0)
    assert len(late[-1].points) >= 720
    assert json.loads(mech[-1].data)['source'] == 'synthesis'
    # 4. the stream and the cycle go on after it
    n_stream, n_events = len(arrivals), len(events)
    assert spin_until(ex, lambda: len(arrivals) > n_stream + 50 and len(events) > n_events, 120.0)
