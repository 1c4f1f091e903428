"""synthesis_node and trajectory_node in-process, with rclpy executors and futures."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Bool, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import Marker, MarkerArray

from fivebar_packing.motion.trajectory import ServoLimits, finite_difference_peaks
from fivebar_packing.nodes.synthesis_node import SynthesisNode
from fivebar_packing.nodes.trajectory_node import TrajectoryNode
from fivebar_packing.ros.messages import seconds

from ..support.rclpy_harness import wait_for

LATCHED = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)


def _synthesis(h, tmp_path, ns='/fivebar', **params):
    overrides = [Parameter('state_dir', value=str(tmp_path / 'state'))]
    overrides += [Parameter(k, value=v) for k, v in params.items()]
    return h.add(SynthesisNode(context=h.context, parameter_overrides=overrides,
                               cli_args=['--ros-args', '-r', f'__ns:={ns}']))


def _latest(h, topic, msg_type, ns='', qos=LATCHED):
    box = []
    h.probe(f'probe_{abs(hash(topic)) % 10**6}', ns).create_subscription(msg_type, topic, box.append, qos)
    return box


def test_late_subscriber_gets_the_latched_profile_and_mechanism(harness, tmp_path):
    node = _synthesis(harness, tmp_path)
    profiles = _latest(harness, '/fivebar/crank_profile', JointTrajectory)
    mechs = _latest(harness, '/fivebar/mechanism', String)
    msg = wait_for(lambda: profiles and profiles[-1], 120.0, 'crank profile')
    assert len(msg.points) >= 720 and list(msg.joint_names) == ['crank_ab', 'crank_fe']
    marks = [(p.effort[0], seconds(p.time_from_start)) for p in msg.points if len(p.effort) == 2]
    assert [m[0] for m in marks] == [1.0, 2.0, 1.0, 3.0]
    doc = json.loads(wait_for(lambda: mechs and mechs[-1], 60.0, 'mechanism').data)
    assert doc['source'] == 'paper Table 11' and doc['mechanism']['L1'] == 176.0
    assert node.get_parameter('mechanism.L1').value == 176.0
    res = node.set_parameters([Parameter('mechanism.L1', value=1.0)])[0]
    assert not res.successful


@pytest.mark.parametrize('name, value, reason', [
    ('population', 0, 'population'),
    ('cycle_s', 'fast', 'cycle_s'),
    ('cycle_s', -3.0, 'cycle_s'),
    ('dwell_p_s', 20.0, 'dwell_p_s'),
    ('points_file', '/nonexistent/points.csv', 'no such points file'),
    ('selection', 'quickest', 'selection: must be one of gra-c, fastest'),
    ('selection', 'GRA-C', 'gra-c, fastest'),
])
def test_out_of_range_parameters_are_refused_with_a_reason(harness, tmp_path, name, value, reason):
    node = _synthesis(harness, tmp_path)
    res = node.set_parameters([Parameter(name, value=value)])[0]
    assert not res.successful and reason in res.reason


def test_selection_fastest_is_accepted_and_goes_into_the_next_request(harness, tmp_path):
    node = _synthesis(harness, tmp_path)
    assert node.params.request().selection == 'gra-c'
    assert node.set_parameters([Parameter('selection', value='fastest')])[0].successful
    assert node.params.selection == 'fastest' and node.params.request().selection == 'fastest'
    assert not node.set_parameters([Parameter('selection', value='')])[0].successful
    assert node.params.selection == 'fastest'  # a refusal keeps the value


def test_cycle_auto_is_accepted(harness, tmp_path):
    node = _synthesis(harness, tmp_path)
    assert node.set_parameters([Parameter('cycle_s', value='auto')])[0].successful
    assert node.params.cycle_s is None


def _ring_csv(tmp_path: Path) -> Path:
    ring = [(3000 * math.cos(a), 3000 + 3000 * math.sin(a)) for a in np.linspace(0, 2 * math.pi, 8, endpoint=False)]
    pts = [ring[0], *ring[1:4], ring[0], ring[0], *ring[4:], ring[0]]
    f = tmp_path / 'ring.csv'
    f.write_text('x,y,key\n' + '\n'.join(f'{x:.3f},{y:.3f},1' for x, y in pts) + '\n')
    return f


def test_resynthesize_busy_success_and_failure_keeps_the_previous(harness, tmp_path):
    node = _synthesis(harness, tmp_path, population=16, generations=4)
    probe = harness.probe('caller')
    progress = _latest(harness, '/fivebar/synthesis/progress', String, qos=10)
    first = harness.call_async(probe, Trigger, '/fivebar/synthesis/resynthesize')
    busy = harness.call(probe, Trigger, '/fivebar/synthesis/resynthesize')
    assert not busy.success and 'busy' in busy.message
    wait_for(first.done, 300.0, 'resynthesis')  # for a hang: the worker is niced
    res = first.result()
    assert res.success, res.message
    assert 'total' in res.message and 'RMSE' in res.message
    assert progress and any('stage1' in m.data for m in progress)
    assert (tmp_path / 'state' / 'state.json').is_file()
    late = _latest(harness, '/fivebar/crank_profile', JointTrajectory)
    after = wait_for(lambda: late and late[-1], 60.0, 'new profile for a late subscriber')
    assert len(after.points) >= 720
    assert node.state['source'] == 'synthesis'
    # A points file that loads but has no feasible mechanism: success=false, the previous stays.
    assert node.set_parameters([Parameter('points_file', value=str(_ring_csv(tmp_path)))])[0].successful
    bad = harness.call(probe, Trigger, '/fivebar/synthesis/resynthesize')
    assert not bad.success and 'no feasible mechanism' in bad.message
    late2 = _latest(harness, '/fivebar/crank_profile', JointTrajectory)
    kept = wait_for(lambda: late2 and late2[-1], 60.0, 'profile after the failure')
    assert [p.positions for p in kept.points[:5]] == [p.positions for p in after.points[:5]]
    assert node.state['source'] == 'synthesis'


def _stream_probe(h, ns='/fivebar'):
    box = []
    h.probe('stream_probe', ns.strip('/')).create_subscription(
        JointTrajectory, f'{ns}/joint_trajectory', box.append,
        QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
    return box


def test_stream_cycle_events_and_stop_within_limits(harness, tmp_path):
    _synthesis(harness, tmp_path, cycle_s=8.0)
    # In one process the probe's executor cannot take 500 messages a second; the motor-rate
    # figures are measured with the nodes as processes (test_node_processes.py).
    traj = harness.add(TrajectoryNode(context=harness.context, parameter_overrides=[
        Parameter('motor_rate_hz', value=100), Parameter('lookahead_s', value=0.1)]))
    stream = _stream_probe(harness)
    events = _latest(harness, '/fivebar/cycle_event', String, qos=10)
    suction = _latest(harness, '/fivebar/suction', Bool,
                      qos=QoSProfile(depth=20, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    states = _latest(harness, '/fivebar/cycle_state', String, qos=10)
    wait_for(lambda: len(events) >= 5, 120.0, 'five cycle events')
    names = [e.data for e in events]
    if names[0] == 'place:M':  # the probe matched just after the first pick
        names.insert(0, 'pick:P')
    assert names[:4] == ['pick:P', 'place:M', 'pick:P', 'place:N']
    assert {s.data for s in suction} == {True, False}  # on at the picks, off at the places
    msg = stream[-1]
    assert len(msg.points) == 11 and seconds(msg.points[10].time_from_start) == pytest.approx(0.1)
    probe = harness.probe('stopper')
    assert harness.call(probe, Trigger, '/fivebar/trajectory/stop').success
    wait_for(lambda: json.loads(states[-1].data)['state'] == 'holding', 60.0, 'holding after stop')
    n = len(stream)
    wait_for(lambda: len(stream) > n + 20, 60.0, 'stream goes on while holding')
    last = stream[-1].points[0]
    assert np.abs(last.velocities).max() == 0.0
    msgs = list(stream)
    t = np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in msgs])
    pos = np.array([m.points[0].positions for m in msgs]).T
    keep = np.concatenate([[True], np.diff(t) > 1e-4])
    vmax, amax, _ = finite_difference_peaks(t[keep], pos[:, keep])
    lim = ServoLimits()
    assert (vmax <= lim.max_velocity * 1.05).all() and (amax <= lim.max_acceleration * 1.2).all()
    assert traj.seq.packages >= 2


def test_two_cells_side_by_side_without_crosstalk(harness, tmp_path):
    _synthesis(harness, tmp_path / 'c1', ns='/cell1')
    _synthesis(harness, tmp_path / 'c2', ns='/cell2')
    for ns in ('/cell1', '/cell2'):
        harness.add(TrajectoryNode(context=harness.context, cli_args=['--ros-args', '-r', f'__ns:={ns}']))
    s1 = _latest(harness, '/cell1/cycle_state', String, qos=10)
    s2 = _latest(harness, '/cell2/cycle_state', String, qos=10)
    wait_for(lambda: s1 and s2 and json.loads(s2[-1].data)['state'] == 'cycling', 120.0, 'both cells cycling')
    probe = harness.probe('cell2_operator')
    assert harness.call(probe, Trigger, '/cell2/trajectory/stop').success
    wait_for(lambda: json.loads(s2[-1].data)['state'] == 'holding', 60.0, 'cell 2 holding')
    assert json.loads(s1[-1].data)['state'] in ('starting', 'cycling')
    assert probe.count_publishers('/cell1/joint_trajectory') == 1
    assert probe.count_publishers('/cell2/joint_trajectory') == 1
    assert probe.count_publishers('/fivebar/joint_trajectory') == 0


def _by_ns(arr):
    return {(m.ns, m.id): m for m in arr.markers}


def test_markers_draw_the_linkage_path_crate_and_carried_package(harness, tmp_path):
    _synthesis(harness, tmp_path, cycle_s=6.0)
    mechs = _latest(harness, '/fivebar/mechanism', String)
    traj = TrajectoryNode(context=harness.context, parameter_overrides=[
        Parameter('motor_rate_hz', value=100), Parameter('markers_rate_hz', value=20)])
    harness.add(traj)
    assert traj._markers_timer is None  # no view open: no markers work
    view = harness.probe('markers_view')
    markers: list[MarkerArray] = []
    sub = view.create_subscription(MarkerArray, '/fivebar/markers', markers.append, 10)
    events = _latest(harness, '/fivebar/cycle_event', String, qos=10)
    wait_for(lambda: markers, 120.0, 'markers')
    doc = json.loads(wait_for(lambda: mechs and mechs[-1], 60.0, 'mechanism').data)
    mech, path = doc['mechanism'], doc['desired_path']
    n0 = len(markers)
    carried = []
    wait_for(lambda: len(events) >= 2, 60.0, 'pick and place')
    # they keep coming (at 20 Hz asked; the rate a host achieves is bench's)
    wait_for(lambda: len(markers) > n0 + 5, 120.0, 'markers go on')
    static_at = []
    for arr in list(markers):
        m = _by_ns(arr)
        assert {m_.header.frame_id for m_ in arr.markers} == {'fivebar'}
        links = [np.array([p.x, p.y]) for p in m[('links', 0)].points]  # AF, AB, FE, DE (LINK_ORDER)
        assert len(links) == 8 and len(m[('links', 0)].colors) == 8
        a, b, f, e = links[2], links[3], links[4], links[5]
        assert np.hypot(*(b - a)) == pytest.approx(mech['L1'] / 1000, abs=1e-6)  # mm -> m
        assert np.hypot(*(e - f)) == pytest.approx(mech['L5'] / 1000, abs=1e-6)
        assert len(m[('coupler_bcd', 0)].points) == 3
        carried.append(m[('package', 0)].action == Marker.ADD)
        if ('desired_path', 0) in m:  # the static parts, once a second
            static_at.append(arr.markers[0].header.stamp.sec + arr.markers[0].header.stamp.nanosec * 1e-9)
            assert [m[('labels', k)].text for k in range(3)] == ['P', 'M', 'N']
            assert len(m[('desired_path', 0)].points) == len(path['points_mm'])
            assert len(m[('key_points', 0)].points) == len(path['key'])
            assert ('crate', 0) in m
            curve = ('coupler_curve', 0) in m  # once both the mechanism and the profile are in
    # the static parts again and again (once a second), each time complete
    assert len(static_at) >= 2 and curve, static_at
    assert any(carried) and not all(carried)  # in the cup between the pick and the place only
    wait_for(lambda: _by_ns(markers[-1])[('packed', 0)].action == Marker.ADD, 60.0, 'the first package in the crate')
    view.destroy_subscription(sub)  # the view closes: the markers stop (checked at 5 Hz)
    wait_for(lambda: traj._markers_timer is None, 30.0, 'no markers timer once nobody subscribes')
