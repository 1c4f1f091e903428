"""can_bridge_node in-process (the native motor core on a thread of its own, the simulated drives
on its in-process bus): parameters, state, diagnostics, simulated faults, a failed bring-up and
recovery over ROS, and a clean close (also with the context already down, as after Ctrl-C)."""

import json
import threading
import time

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.context import Context
from rclpy.parameter import Parameter
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger

import fivebar_packing._motor_core as mc
import fivebar_packing.drives.bridge as bridge_module
from fivebar_packing.drives.bridge import BridgeState
from fivebar_packing.nodes.can_bridge_node import CanBridgeNode

from ..support.rclpy_harness import wait_for
from .test_nodes import LATCHED


@pytest.fixture
def thread_errors():
    """Exceptions that end any thread (the feedback thread above all) during the test."""
    errors, old = [], threading.excepthook
    threading.excepthook = lambda a: errors.append(f'{a.thread.name if a.thread else "?"}: {a.exc_type.__name__}: '
                                                   f'{a.exc_value}')
    try:
        yield errors
    finally:
        threading.excepthook = old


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


def _diagnostics(h):
    box = []
    h.probe('diag_probe').create_subscription(DiagnosticArray, '/diagnostics', box.append, 10)
    return box


def _cycling(node):
    """The core's loop runs: its SYNC count goes on growing (generous: only a hang fails)."""
    n = node.bridge.poll().syncs
    wait_for(lambda: node.bridge.poll().syncs > n + 10, 10.0, 'the motor core stopped cycling')


def _silent_fe_sdo(monkeypatch, made=None):
    """crank_fe's SDO server silent from the start: every bring-up fails at its first SDO step
    until `sim('crank_fe', 'silence_sdo', False)`. The buses made are appended to `made`."""
    real_sim_bus = bridge_module.sim_bus

    def silent_fe(cfg, sim, node_ids=None):
        bus = real_sim_bus(cfg, sim, node_ids)
        bus.drive(cfg.joints[1].node_id).silence_sdo(True)
        if made is not None:
            made.append(bus)
        return bus
    monkeypatch.setattr(bridge_module, 'sim_bus', silent_fe)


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


def test_sim_load_file_gives_the_simulated_drives_the_load_and_a_bad_one_stops_the_start(harness, request):
    """(The node's default '' is the lag alone: every other test here.)"""
    spec = _bridge(harness, request, sim_load_file='paper_mechanism.yaml').bridge.sim_spec
    assert spec.load is not None and spec.load.name.startswith('Yaskawa')
    with pytest.raises(ValueError, match=r'no_such_mechanism\.yaml'):
        _bridge(harness, request, sim_load_file='no_such_mechanism.yaml')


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
    assert node.bridge.state == BridgeState.READY
    _cycling(node)


def test_a_failed_bring_up_publishes_the_fault_and_recover_brings_up_again(harness, request, monkeypatch,
                                                                           thread_errors):
    """crank_fe's SDO server silent from the start: bring-up fails naming the drive and the step,
    the node says so on can_bridge/state and /diagnostics and keeps running; once the drive
    answers, recover brings both up again."""
    made: list = []
    _silent_fe_sdo(monkeypatch, made)
    node = _bridge(harness, request)
    states, diags = _states(harness), _diagnostics(harness)
    probe = harness.probe('operator')
    wait_for(lambda: _state(states) == 'fault', 30.0, 'the bring-up fault on can_bridge/state')
    reason = json.loads(states[-1].data)['reason']
    assert reason.startswith('bring-up failed') and 'crank_fe' in reason, reason
    wait_for(lambda: diags and diags[-1].status[0].level == DiagnosticStatus.ERROR, 5.0, 'diagnostics at ERROR')
    assert 'bring-up failed' in diags[-1].status[0].message and 'crank_fe' in diags[-1].status[0].message
    # the feedback thread idles at its rates in the fault too (it once spun here, a core a cell)
    w0 = node.wakes
    time.sleep(1.0)
    assert node.wakes - w0 < 2000, f'{node.wakes - w0} loop turns in 1 s'
    still = harness.call(probe, Trigger, '/fivebar/can_bridge/recover')
    assert not still.success and 'crank_fe' in still.message, still.message
    assert _state(states) == 'fault'

    ok, text = node.bridge.sim('crank_fe', 'silence_sdo', False)
    assert ok, text
    res = harness.call(probe, Trigger, '/fivebar/can_bridge/recover')
    assert res.success, res.message
    wait_for(lambda: _state(states) == 'ready', 10.0, 'ready after the second bring-up')
    wait_for(lambda: diags[-1].status[0].level == DiagnosticStatus.OK, 5.0, 'diagnostics OK after the bring-up')
    assert len(made) == 1, 'the bring-up again reuses the simulated drives'
    _cycling(node)
    assert not thread_errors, thread_errors


