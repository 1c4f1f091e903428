"""can_bridge_node: drives the two crank servos over CANopen CiA 402 (CSP) from the setpoint stream.

Topics and services (relative; /fivebar by default):
  joint_trajectory      in   trajectory_msgs/JointTrajectory from trajectory_node. Best effort,
                             keep last 32: the newest setpoint is all that matters, and a
                             best-effort subscriber never asks the publisher to resend old ones;
                             deep enough that another publisher's burst does not push it out.
                             No executor callback per message: the native feedback path
                             (native/feedback.hpp) takes the newest one as often as the
                             look-ahead needs (a quarter of it, at most every 8 ms), and
                             follows one publisher only.
  joint_states          out  sensor_msgs/JointState from the TPDOs (rad, rad/s) at
                             joint_states_rate_hz, published by the
                             native feedback path. Reliable, keep last 10.
  can_bridge/state      out  std_msgs/String JSON {state, reason, position}. Transient local,
                             depth 1. trajectory_node listens: on "fault" it holds; on "ready"
                             (drives enabled at `position`) it restarts from there through its
                             jerk-limited start, which is how a recovery restarts the motion.
  /diagnostics          out  diagnostic_msgs/DiagnosticArray, 1 Hz: bus and both drives.
  can_bridge/recover    srv  std_srvs/Trigger: fault reset, re-enable, hold until the stream
                             starts at the actual position.
  sim/crank_ab/fault,
  sim/crank_fe/fault    srv  std_srvs/SetBool (simulate only): raise or clear a drive fault.

A lifecycle node, as ros2_control's hardware components and ros2_canopen's drivers are:
  configure   bus open, SDO set-up, NMT start, the cycle on (the drives disabled, fed back);
  activate    enable both drives: ready, then following the stream that starts where they are;
  deactivate  hold (quick stop while moving) and disable; the cycle goes on;
  cleanup     close (NMT stop, bus and log closed); shutdown the same from any state.
With `autostart` (the default) the node makes configure and activate itself; packing_cell and
the launch file set it false and drive the transitions. recover from unconfigured (a failed
bring-up) configures and activates again.

The cyclic CAN loop is the native motor core (drives/bridge.py, fivebar_packing/native/) on a
thread of its own in this process that never takes the GIL; so is the feedback path that feeds
it the setpoint windows and publishes joint_states (native/feedback.hpp). This node's Python owns
the bridge (bring-up, recover, limits), reports its state and names the refusals. Should this
process die, the drives stop on their own: they consume the core's heartbeat (0x1016) and
quick-stop when it ends (0x6007).
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import replace
from pathlib import Path
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory

from .._motor_core import Core, FeedbackPath
from ..config import shipped_config
from ..drives.bridge import BridgeConfig, BridgeState, BringUpError, CanBridge, sim_spec
from ..drives.setpoints import JointCalibration, JointLimits, SetpointError
from ..motion.trajectory import JOINTS
from ..realtime import name_native_thread, realtime_priority
from ..ros import params as prm
from ..ros.cdr import JointStateCdr
from ..ros.diagnostics import diagnostic_status
from ..ros.spin import PolledCallbackGroup, run_node
from ..ros.streams import describe_streams, publisher_nodes, stream_namer
from ..ros.windows import raw_to_window

# Best effort, keep-last: only each stream's newest window is used, and a late one is never resent.
# Keep-last is one history for every writer of the topic, so the depth is what keeps the followed
# stream's newest window in it at a take (every 8 ms, 4-8 windows of the stream at 500-1000 Hz)
# while another publisher floods the topic in bursts: 32, not 5, which an outside echo of the
# stream could fill between two takes (test_one_commander, under load).
SETPOINT_QOS = QoSProfile(depth=32, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT)
LATCHED = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
SHIPPED_EDS = 'hybrid_servo.eds'
FEEDBACK_PRIORITY = 15  # SCHED_FIFO of the native feedback thread where permitted, below the core's loop
# The owner's SCHED_FIFO where permitted: its bring-up and recover (SDO steps with timeouts, and
# canopen's notifier, which inherits it) progress on a loaded host.
OWNER_PRIORITY = 15
# The owner thread's state poll between requests: a state change is reported within it. The core
# holds the drives itself on a fault, so the report only tells trajectory_node to hold (or, on
# "ready", to restart) and the observers; 50 ms is soon enough for both, and a Python wake of
# the owner costs about 0.2 ms, 1 % of a core at 50 Hz.
OWNER_POLL_S = 0.05
AXES = ('crank_ab', 'crank_fe')  # parameter prefixes of the two drives
# A recover waits for a bring-up in progress and then its own (bring-up timeouts: 2 s boot-up and
# 0.5 s per SDO step and state, for each drive).
RECOVER_TIMEOUT_S = 60.0


class CanBridgeNode(LifecycleNode):
    def __init__(self, **kwargs: Any):
        super().__init__('can_bridge_node', namespace='fivebar', **kwargs)
        prm.str_param(self, 'interface', 'virtual', 'virtual (simulated drives) or socketcan (a real cell)',
                      read_only=True)
        prm.str_param(self, 'channel', 'can0', 'CAN channel (socketcan: can0; virtual: a name in the CAN log)',
                      read_only=True)
        prm.int_param(self, 'bitrate', 1_000_000, 10_000, 1_000_000, 'bus bitrate, bit/s', read_only=True)
        prm.bool_param(self, 'simulate', True, "simulated drives on the motor core's in-process bus",
                       read_only=True)
        prm.int_param(self, 'motor_rate_hz', 500, 50, 1000, 'SYNC rate, Hz', read_only=True)
        for axis, node_id, direction in (('crank_ab', 1, 1), ('crank_fe', 2, 1)):
            prm.int_param(self, f'{axis}.node_id', node_id, 1, 127, f'{axis}: CANopen node id', read_only=True)
            prm.int_param(self, f'{axis}.counts_per_rev', 10000, 1, 1 << 24, f'{axis}: encoder counts per motor turn',
                          read_only=True)
            prm.float_param(self, f'{axis}.gear_ratio', 1.0, 0.001, 1000.0, f'{axis}: motor turns per crank turn',
                            read_only=True)
            prm.int_param(self, f'{axis}.direction', direction, -1, 1, f'{axis}: +1 or -1, sign of counts per +theta',
                          read_only=True)
            prm.int_param(self, f'{axis}.zero_offset', 0, -(1 << 31), (1 << 31) - 1,
                          f'{axis}: drive count at theta = 0', read_only=True)
            prm.float_param(self, f'{axis}.position_min', -1e6, -1e6, 1e6, f'{axis}: lowest setpoint, rad')
            prm.float_param(self, f'{axis}.position_max', 1e6, -1e6, 1e6, f'{axis}: highest setpoint, rad')
        prm.float_param(self, 'max_velocity', 6.0, 0.01, 200.0, 'refuse setpoints faster than this, rad/s')
        prm.float_param(self, 'max_acceleration', 40.0, 0.01, 1e4, 'refuse setpoints accelerating more, rad/s^2')
        prm.float_param(self, 'quick_stop_deceleration', 80.0, 0.1, 1e5, 'drive quick stop ramp (0x6085), rad/s^2',
                        read_only=True)
        prm.float_param(self, 'watchdog_s', 0.1, 0.002, 10.0,
                        'no fresh setpoint within this: quick stop if moving, hold at rest, s')
        prm.float_param(self, 'following_error_limit', 0.2, 0.001, 10.0, 'fault above this following error, rad')
        prm.float_param(self, 'heartbeat_period_s', 0.1, 0.01, 10.0, 'drive heartbeat producer time (0x1017), s',
                        read_only=True)
        prm.float_param(self, 'heartbeat_timeout_s', 0.35, 0.02, 30.0, 'fault if a heartbeat is older, s')
        prm.float_param(self, 'feedback_timeout_s', 0.05, 0.002, 10.0, 'fault if no TPDO for this long, s')
        prm.float_param(self, 'rearm_tolerance', 0.02, 0.0001, 1.0,
                        'after ready/recover, follow a stream only if it starts this close to the actual position, rad')
        prm.float_param(self, 'starve_grace_s', 0.04, 0.0, 10.0,
                        'past the look-ahead, carry on at the last velocity this long before a quick stop, s')
        prm.str_param(self, 'can_log_file', '', 'log every frame sent and received (.log candump, .asc, .blf); "" off',
                      read_only=True)
        prm.str_param(self, 'eds_file', '', 'drive EDS; "" = the shipped config/hybrid_servo.eds', read_only=True)
        prm.int_param(self, 'joint_states_rate_hz', 125, 10, 1000,
                      'joint_states rate, Hz (125: a margin over the 100 Hz a monitor may rely on)', read_only=True)
        prm.float_param(self, 'sim_lag_s', 0.004, 0.0, 0.5, 'simulated drives: first-order following lag, s',
                        read_only=True)
        prm.str_param(self, 'sim_load_file', '', 'simulated drives: the load of this mechanism file (a shipped '
                      'config name, a path, or a state.json) under config/servo.yaml; "" = the lag alone',
                      read_only=True)
        prm.str_list_param(self, 'joint_names', list(JOINTS), 'crank AB (theta1), crank FE (theta5)')
        prm.bool_param(self, 'autostart', True, 'configure and activate at start; false: a lifecycle manager does '
                       '(packing_cell, the launch file)', read_only=True)
        self.cfg = self._config({})
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        self.state_pub = self.create_publisher(String, 'can_bridge/state', LATCHED)
        self.joint_pub = self.create_publisher(JointState, 'joint_states', 10)
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._fault = ''
        self.last_refusal = ''
        self.simulate = bool(self.get_parameter('simulate').value)
        sim = sim_spec(self.get_parameter('sim_lag_s').value,
                       self.get_parameter('sim_load_file').value) if self.simulate else None
        self._stream_mark = (time.monotonic(), 0)
        self._owner_wakes = 0
        # One owner: the owner thread brings the bridge up and is the only thread that changes
        # it (recover, which may replace its core; fault injection; new limits). Service and
        # parameter callbacks hand it requests through this queue (docs/architecture.md).
        self._requests: queue.SimpleQueue[tuple[Callable[[], Any], Future[Any]]] = queue.SimpleQueue()
        self.bridge = CanBridge(self.cfg, sim, on_state=self._on_bridge_state)
        # The native feedback path takes the setpoints and publishes joint_states, serialised from
        # a template (joint_names is fixed once the node runs: live changes take only limits and
        # timeouts); the executor never runs a callback per setpoint message (PolledCallbackGroup).
        self._setpoints = self.create_subscription(JointTrajectory, 'joint_trajectory', lambda _: None, SETPOINT_QOS,
                                                   callback_group=PolledCallbackGroup(), raw=True)
        joint_cdr = JointStateCdr(self.cfg.names)
        self._feedback = FeedbackPath(self._setpoints.handle.pointer, self.joint_pub.handle.pointer,
                                      list(self.cfg.names), joint_cdr.template, joint_cdr.pos_at, joint_cdr.vel_at,
                                      1.0 / self.get_parameter('joint_states_rate_hz').value, FEEDBACK_PRIORITY)
        self._fed: Core | None = None  # the core the feedback path feeds: kept alive until the next attach
        self._attach()
        # recover may make lifecycle transitions: in the group of the lifecycle services (the
        # default one), never beside a change_state; it waits for the core, not beside the reports.
        services = self.default_callback_group
        self.create_service(Trigger, 'can_bridge/recover', self._recover, callback_group=services)
        if self.simulate:
            for axis, j in zip(AXES, self.cfg.joints, strict=True):
                self.create_service(SetBool, f'sim/{axis}/fault', self._sim_fault(j.name), callback_group=services)
        reports = MutuallyExclusiveCallbackGroup()
        self.create_timer(1.0, self._publish_diagnostics, callback_group=reports)
        self._running = True
        self._is_active = False
        self._configured = False  # lifecycle inactive or active
        self._autostart = bool(self.get_parameter('autostart').value)
        self._thread = threading.Thread(target=self._run, name='can_bridge_owner', daemon=True)
        self._feedback.start()
        self._thread.start()

    @property
    def _active(self) -> bool:
        """Lifecycle active: the feedback path hands setpoints to the core."""
        return self._is_active

    @_active.setter
    def _active(self, active: bool) -> None:
        self._is_active = active
        self._feedback.set_active(active)

    def _attach(self) -> None:
        """Feed the bridge's core, should a recover from closed have replaced it."""
        core = self.bridge.core
        if core is not self._fed:
            self._feedback.attach(core)  # returns once the feedback thread no longer uses the old one
            self._fed = core

    @property
    def stream_count(self) -> int:
        """Setpoint messages taken (diagnostics: the stream rate)."""
        return self._feedback.counters()['taken']

    @property
    def refused(self) -> int:
        """Setpoint messages refused here, unreadable (the core counts what it refuses itself)."""
        return self._feedback.counters()['unreadable']

    @property
    def wakes(self) -> int:
        """Loop turns of the owner and the feedback thread: a few hundred a second, whatever the state."""
        return self._owner_wakes + self._feedback.counters()['wakes']

    # -- lifecycle: each transition runs on the owner thread --------------------------------------
    def _on_owner(self, fn: Callable[[], Any]) -> Any:
        if threading.current_thread() is self._thread:
            return fn()
        fut = self._to_owner(fn)
        try:
            return fut.result(RECOVER_TIMEOUT_S)
        except TimeoutError:
            fut.cancel()  # not run later, behind the caller's back (if it has not started)
            raise

    def _transition(self, name: str, fn: Callable[[], Any], bring_up: bool = False) -> TransitionCallbackReturn:
        try:
            self._on_owner(fn)
        except BringUpError as exc:
            text = str(exc)
            if bring_up:
                self._on_bridge_state(BridgeState.FAULT, text if text.startswith('bring-up failed') else
                                      f'bring-up failed: {text}')
            else:
                self.get_logger().error(f'{name} failed: {text}')
            # A failed bring-up step closed the bus: through error processing back to unconfigured,
            # so that lifecycle and bridge agree (configure, or recover, brings it up again).
            closed = self.bridge.state == BridgeState.CLOSED
            failed = TransitionCallbackReturn.ERROR if closed and name != 'configure' else None
            return failed or TransitionCallbackReturn.FAILURE
        except TimeoutError:
            self.get_logger().error(f'{name}: the bridge did not take the request within {RECOVER_TIMEOUT_S} s')
            return TransitionCallbackReturn.FAILURE
        self.get_logger().info(f'lifecycle: {name} done')
        return TransitionCallbackReturn.SUCCESS

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        ret = self._transition('configure', self.bridge.configure, bring_up=True)
        self._configured = ret == TransitionCallbackReturn.SUCCESS
        return ret

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        # from a fault (deactivated while in it): the recover walk, else the enable walk
        def enable() -> Any:
            return self.bridge.recover() if self.bridge.state == BridgeState.FAULT else self.bridge.enable()
        ret = self._transition('activate', enable, bring_up=True)
        self._active = ret == TransitionCallbackReturn.SUCCESS
        return ret

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._active = False  # no more windows to the core from here on
        # In a fault (also one that comes during the disable) both drives are stopped already,
        # and stay so until activate recovers them.
        def disable() -> Any:
            if self.bridge.state == BridgeState.FAULT:
                return None
            try:
                return self.bridge.disable()
            except BringUpError:
                if self.bridge.state == BridgeState.FAULT:
                    return None
                raise
        ret = self._transition('deactivate', disable)
        self._active = ret == TransitionCallbackReturn.FAILURE  # refused: still active, still following
        return ret

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._active = self._configured = False
        return self._transition('cleanup', self.bridge.close)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._active = self._configured = False
        return self._transition('shutdown', self.bridge.close)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._active = self._configured = False
        self._transition('error processing', self.bridge.close)
        return TransitionCallbackReturn.SUCCESS  # back to unconfigured: configure may follow

    # -- parameters ---------------------------------------------------------------------------
    def _config(self, changes: dict[str, Any]) -> BridgeConfig:
        """BridgeConfig from the parameters with `changes` applied; ValueError names a problem."""
        def v(name: str) -> Any:
            return changes[name] if name in changes else self.get_parameter(name).value
        names = tuple(v('joint_names'))
        if len(names) != 2 or len(set(names)) != 2:
            raise ValueError(f'joint_names must be two different names, got {list(names)}')
        def joint(a: str, n: str) -> JointCalibration:
            return JointCalibration(name=n, node_id=v(f'{a}.node_id'), counts_per_rev=v(f'{a}.counts_per_rev'),
                                    gear_ratio=v(f'{a}.gear_ratio'), direction=v(f'{a}.direction'),
                                    zero_offset=v(f'{a}.zero_offset'))
        joints = (joint(AXES[0], names[0]), joint(AXES[1], names[1]))
        lo = tuple(v(f'{a}.position_min') for a in AXES)
        hi = tuple(v(f'{a}.position_max') for a in AXES)
        for a, low, high in zip(AXES, lo, hi, strict=True):
            if low >= high:
                raise ValueError(f'{a}.position_min ({low}) must be below {a}.position_max ({high})')
        limits = JointLimits(position_min=lo, position_max=hi, max_velocity=v('max_velocity'),
                             max_acceleration=v('max_acceleration'))
        try:
            eds = Path(v('eds_file')) if v('eds_file') else shipped_config(SHIPPED_EDS)
        except FileNotFoundError as exc:
            raise ValueError(str(exc)) from None
        if not eds.is_file():
            raise ValueError(f'no such EDS file: {eds}')
        return BridgeConfig(
            joints=joints, eds=eds, limits=limits, interface=v('interface'), channel=v('channel'),
            bitrate=v('bitrate'), motor_rate_hz=v('motor_rate_hz'), watchdog_s=v('watchdog_s'),
            following_error_limit=v('following_error_limit'), heartbeat_period_s=v('heartbeat_period_s'),
            heartbeat_timeout_s=v('heartbeat_timeout_s'), feedback_timeout_s=v('feedback_timeout_s'),
            quick_stop_deceleration=v('quick_stop_deceleration'), rearm_tolerance=v('rearm_tolerance'),
            starve_grace_s=v('starve_grace_s'),
            can_log_file=v('can_log_file'))

    def _check_parameters(self, changes: list[Any]) -> SetParametersResult:
        try:
            self._config({p.name: p.value for p in changes})
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, changes: list[Any]) -> None:
        new = self._config({})
        live = {f: getattr(new, f) for f in ('watchdog_s', 'following_error_limit', 'heartbeat_timeout_s',
                                             'feedback_timeout_s', 'rearm_tolerance', 'starve_grace_s', 'limits')}
        self.cfg = cfg = replace(self.cfg, **live)
        self._to_owner(lambda: self.bridge.update_config(cfg))  # the core takes it whole at its next period

    # -- state ---------------------------------------------------------------------------------
    def _on_bridge_state(self, state: BridgeState, reason: str) -> None:
        if state == BridgeState.FAULT:
            self._fault = reason
            self.get_logger().error(f'FAULT: {reason}' + ('; call can_bridge/recover' if 'bring-up' in reason else ''))
        else:
            if state == BridgeState.READY:
                self._fault = ''
            self.get_logger().info(f'{state}: {reason}')
        doc = {'state': state.value, 'reason': reason, 'position': self.bridge.positions(),
               'joint_names': list(self.cfg.names)}
        try:
            self.state_pub.publish(String(data=json.dumps(doc)))
        except Exception:  # the context went down (Ctrl-C)
            pass

    # -- the owner thread ----------------------------------------------------------------------
    def _run(self) -> None:
        name_native_thread('bridge-owner')
        realtime_priority(OWNER_PRIORITY)
        if self._autostart:
            try:
                if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                    self.trigger_activate()
            except Exception as exc:
                # The context went down during the bring-up (Ctrl-C: rcl cannot publish the
                # transition event; destroy_node closes the bridge as usual), or a transition from
                # outside came first (recover, change_state): the owner thread goes on.
                if self.context.ok():
                    self.get_logger().warning(f'autostart: {exc}')
        while self._running:
            self._owner_wakes += 1
            try:
                self._serve(self._requests.get(timeout=OWNER_POLL_S))
            except queue.Empty:
                pass
            self._attach()  # a recover from closed may have replaced the core: fed from now on
            self.bridge.poll()  # reports a state change (can_bridge/state)
            self._name_refusals()

    def _to_owner(self, fn: Callable[[], Any]) -> Future[Any]:
        """Run fn on the owner thread (the bridge's one owner), after its current request."""
        fut: Future[Any] = Future()
        if not self._running or not self._thread.is_alive():
            fut.set_exception(TimeoutError('the bridge is shut down (its owner thread has ended)'))
            return fut
        self._requests.put((fn, fut))
        return fut

    def _serve(self, request: tuple[Callable[[], Any], Future[Any]]) -> None:
        fn, fut = request
        if not fut.set_running_or_notify_cancel():
            return  # the caller gave up waiting
        try:
            fut.set_result(fn())
        except BaseException as exc:  # handed to the caller, which answers with it
            fut.set_exception(exc)

    def _name_refusals(self) -> None:
        """Name what the feedback path refused since the last look: an unreadable message by what
        is wrong with it, a window of another stream by that stream."""
        refusals = self._feedback.pop_refusals()
        if not refusals:
            return
        namer = stream_namer(self._feedback.streams())
        for stream, why, other_stream, raw in refusals:
            name = namer(stream)
            if raw is not None:
                try:
                    raw_to_window(raw, self.cfg.names, self.cfg.limits)
                    why = 'not a window of the two joints'
                except SetpointError as exc:
                    why = str(exc)
                why = f'{why} (from {name})'
            elif other_stream:
                why = f'{name}: {why}'
            self._refuse(why)

    def _refuse(self, why: str) -> None:
        self.last_refusal = why
        self.get_logger().warning(f'setpoint refused, not sent: {why}', throttle_duration_sec=1.0)

    def _recover(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if not self._configured:  # unconfigured after a failed bring-up: configure (and activate) again
            try:
                ok = self.trigger_configure() == TransitionCallbackReturn.SUCCESS
                if ok and self._autostart:
                    ok = self.trigger_activate() == TransitionCallbackReturn.SUCCESS
                    response.message = 'brought up again'
                else:  # a lifecycle manager activates (the launch file does on configuring -> inactive)
                    response.message = 'configured again: activate it (lifecycle)'
                if not ok:
                    response.message = f'recover failed: {self._fault}'
            except Exception as exc:  # e.g. the start's own configure is still under way
                ok = False
                response.message = f'recover refused: no transition possible now ({exc})'
            response.success = ok
            self.get_logger().info(response.message)
            return response
        if not self._active:
            response.success = False
            response.message = ('recover refused: the bridge is inactive (lifecycle); activate brings the drives up, '
                                'from a fault through the recover walk')
            return response
        try:
            # On the owner thread: a recover never runs beside a bring-up or the feedback path.
            response.message = self._to_owner(self.bridge.recover).result(RECOVER_TIMEOUT_S)
            response.success = True
        except BringUpError as exc:
            response.success = False
            response.message = f'recover failed: {exc}'
        except TimeoutError:
            response.success = False
            response.message = f'recover failed: the bridge did not take the request within {RECOVER_TIMEOUT_S} s'
        self.get_logger().info(response.message)
        return response

    def _sim_fault(self, name: str) -> Any:
        def handler(request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
            try:
                response.success, text = self._to_owner(
                    lambda: self.bridge.sim(name, 'set_fault', bool(request.data))).result(RECOVER_TIMEOUT_S)
            except TimeoutError:
                response.success, text = False, f'the bridge did not take the request within {RECOVER_TIMEOUT_S} s'

            response.message = (f'simulated {name} drive fault {"raised" if request.data else "cleared"}'
                                if response.success else text)
            return response
        return handler

    # -- reports ------------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        st = self.bridge.snapshot(timing=True)
        state = st['state']
        fqn = self.get_fully_qualified_name()
        if state == 'fault' or self._fault:
            level, message = 'ERROR', self._fault or st['reason']
        else:
            level, message = ('WARN' if state == 'init' else 'OK'), f"{state}: {st['reason']}"
        keys = ('frames', 'error_frames', 'syncs', 'late_syncs', 'missed_syncs', 'starved_periods', 'realtime',
                'bad_frames', 'unknown_frames', 'log_dropped')
        values: dict[str, Any] = {'state': state, 'interface': self.cfg.interface, 'channel': self.cfg.channel,
                                  'bitrate': self.cfg.bitrate, 'bus_load': f"{st['bus_load']:.4f}",
                                  'sync_p99_late_ms': f"{st['sync_p99_late_ms']:.3f}",
                                  'setpoint_age_p50_ms': f"{st['setpoint_age_p50_ms']:.3f}",
                                  'setpoint_age_p99_ms': f"{st['setpoint_age_p99_ms']:.3f}"}
        values.update({k: st[k] for k in keys})
        values['last_bad_frame'] = st['last_bad_frame'] or 'none'
        t_mark, n_mark = self._stream_mark
        now, taken = time.monotonic(), self.stream_count
        self._stream_mark = (now, taken)
        values['stream_rate_hz'] = f'{(taken - n_mark) / max(now - t_mark, 1e-6):.1f}'
        values.update({'refused_setpoints': self.refused + st['refused'],
                       'last_refusal': self.last_refusal or st['last_refusal'],
                       'waiting': st['waiting'] if state == 'ready' else '',
                       'setpoint_publishers': self._setpoint_publishers()})
        statuses = [diagnostic_status(f'{fqn}: CAN bus', level, message, values,
                                      hardware_id=f'{self.cfg.interface}:{self.cfg.channel}')]
        for a in st['axes']:
            drive_level = 'ERROR' if a['statusword'] & 0x08 or state == 'fault' else level
            statuses.append(diagnostic_status(f"{fqn}: {a['name']} drive", drive_level, a['cia402_state'], {
                'node_id': a['node_id'], 'cia402_state': a['cia402_state'], 'statusword': f"0x{a['statusword']:04X}",
                'position_rad': f"{a['position']:.6f}", 'velocity_rad_s': f"{a['velocity']:.6f}",
                'following_error_rad': f"{a['following_error']:.6f}", 'last_emcy': a['last_emcy'] or 'none',
                'heartbeat_age_s': f"{a['heartbeat_age_s']:.3f}", 'nmt_state': a['nmt_state'], 'tpdos': a['tpdos']},
                hardware_id=f"node {a['node_id']}"))
        msg = DiagnosticArray(status=statuses)
        msg.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(msg)

    def _setpoint_publishers(self) -> str:
        """Who publishes setpoints, by node; more than one is named as a warning."""
        names = publisher_nodes(self, self._setpoints.topic_name)
        return ', '.join(names) if len(names) <= 1 else f'{len(names)} publishers ({", ".join(names)}): ' \
            f'{describe_streams(self._feedback.streams(), self._feedback.followed)}'

    def destroy_node(self) -> None:
        self._running = False
        if self._thread.is_alive():
            self._thread.join(5.0)
        self._feedback.stop()  # before rclpy frees the subscription and publisher it uses
        self.bridge.on_state = None  # the context may be down already (Ctrl-C): no more logging
        self.bridge.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    # Two threads: a recover (which waits for the core's walk) never holds up the reports.
    run_node('can_bridge_node', CanBridgeNode, lambda: MultiThreadedExecutor(num_threads=2), args)


if __name__ == '__main__':
    main()
