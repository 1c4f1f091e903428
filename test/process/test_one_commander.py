"""The default cell reachable from this machine only, and one commander for the drives (issue 17,
done-means 6 and 5), from outside the cell's processes.

`scripts/run` as the README has it: no socket of the cell's processes is bound outside
127.0.0.0/8 (`ss`, UDP and TCP; Fast DDS on shared memory only, config/fastdds_loopback.xml).

With packing_cell cycling, a second trajectory_node in the same namespace under another name
refuses to stream (exit code 4, the other node named), and a plain outside publisher of
JointTrajectory on the stream is refused by the bridge and named in /diagnostics. Neither stops
the cell: it goes on placing packages, with no bridge fault.
"""

import ipaddress
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from ..support.domains import process_domain
from ..support.rclpy_harness import STREAM_SLACK, outside_client, process_tree, ros_params, spin_for, stop_process
from ..support.setpoints import echo

ROOT = Path(__file__).resolve().parents[2]


def _sockets_off_loopback(pids):
    """`ss` lines of sockets (UDP of any state, listening TCP) of these processes whose local
    address is not a loopback one."""
    off = []
    for flags in ('-Huapn', '-Hltpn'):
        out = subprocess.run(['ss', flags], capture_output=True, text=True, check=True).stdout
        for line in out.splitlines():
            if not any(f'pid={p},' in line for p in pids):
                continue
            host = line.split()[3].rsplit(':', 1)[0].strip('[]').split('%')[0]
            try:
                loopback = ipaddress.ip_address(host).is_loopback
            except ValueError:  # '*'
                loopback = False
            if not loopback:
                off.append(line)
    return off


def _values(diags):
    for d in reversed(diags):
        for st in d.status:
            if st.name.endswith('CAN bus'):
                return {kv.key: kv.value for kv in st.values}
    return {}


@pytest.mark.slow
def test_the_cell_is_on_this_host_only_and_a_second_commander_stops_nothing(tmp_path):
    env = dict(os.environ, ROS_DOMAIN_ID=process_domain(70), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    cell_out, second_out = tmp_path / 'cell.out', tmp_path / 'second.out'
    with outside_client(env['ROS_DOMAIN_ID']) as (node, ex):
        events, states, diags, stream = [], [], [], []
        node.create_subscription(String, '/fivebar/cycle_event', lambda m: events.append(m.data), 50)
        node.create_subscription(String, '/fivebar/can_bridge/state', lambda m: states.append(json.loads(m.data)), 10)
        node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
        node.create_subscription(JointTrajectory, '/fivebar/joint_trajectory',
                                 lambda m: m.header.frame_id and stream.append(m),
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        args = ['--cycles', '0', '--plain', '--log-dir', str(tmp_path / 'logs'), '--ros-args',
                '-p', f'can_log_file:={tmp_path / "can.log"}', '-p', f'state_dir:={tmp_path / "state"}',
                *ros_params(STREAM_SLACK)]  # a stall of this shared host is no stop; a displaced stream still is
        with cell_out.open('w') as f:
            cell = subprocess.Popen([str(ROOT / 'scripts' / 'run'), *args], env=env, stdout=f,
                                    stderr=subprocess.STDOUT, text=True, start_new_session=True)
        second = None
        try:
            assert spin_for(ex, 120.0, lambda: events), cell_out.read_text()[-3000:]
            tree = [cell.pid, *process_tree(cell.pid)]
            assert len(tree) >= 4, tree  # packing_cell and its three nodes (scripts/run execs packing_cell)
            assert _sockets_off_loopback(tree) == []
            n_states = len(states)
            # 1. the second trajectory_node of the issue: it names the first and exits 4, never streaming
            with second_out.open('w') as f:
                second = subprocess.Popen(
                    [sys.executable, '-m', 'fivebar_packing.nodes.trajectory_node', '--ros-args', '--params-file',
                     str(ROOT / 'config' / 'packing_cell.yaml'), '-r', '__ns:=/fivebar', '-r',
                     '__node:=trajectory_node_b'], env=env, stdout=f, stderr=subprocess.STDOUT, text=True)
            assert spin_for(ex, 60.0, lambda: second.poll() is not None), 'the second trajectory_node did not end'
            said = second_out.read_text()
            assert second.returncode == 4, said
            assert 'another setpoint publisher is on /fivebar/joint_trajectory: /fivebar/trajectory_node;' in said, said
            assert not any('trajectory_node_b' in m.header.frame_id for m in stream)
            # 2. a plain outside publisher echoing the stream: refused by the bridge, named in /diagnostics
            pub = node.create_publisher(JointTrajectory, '/fivebar/joint_trajectory', 10)
            echoed = len(stream)
            n_diags = len(diags)

            def echo_and_named():
                nonlocal echoed
                for m in stream[echoed:]:
                    pub.publish(echo(m))
                echoed = len(stream)
                return len(diags) > n_diags + 2 and 'refused: a publisher without an identity' in \
                    _values(diags).get('setpoint_publishers', '')
            assert spin_for(ex, 30.0, echo_and_named), _values(diags)
            named = _values(diags)
            assert 'following /fivebar/trajectory_node (session ' in named['setpoint_publishers'], named
            node.destroy_publisher(pub)
            # neither stopped the bridge: it followed the one stream throughout, and the cycle goes on
            n_events = len(events)
            assert spin_for(ex, 60.0, lambda: sum(e.startswith('place') for e in events[n_events:]) >= 2), events
            assert [s for s in states[n_states:] if s['state'] != 'following'] == [], states[n_states:]
            stop_process(cell, timeout=30.0)  # Ctrl-C: the cell stops in order and exits 0
        finally:
            stop_process(cell, timeout=30.0)
            if second is not None:
                stop_process(second)
    out = cell_out.read_text()
    assert cell.returncode == 0, out[-3000:]
    last = out.strip().splitlines()[-1]
    assert last.startswith('packing_cell: interrupted after '), last
    assert '; 0 stream-stall recoveries;' in last, last