def test_destroy_node_closes_cleanly_also_after_the_context_went_down(request, thread_errors):
    """As after Ctrl-C in run_node: the context goes down first (publishing fails from then on),
    the feedback thread lives on without an error until destroy_node, which stops it and closes
    the bridge (drives disabled, the core's loop stopped)."""
    ctx = Context()
    rclpy.init(context=ctx)
    node = None
    try:
        node = CanBridgeNode(context=ctx, parameter_overrides=[Parameter('channel', value=f'node_{request.node.name}')])
        wait_for(lambda: node.bridge.state == BridgeState.READY, 20.0, 'drives ready')
        rclpy.shutdown(context=ctx)
        time.sleep(0.5)  # the feedback thread goes on, publishing into a context that is down
        assert node._thread.is_alive(), thread_errors
        node.destroy_node()
        assert not node._thread.is_alive()
        assert node.bridge.state == BridgeState.CLOSED
        assert not node.bridge.loop.running
        assert not node.bridge.poll().cyclic
        assert not thread_errors, thread_errors
    finally:
        if node is not None and node._thread.is_alive():
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_recover_from_closed_replaces_the_core_on_the_owner_thread_only(harness, request, monkeypatch,
                                                                       thread_errors):
    """A failed bring-up leaves the bridge CLOSED; recover then builds a new core and brings it up.
    Every Python call that changes a core (commands, frames out, configuration), of the first core
    and of the new one, comes from one thread, the owner thread, also while the recover runs: never
    from the service's thread beside it. (The windows go in natively, through the core's mailbox,
    from the feedback path, which is fed the new core: the cell cycles on it.)"""
    callers: list[tuple[str, str]] = []  # (thread name, method)

    core_class = mc.Core

    def recorded(method):
        def call(self, *a):
            callers.append((threading.current_thread().name, method))
            return getattr(core_class, method)(self, *a)
        return call
    mutating = ('command', 'submit_window', 'send_frame', 'configure')
    RecordingCore = type('RecordingCore', (core_class,), {m: recorded(m) for m in mutating})

    _silent_fe_sdo(monkeypatch)
    monkeypatch.setattr(bridge_module.mc, 'Core', RecordingCore)
    node = _bridge(harness, request)
    states = _states(harness)
    probe = harness.probe('operator')
    wait_for(lambda: _state(states) == 'fault', 30.0, 'the bring-up fault on can_bridge/state')
    assert node.bridge.state == BridgeState.CLOSED
    first = node.bridge.core
    ok, text = node.bridge.sim('crank_fe', 'silence_sdo', False)
    assert ok, text
    res = harness.call(probe, Trigger, '/fivebar/can_bridge/recover')
    assert res.success, res.message
    wait_for(lambda: _state(states) == 'ready', 10.0, 'ready after the second bring-up')
    assert node.bridge.core is not first  # recover from CLOSED did build a new core
    threads = {name for name, _ in callers}
    assert threads == {'can_bridge_owner'}, sorted(set(callers))
    _cycling(node)
    assert not thread_errors, thread_errors


def _transition(h, probe, label):
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    return h.call(probe, ChangeState, '/fivebar/can_bridge_node/change_state',
                  ChangeState.Request(transition=Transition(label=label))).success


def _lifecycle_state(h, probe):
    from lifecycle_msgs.srv import GetState
    return h.call(probe, GetState, '/fivebar/can_bridge_node/get_state').current_state.label


