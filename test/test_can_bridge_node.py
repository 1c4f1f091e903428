"""can_bridge_node in-process (its CAN loop in a child process): parameters, state, diagnostics,
simulated faults and recovery over ROS."""

import json

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.parameter import Parameter
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger

from fivebar_packing.nodes.can_bridge_node import CanBridgeNode

from .rclpy_harness import Harness, wait_for
from .test_nodes import LATCHED


@pytest.fixture
def harness():
    h = Harness()
    yield h
    h.close()


def _bridge(h, request, **params):
    overrides = [Parameter('channel', value=f'node_{request.node.name}')]
    overrides += [Parameter(k, value=v) for k, v in params.items()]
    return h.add(CanBridgeNode(context=h.context, parameter_overrides=overrides))


def _states(h):
    box = []
    h.probe('state_probe').create_subscription(String, '/fivebar/can_bridge/state', box.append, LATCHED)
    return box


def _state(box):
    return json.loads(box[-1].data)['state'] if box else None


def test_parameters_are_checked_together_and_refused_with_a_reason(harness, request):
    node = _bridge(harness, request)
    bad = node.set_parameters([Parameter('heartbeat_timeout_s', value=0.05)])[0]
    assert not bad.successful and 'heartbeat_timeout_s' in bad.reason and 'heartbeat_period_s' in bad.reason
    swapped = node.set_parameters_atomically([Parameter('crank_ab.position_min', value=5.0),
                                              Parameter('crank_ab.position_max', value=4.0)])
    assert not swapped.successful and 'must be below' in swapped.reason
    assert not node.set_parameters([Parameter('bitrate', value=500000)])[0].successful  # read-only
    assert not node.set_parameters([Parameter('watchdog_s', value=100.0)])[0].successful  # out of range
    assert node.set_parameters([Parameter('watchdog_s', value=0.2)])[0].successful
    assert node.cfg.watchdog_s == 0.2


def test_parameters_that_do_not_fit_stop_the_start_with_the_reason(harness, request):
    with pytest.raises(ValueError, match='watchdog_s'):
        _bridge(harness, request, motor_rate_hz=50, watchdog_s=0.02)


def test_bring_up_fault_and_recover_over_ros(harness, request):
    node = _bridge(harness, request)
    states = _states(harness)
    diags = []
    probe = harness.probe('operator')
    probe.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    wait_for(lambda: _state(states) == 'ready', 20.0, 'drives ready')
    doc = json.loads(states[-1].data)
    assert len(doc['position']) == 2 and doc['joint_names'] == ['crank_ab', 'crank_fe']
    wait_for(lambda: diags and len(diags[-1].status) == 3 and diags[-1].status[0].level == DiagnosticStatus.OK,
             5.0, 'diagnostics at OK (1 Hz: the one before ready still says init)')
    bus = diags[-1].status[0]
    assert bus.name.endswith('CAN bus')
    assert {kv.key for kv in bus.values} >= {'bus_load', 'missed_syncs', 'error_frames', 'refused_setpoints'}
    drive = {kv.key: kv.value for kv in diags[-1].status[1].values}
    assert drive['cia402_state'] == 'operation enabled' and drive['last_emcy'] == 'none'

    res = harness.call(probe, SetBool, '/fivebar/sim/crank_fe/fault', SetBool.Request(data=True))
    assert res.success
    wait_for(lambda: _state(states) == 'fault', 5.0, 'fault')
    assert 'crank_fe' in json.loads(states[-1].data)['reason']
    wait_for(lambda: diags[-1].status[0].level == DiagnosticStatus.ERROR, 5.0, 'diagnostics at ERROR')
    assert 'crank_fe' in diags[-1].status[0].message
    still = harness.call(probe, Trigger, '/fivebar/can_bridge/recover')
    assert not still.success and 'crank_fe' in still.message
    harness.call(probe, SetBool, '/fivebar/sim/crank_fe/fault', SetBool.Request(data=False))
    ok = harness.call(probe, Trigger, '/fivebar/can_bridge/recover')
    assert ok.success, ok.message
    wait_for(lambda: _state(states) == 'ready', 5.0, 'ready again')
    wait_for(lambda: diags[-1].status[0].level == DiagnosticStatus.OK, 5.0, 'diagnostics OK again')
    assert node.bridge.alive