def test_the_lifecycle_configure_activate_deactivate_cleanup(harness, request, thread_errors):
    """autostart false, as packing_cell starts it: nothing on the bus until configure; configure
    starts the cycle with the drives disabled, activate enables them (ready), deactivate disables
    them with the cycle going on, activate enables them again, cleanup closes, and configure and
    activate bring the bridge up again."""
    node = _bridge(harness, request, autostart=False)
    states = _states(harness)
    probe = harness.probe('manager')
    assert _lifecycle_state(harness, probe) == 'unconfigured'
    assert node.bridge.poll().syncs == 0 and node.bridge.state == BridgeState.INIT
    assert _transition(harness, probe, 'configure')
    assert _lifecycle_state(harness, probe) == 'inactive'
    _cycling(node)
    disabled = {mc.DriveState.SWITCH_ON_DISABLED}
    assert {a.cia402_state for a in node.bridge.poll().axes} == disabled
    assert _transition(harness, probe, 'activate')
    wait_for(lambda: _state(states) == 'ready', 10.0, 'ready after activate')
    assert {a.cia402_state for a in node.bridge.poll().axes} == {mc.DriveState.OPERATION_ENABLED}
    assert _transition(harness, probe, 'deactivate')
    assert _lifecycle_state(harness, probe) == 'inactive'
    assert node.bridge.state == BridgeState.INIT
    refused = harness.call(probe, Trigger, '/fivebar/can_bridge/recover')  # not behind the lifecycle's back
    assert not refused.success and 'inactive' in refused.message, refused.message
    assert node.bridge.state == BridgeState.INIT
    assert {a.cia402_state for a in node.bridge.poll().axes} == disabled
    _cycling(node)  # the cycle goes on: SYNC, heartbeats, feedback
    assert _transition(harness, probe, 'activate')
    wait_for(lambda: _state(states) == 'ready', 10.0, 'ready after the second activate')
    assert _transition(harness, probe, 'deactivate') and _transition(harness, probe, 'cleanup')
    assert _lifecycle_state(harness, probe) == 'unconfigured'
    assert node.bridge.state == BridgeState.CLOSED and not node.bridge.poll().cyclic
    assert _transition(harness, probe, 'configure') and _transition(harness, probe, 'activate')
    wait_for(lambda: _state(states) == 'ready', 10.0, 'ready after configure and activate again')
    _cycling(node)
    # a drive fault: deactivate leaves both stopped as they are; activate is the recover walk
    ok, text = node.bridge.sim('crank_ab', 'set_fault', True)
    assert ok, text
    wait_for(lambda: _state(states) == 'fault', 10.0, 'the drive fault')
    assert _transition(harness, probe, 'deactivate')
    assert not _transition(harness, probe, 'activate')  # the fault is still there: refused, inactive
    assert _lifecycle_state(harness, probe) == 'inactive' and node.bridge.state == BridgeState.FAULT
    node.bridge.sim('crank_ab', 'set_fault', False)
    assert _transition(harness, probe, 'activate')
    wait_for(lambda: _state(states) == 'ready', 10.0, 'ready after activate recovered the fault')
    assert not thread_errors, thread_errors


def test_a_recover_during_the_first_bring_up_is_answered_and_the_node_goes_on(harness, request, monkeypatch,
                                                                              thread_errors):
    """recover called while autostart's configure is still under way (crank_fe's SDO server
    silent, so configure waits for its timeout): an answer, not a crash of the service or of the
    feedback thread; once the drive answers, recover brings both up."""
    _silent_fe_sdo(monkeypatch)
    answered = threading.Event()
    real_configure = bridge_module.CanBridge.configure

    def held_configure(self):  # the start's configure waits until the early recover has its answer
        answered.wait(30.0)
        return real_configure(self)
    monkeypatch.setattr(bridge_module.CanBridge, 'configure', held_configure)
    node = _bridge(harness, request)
    states = _states(harness)
    probe = harness.probe('operator')
    early = harness.call(probe, Trigger, '/fivebar/can_bridge/recover')
    answered.set()
    assert not early.success and 'no transition possible now' in early.message, early.message
    wait_for(lambda: _state(states) == 'fault', 30.0, 'the bring-up fault')
    assert node._thread.is_alive()
    ok, text = node.bridge.sim('crank_fe', 'silence_sdo', False)
    assert ok, text
    res = harness.call(probe, Trigger, '/fivebar/can_bridge/recover')
    assert res.success, res.message
    wait_for(lambda: _state(states) == 'ready', 10.0, 'ready')
    assert not thread_errors, thread_errors


def test_packing_cells_lifecycle_manager_activates_also_after_a_configure_from_outside(harness, request):
    """packing_cell's BridgeLifecycle: configure and activate at the start; and, as the launch
    file does, an activate after a configure made by someone else (recover after a failed
    bring-up configures only, without autostart)."""
    from fivebar_packing.cli.cell import BridgeLifecycle

    _bridge(harness, request, autostart=False)
    states = _states(harness)
    manager_node = harness.probe('packing_cell')
    manager = BridgeLifecycle(manager_node, '/fivebar')
    wait_for(lambda: (manager.step(), manager.done == ['configure', 'activate'])[1], 20.0, 'configure, activate')
    wait_for(lambda: _state(states) == 'ready', 10.0, 'ready')
    probe = harness.probe('operator')
    assert _transition(harness, probe, 'deactivate') and _transition(harness, probe, 'cleanup')
    assert _transition(harness, probe, 'configure')  # from outside
    wait_for(lambda: (manager.step(), manager.done[-1:] == ['activate'] and len(manager.done) == 3)[1], 20.0,
             'the manager activating after the outside configure')
    wait_for(lambda: _state(states) == 'ready', 10.0, 'ready again')
    assert _lifecycle_state(harness, probe) == 'active'
