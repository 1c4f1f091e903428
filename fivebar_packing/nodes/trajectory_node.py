"""trajectory_node: streams crank setpoints at the motor rate and sequences the pick/place cycle.

Topics (relative; /fivebar by default):
  joint_trajectory  out  trajectory_msgs/JointTrajectory at motor_rate_hz. header.stamp = time of
                         points[0], the setpoint now; points[1:] the look-ahead, k * lookahead_stride periods on.
                         QoS: reliable, keep-last 10, volatile. Reliable so that subscribers of
                         either reliability match (tools with default QoS, the CAN bridge with
                         best effort); keep-last so a slow subscriber never blocks the stream; the
                         look-ahead covers a lost or late message. header.frame_id is the
                         stream's identity, `<node>#<session>` (ros/streams.py): the CAN bridge
                         follows one stream and refuses every other. At its start the node looks
                         for another publisher on this topic first (one commander): if there is
                         one, it names it and exits with code 4 before it streams or serves anything.
  joint_trajectory/decimated
                    out  the same messages, byte for byte, every motor_rate_hz / decimated_rate_hz
                         th one (100 Hz by default): for views and recorders (fivebar-web,
                         fivebar-record), which need no motor-rate copy; each subscriber of the
                         full stream costs its process a DDS receive and this one a delivery, 500
                         times a second. The same QoS as joint_trajectory.
  cycle_event       out  std_msgs/String "pick:P", "place:M", "place:N" on arrival. Reliable, 10.
  suction           out  std_msgs/Bool, true from the pick at P, false from the place at M/N.
                         Transient local, depth 1 (late subscribers learn the current state).
  cycle_state       out  std_msgs/String JSON at 5 Hz: state, cycles, packages placed, crate fill.
  markers           out  visualization_msgs/MarkerArray at markers_rate_hz (20) while anything
                         subscribes (checked at 5 Hz; nothing is computed for no view): the linkage at the
                         fed-back crank angles (at the setpoints while joint_states is silent), the
                         packages in the crate and the one in the suction cup; once a second and
                         with each new mechanism or profile also the desired path with key points
                         and P/M/N, the crate and C's curve (RViz keeps markers by namespace/id).
                         Frame markers_frame, the paper's XOY frame in m (mm / 1000). Reliable,
                         keep-last 5, volatile: a view needs the newest, a few so that a
                         once-a-second static message is not replaced before it is taken;
                         RViz's default (reliable) subscription matches.
  mechanism         in   std_msgs/String JSON from synthesis_node (transient local, depth 1):
                         the mechanism and desired path the markers draw.
  crank_profile     in   transient local, depth 1 (from synthesis_node).
  joint_states      in   sensor_msgs/JointState feedback, used by start, the take-up check and the
                         markers. Best effort, depth 1, taken newest-only where it is used (at
                         5 Hz, and at the markers' rate while a view is open), no callback a message.
  can_bridge/state  in   std_msgs/String JSON from can_bridge_node (transient local, depth 1).
                         "fault": hold where the setpoints are (the drives stop on their own);
                         "ready" (drives enabled at `position`): hold there, and if the cell was
                         running (or auto_start) restart from there through the jerk-limited
                         start. This is how the bridge restarts motion after a recovery.
Services: trajectory/start, trajectory/stop, trajectory/resume (std_srvs/Trigger).

A native thread (_motor_core.SetpointStream) publishes each setpoint message at its deadline,
with no GIL and no ROS timer; the node's fill thread queues a batch of periods' work ahead every
BATCH_S (docs/architecture.md, the setpoint stream). With an injected clock (`clock=`,
`stream_thread=False`) there is no thread: a test calls `step()`, the same work of one period
published at once, in simulated time.
"""

from __future__ import annotations

import json
import secrets
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

from .._motor_core import SetpointStream
from ..cell.handshake import START_HOLD_S, BridgeHandshake
from ..cell.scene import Scene, doc_path, make_scene
from ..cell.sequencer import CellSequencer, CrateConfig, Phase
from ..linkage.kinematics import mechanism_from_dict
from ..motion.trajectory import JOINTS, LimitError, ServoLimits
from ..realtime import name_native_thread, realtime_priority
from ..ros import params as prm
from ..ros.markers import scene_markers, scene_static_markers
from ..ros.messages import MessageError, raw_to_profile
from ..ros.setpoint_batch import SetpointBatch, SetpointBatcher
from ..ros.spin import PolledTaker, run_node
from ..ros.streams import claim_stream, stream_identity

STREAM_QOS = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
LATCHED = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
# can_bridge/state: latched too (a late start learns the bridge's state), but every transition
# counts: after a recover the bridge may go ready -> following within a period (the hold stream
# starts where the cranks are), and a depth of 1 kept only `following`, so the restart that
# `ready` asks for never came. The publisher keeps 1 for late joiners; this reader keeps 10.
BRIDGE_STATE_QOS = QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                              reliability=ReliabilityPolicy.RELIABLE)
MARKERS_QOS = QoSProfile(depth=5, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
# Feedback older than this no longer shows where the cranks are: the markers fall back to setpoints.
FEEDBACK_FRESH_S = 0.25
STATIC_MARKERS_PERIOD_S = 1.0
# SCHED_FIFO for the stream thread where permitted, below the CAN loop's (drives.driver.LOOP_PRIORITY):
# it wakes at its deadline even when every core runs other work; it sleeps most of each period.
STREAM_PRIORITY = 10
# The fill thread wakes every BATCH_S to queue the next BATCH_S of work on the native stream; a new
# plan or parameters recompute from the period at hand, so a command takes effect after what is
# queued (at most 2 * BATCH_S: 80 ms, well within the 0.2 s hold a start from rest begins with).
BATCH_S = 0.04
# One numpy pass computes COMPUTE_S of messages, taken while the plan holds (a move's, from ruckig a
# point at a time: BATCH_S); a thread waking with cold caches pays about as much for 20 as for 100.
COMPUTE_S = 0.2


@dataclass(frozen=True)
class TrajectoryParams:
    motor_rate_hz: int
    lookahead_s: float
    lookahead_stride: int
    max_velocity: float
    max_acceleration: float
    max_jerk: float
    move_max_acceleration: float
    move_max_jerk: float
    crate_rows: int
    crate_layers: int
    auto_start: bool
    joint_names: tuple[str, ...]
    markers_rate_hz: int
    decimated_rate_hz: int
    markers_frame: str

    @property
    def limits(self) -> ServoLimits:
        return ServoLimits(self.max_velocity, self.max_acceleration, self.max_jerk)

    @property
    def move_limits(self) -> ServoLimits:
        """The start, stop and resume moves: planned without the load model, so within caps of
        their own (the smaller of each pair)."""
        return ServoLimits(self.max_velocity, min(self.move_max_acceleration, self.max_acceleration),
                           min(self.move_max_jerk, self.max_jerk))


class TrajectoryNode(Node):
    """clock: the monotonic clock in s that the stream's deadlines, the feedback's freshness and
    the bridge's take-up are read from (time.monotonic by default). stream_thread=False starts
    no stream thread: whoever made the node calls step() once a period (a test, in simulated
    time)."""

    def __init__(self, *, clock: Callable[[], float] | None = None, stream_thread: bool = True, **kwargs: Any):
        if clock is not None and stream_thread:
            raise ValueError('an injected clock drives the node by step() (stream_thread=False): the native '
                             'stream publishes on the monotonic clock')
        self._mono: Callable[[], float] = clock or time.monotonic
        self._native: SetpointStream | None = None
        super().__init__('trajectory_node', namespace='fivebar', **kwargs)
        prm.int_param(self, 'motor_rate_hz', 500, 50, 1000, 'setpoint rate, Hz', read_only=True)
        prm.float_param(self, 'lookahead_s', 0.02, 0.0, 0.5, 'look-ahead carried in each message, s')
        prm.int_param(self, 'lookahead_stride', 1, 1, 50, 'motor periods between look-ahead points')
        prm.float_param(self, 'max_velocity', 6.0, 0.01, 200.0, 'servo velocity limit, rad/s')
        prm.float_param(self, 'max_acceleration', 40.0, 0.01, 1e4, 'servo acceleration limit, rad/s^2')
        prm.float_param(self, 'max_jerk', 5000.0, 0.1, 1e7, 'servo jerk limit, rad/s^3')
        prm.float_param(self, 'move_max_acceleration', 40.0, 0.01, 1e4,
                        'start/stop/resume moves: acceleration limit (at most max_acceleration), rad/s^2')
        prm.float_param(self, 'move_max_jerk', 5000.0, 0.1, 1e7,
                        'start/stop/resume moves: jerk limit (at most max_jerk), rad/s^3')
        prm.int_param(self, 'crate_rows', 2, 1, 100, 'package rows per crate column (Table 1: 2)')
        prm.int_param(self, 'crate_layers', 5, 1, 100, 'package layers per crate (Table 1: 5)')
        prm.bool_param(self, 'auto_start', True, 'start cycling as soon as a crank profile arrives')
        prm.str_list_param(self, 'joint_names', list(JOINTS), 'crank AB (theta1), crank FE (theta5)')
        prm.int_param(self, 'markers_rate_hz', 20, 0, 30, '/fivebar/markers rate, Hz; 0 = no markers')
        prm.int_param(self, 'decimated_rate_hz', 100, 0, 1000,
                      'joint_trajectory/decimated rate, Hz (at or above motor_rate_hz: every message); 0 = none',
                      read_only=True)
        prm.str_param(self, 'markers_frame', 'fivebar', "markers' frame_id: the paper's XOY frame, in m",
                      read_only=True)
        self._markers_timer: Any = None
        self._markers_timer_hz = 0
        self.params = self._read_parameters()

        self._lock = threading.Lock()
        self.seq = CellSequencer(self.params.limits, CrateConfig(self.params.crate_rows, self.params.crate_layers),
                                 move_limits=self.params.move_limits)
        self._feedback: tuple[np.ndarray, np.ndarray] | None = None
        self._feedback_at = -1.0  # monotonic time of the last feedback
        self._carrying = False  # a package in the suction cup (from pick:P to place:M/N)
        self._scene: Scene | None = None
        self._static_markers: list[Any] = []
        self._static_sent: Scene | None = None  # the scene whose static markers went out last
        self._static_sent_at = 0.0
        self._mechanism_doc: dict[str, Any] | None = None
        self._profile_pos: np.ndarray | None = None
        # header.frame_id of every setpoint message: this stream's identity for the CAN bridge
        self.identity = stream_identity(self.get_fully_qualified_name(), secrets.randbits(64))
        # One clock for setpoints and stamps: the monotonic deadline clock, mapped once to ROS
        # time, so header.stamp is exactly the time the setpoint was computed for.
        self._t0 = self._mono()
        self._batcher = SetpointBatcher(self.identity, self.get_clock().now().nanoseconds)
        # The stream's own state: period n of the stream clock is at t = base + n * period (the
        # float the batch computes for it); step() advances n by one.
        self._period = 1.0 / self.params.motor_rate_hz
        self._base, self._n = self.now_s(), 0
        self._batch: SetpointBatch | None = None
        # cycle_event and suction messages serialised ahead: the stream thread publishes bytes
        self._event_cdr = {ev: bytes(serialize_message(String(data=ev))) for ev in ('pick:P', 'place:M', 'place:N')}
        self._suction_cdr = {v: serialize_message(Bool(data=v)) for v in (False, True)}

        self.traj_pub = self.create_publisher(JointTrajectory, 'joint_trajectory', STREAM_QOS)
        rate = self.params.decimated_rate_hz
        # every `_every`-th period's message goes out on joint_trajectory/decimated too (0: none;
        # at or above the motor rate, every message)
        self._every = max(1, round(self.params.motor_rate_hz / rate)) if rate else 0
        self.decimated_pub = self.create_publisher(JointTrajectory, 'joint_trajectory/decimated', STREAM_QOS)
        if stream_thread:
            claim_stream(self, self.traj_pub.topic_name)  # before anything that could start a motion
        self.event_pub = self.create_publisher(String, 'cycle_event', 10)
        self.suction_pub = self.create_publisher(Bool, 'suction', LATCHED)
        self.state_pub = self.create_publisher(String, 'cycle_state', 10)
        self.markers_pub = self.create_publisher(MarkerArray, 'markers', MARKERS_QOS)
        group = MutuallyExclusiveCallbackGroup()
        # raw: parsed with numpy by raw_to_profile; rclpy's own conversion walks every point of
        # the profile holding the GIL, for several motor periods in which the stream cannot run
        self.create_subscription(JointTrajectory, 'crank_profile', self._on_profile, LATCHED, callback_group=group,
                                 raw=True)
        # joint_states (125 Hz) is taken, newest only, where it is used (the markers, a start, the
        # state timer's take-up check) rather than by an executor callback per message, which woke
        # this node's executor 125 times a second for a figure read at most 20 times a second.
        self._joint_states = PolledTaker(self, JointState, 'joint_states', lambda msg, _: self._on_feedback(msg),
                                         raw=False)
        self.create_subscription(String, 'can_bridge/state', self._on_bridge_state, BRIDGE_STATE_QOS,
                                 callback_group=group)
        self._view_group = MutuallyExclusiveCallbackGroup()
        self.create_subscription(String, 'mechanism', self._on_mechanism, LATCHED, callback_group=self._view_group)
        self._set_markers_rate()
        self.handshake = BridgeHandshake(self.seq)
        self.create_service(Trigger, 'trajectory/start', self._start, callback_group=group)
        self.create_service(Trigger, 'trajectory/stop', self._stop, callback_group=group)
        self.create_service(Trigger, 'trajectory/resume', self._resume, callback_group=group)
        self.create_timer(0.2, self._publish_state, callback_group=MutuallyExclusiveCallbackGroup())
        self._running = True
        self._thread = threading.Thread(target=self._stream, name='setpoint-fill', daemon=True)
        # The native stream publishes on these four by rcl address (docs/architecture.md): the
        # node stops it before they are destroyed (destroy_node).
        pubs = (self.traj_pub, self.event_pub, self.suction_pub, self.decimated_pub)
        self._native = SetpointStream([p.handle.pointer for p in pubs], STREAM_PRIORITY) if stream_thread else None
        # Parameter changes only once everything they touch exists.
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(lambda _: self._apply_parameters())
        if stream_thread:
            self._thread.start()

    # -- parameters ---------------------------------------------------------------------------
    def _check_parameters(self, changes: list[Any]) -> SetParametersResult:
        cur = self.params
        new = {p.name: p.value for p in changes}
        look = new.get('lookahead_s', cur.lookahead_s)
        stride = new.get('lookahead_stride', cur.lookahead_stride)
        if look * cur.motor_rate_hz / stride > 200:
            return SetParametersResult(successful=False, reason=f'lookahead_s {look} s at lookahead_stride {stride} '
                                       'is over 200 look-ahead points')
        return SetParametersResult(successful=True)

    def _read_parameters(self) -> TrajectoryParams:
        v = prm.values(self, ['motor_rate_hz', 'lookahead_s', 'lookahead_stride', 'max_velocity', 'max_acceleration',
                            'max_jerk', 'move_max_acceleration', 'move_max_jerk', 'crate_rows', 'crate_layers',
                            'auto_start', 'joint_names', 'markers_rate_hz', 'decimated_rate_hz', 'markers_frame'])
        v['joint_names'] = tuple(v['joint_names'])
        return TrajectoryParams(**v)

    def _apply_parameters(self) -> None:
        self.params = self._read_parameters()
        with self._lock:
            self.seq.limits = self.params.limits
            self.seq.move_limits = self.params.move_limits
            self.seq.crate = CrateConfig(self.params.crate_rows, self.params.crate_layers)
        self._set_markers_rate()
        self._rebuild_scene()

    # -- inputs -------------------------------------------------------------------------------
    def now_s(self) -> float:
        return self._mono() - self._t0

    def _command_time(self) -> float:
        """When a start/stop/resume takes effect: at the newest setpoint already queued or streamed.

        The stream runs up to 2 * BATCH_S ahead of the clock (or a few periods behind it under
        load); planning a stop from the wall-clock time would jump from the last setpoint given
        out to a state the drives never saw. Call with the lock held.
        """
        last = self.seq.last_time
        return self.now_s() if last is None else last

    def _on_profile(self, raw: bytes) -> None:
        try:
            profile = raw_to_profile(raw, self.params.joint_names)
            with self._lock:
                self.seq.offer_profile(profile)
                pending = self.seq.pending
                start = self.params.auto_start and self.seq.phase == Phase.IDLE
            self._profile_pos = profile.pos
            for ev in profile.events:
                self._event_bytes(ev.name)  # serialised here, not on the stream's thread
            self._rebuild_scene()
            self.get_logger().info(
                f'crank profile of {profile.cycle_s:.2f} s ({profile.t.size} points) '
                + ('taken at the next cycle boundary at P' if pending else 'in force'))
            if start:
                self._do_start()
        except (MessageError, LimitError) as exc:
            self.get_logger().error(f'crank profile refused, the running one continues: {exc}')

    def _on_feedback(self, msg: JointState) -> None:
        try:
            idx = [list(msg.name).index(n) for n in self.params.joint_names]
            pos = np.array([msg.position[i] for i in idx])
            vel = np.array([msg.velocity[i] for i in idx]) if len(msg.velocity) == len(msg.name) else np.zeros(2)
        except (ValueError, IndexError):
            return
        if np.isfinite(pos).all() and np.isfinite(vel).all():
            self._feedback = (pos, vel)
            self._feedback_at = self._mono()

    # -- the view (/fivebar/markers) ----------------------------------------------------------
    def _on_mechanism(self, msg: String) -> None:
        try:
            doc = json.loads(msg.data)
            mechanism_from_dict(doc['mechanism'])
            doc_path(doc['desired_path'])
        except (ValueError, KeyError, TypeError) as exc:
            self.get_logger().warning(f'mechanism message unusable for the markers: {exc!r}')
            return
        self._mechanism_doc = doc
        self._rebuild_scene()

    def _rebuild_scene(self) -> None:
        doc = self._mechanism_doc
        if doc is None:
            return
        scene = make_scene(mechanism_from_dict(doc['mechanism']), doc_path(doc['desired_path']), self.params.crate_rows,
                           self._profile_pos)
        self._static_markers = scene_static_markers(self.params.markers_frame, scene)
        self._scene = scene

    def _set_markers_rate(self) -> None:
        """(Re)create the markers timer at markers_rate_hz while anyone subscribes; none at 0.

        The state timer calls this again when a subscriber comes or goes: with no view open the
        scene is neither computed nor converted (rclpy converts a MarkerArray holding the GIL).
        """
        rate = self.params.markers_rate_hz if self.markers_pub.get_subscription_count() > 0 else 0
        if self._markers_timer is not None:
            if rate == self._markers_timer_hz:
                return
            self.destroy_timer(self._markers_timer)
            self._markers_timer = None
        self._markers_timer_hz = rate
        if rate > 0:
            self._static_sent = None  # a new view gets the static markers at once
            self._markers_timer = self.create_timer(1.0 / rate, self._publish_markers,
                                                    callback_group=self._view_group)

    def _publish_markers(self) -> None:
        scene = self._scene
        if scene is None:
            return
        self._joint_states.take()
        fresh = self._feedback is not None and self._mono() - self._feedback_at < FEEDBACK_FRESH_S
        with self._lock:
            theta = self._feedback[0] if fresh and self._feedback is not None else \
                self.seq.setpoint(self._command_time()).pos
            carrying, in_crate = self._carrying, self.seq.in_crate
        # The static markers (hundreds of points) go out once a second and with each new scene,
        # the moving ones every time: rclpy converts a message to C holding the GIL, so a whole
        # scene at the markers' rate would hold up the stream thread.
        now = self._mono()
        static: list[Any] = []
        if scene is not self._static_sent or now - self._static_sent_at >= STATIC_MARKERS_PERIOD_S:
            static, self._static_sent, self._static_sent_at = self._static_markers, scene, now
        self.markers_pub.publish(scene_markers(self.get_clock().now().to_msg(), self.params.markers_frame, scene,
                                               static, theta, carrying, in_crate))

    def _on_bridge_state(self, msg: String) -> None:
        try:
            doc = json.loads(msg.data)
            state = doc['state']
            pos = np.array(doc.get('position', []), dtype=float)
        except (ValueError, KeyError, TypeError):
            self.get_logger().warning(f'unreadable can_bridge/state: {msg.data!r}')
            return
        with self._lock:
            line = self.handshake.on_state(state, pos, str(doc.get('reason', '')), self._command_time(), self._mono(),
                                           self.params.auto_start)
        if state == 'fault':
            self.get_logger().warning(line)
        elif line:
            self.get_logger().info(line)

    # -- services -----------------------------------------------------------------------------
    def _do_start(self) -> str:
        self._joint_states.take()
        with self._lock:
            fb = self._feedback
            at_rest = self.seq.phase in (Phase.IDLE, Phase.HOLDING)
            t = self._command_time() + (START_HOLD_S if at_rest else 0.0)
            if fb is not None and at_rest:
                self.seq.start(t, fb[0], fb[1])
            else:
                self.seq.start(t)
            return self.seq.phase.value

    def _start(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        try:
            response.message = f'state {self._do_start()}'
            response.success = True
        except LimitError as exc:
            response.success = False
            response.message = str(exc)
        return response

    def _stop(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        try:
            with self._lock:
                self.seq.stop(self._command_time())
                response.message = f'state {self.seq.phase.value}'
            response.success = True
        except LimitError as exc:
            response.success = False
            response.message = str(exc)
        return response

    def _resume(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        with self._lock:
            response.success = self.seq.resume(self._command_time())
            response.message = 'resumed with an empty crate' if response.success else 'not paused'
        return response

    def _publish_state(self) -> None:
        self._joint_states.take()
        if (self._markers_timer is None) == (self.markers_pub.get_subscription_count() > 0):
            self._set_markers_rate()  # a view came or went
        with self._lock:
            doc = self.seq.state()
            self._check_taken_up()
        self.state_pub.publish(String(data=json.dumps(doc)))

    def _check_taken_up(self) -> None:
        """The bridge's take-up of a start (cell.handshake). Lock held."""
        fb = self._feedback
        line = self.handshake.check_taken_up(self._command_time(), self._mono(), None if fb is None else fb[0])
        if line:
            self.get_logger().warning(line)

    # -- the stream -----------------------------------------------------------------------------
    def _stream(self) -> None:
        """The stream thread: keep the native stream (SetpointStream, which publishes each message
        at its deadline without the GIL) between one and two BATCH_S ahead of the clock, waking
        once a batch; if it fell far behind (the thread starved), resynchronise rather than
        stream the past."""
        name_native_thread('setpoint-fill')
        if not realtime_priority(STREAM_PRIORITY):
            self.get_logger().info('setpoint stream on ordinary scheduling (SCHED_FIFO needs CAP_SYS_NICE)')
        native = self._native
        assert native is not None
        native.start()
        period = self._period
        self.resync()
        reported = 0
        while self._running and rclpy.ok(context=self.context):
            ahead = self.stream_time - self.now_s()
            if ahead < -5 * period:
                self.resync()
            elif ahead >= BATCH_S:
                time.sleep(ahead - BATCH_S + period)
                continue
            try:
                self._fill(self.now_s() + 2 * BATCH_S)
            except Exception as exc:  # never a silent end of the stream: the bridge would starve unexplained
                if not (self._running and self.context.ok()):
                    break
                self.get_logger().error(f'setpoint stream: {exc!r}; going on from the next period',
                                        throttle_duration_sec=1.0)
                time.sleep(period)
            counts = native.counters()
            if counts['failed'] > reported and self._running and self.context.ok():
                self.get_logger().error(f'setpoint stream: {counts["failed"] - reported} messages not published '
                                        f'(rcl error {counts["last_error"]})')
            reported = counts['failed']

    def _fill(self, until: float) -> None:
        """The periods up to time `until` computed (as step() does, a period at a time) and handed
        to the native stream with their deadlines, cycle events and suction states."""
        deadlines: list[int] = []
        rows: list[np.ndarray] = []  # views of the batches' rows, copied once by the stack
        extras: list[tuple[int, int, bytes]] = []

        def submit() -> None:
            assert self._native is not None
            if rows:
                self._native.submit(np.array(deadlines, dtype=np.int64), np.stack(rows), extras)
            for queued in (deadlines, rows, extras):
                queued.clear()

        while self.stream_time < until:
            batch, i, events = self._advance_period()
            row = batch.raw[i]
            if rows and row.size != rows[0].size:
                submit()  # a new message size (the look-ahead changed): rows of one size at a time
            k = len(rows)
            rows.append(row)
            deadlines.append(round((self._t0 + self.stream_time) * 1e9))
            if self._every and self._n % self._every == 0:
                extras.append((k, 3, row.tobytes()))
            for ev in events:
                self._carrying = ev.startswith('pick')
                extras.append((k, 1, self._event_bytes(ev)))
                extras.append((k, 2, self._suction_cdr[self._carrying]))
        submit()

    def _event_bytes(self, ev: str) -> bytes:
        raw = self._event_cdr.get(ev)
        if raw is None:
            raw = self._event_cdr[ev] = serialize_message(String(data=ev))
        return raw

    def resync(self, t: float | None = None) -> None:
        """The next step() streams the setpoint for t (default: now on the clock) and goes on a
        period at a time from there."""
        self._base, self._n = (self.now_s() if t is None else t), -1

    @property
    def stream_time(self) -> float:
        """The time (s on the clock, since the node started) of the last setpoint queued or streamed."""
        return self._base + self._n * self._period

    def _advance_period(self) -> tuple[SetpointBatch, int, list[str]]:
        """Advance the sequencer to the next period's time: the batch and row of its setpoint
        message (the batch computed ahead while it holds: same plan, same parameters) and the
        cycle events passed."""
        self._n += 1
        base, n, period = self._base, self._n, self._period
        t = base + n * period
        batch = self._batch
        with self._lock:
            events = self.seq.advance(t)
            i = -1 if batch is None else batch.index(base, n, self.seq.revision, self.params)
            if i < 0 or batch is None:
                batch, i = self._compute_batch(period, base, n), 0
        self._batch = batch
        return batch, i, events

    def step(self) -> list[str]:
        """The work of one period, published through rclpy at once: the setpoint message and the
        cycle events passed, with the suction state (the stepped mode, stream_thread=False; the
        stream thread queues the same work a batch ahead on the native stream). Returns those
        events. No rclpy message conversion: everything published is bytes serialised ahead."""
        batch, i, events = self._advance_period()
        try:
            raw = batch.raw[i].tobytes()
            self.traj_pub.publish(raw)
            if self._every and self._n % self._every == 0:
                self.decimated_pub.publish(raw)
            for ev in events:
                self._carrying = ev.startswith('pick')
                self.event_pub.publish(self._event_bytes(ev))
                self.suction_pub.publish(self._suction_cdr[self._carrying])
        except Exception as exc:  # a context shut down under the thread (Ctrl-C): no error then
            if self._running and self.context.ok():
                self.get_logger().error(f'setpoint stream: {exc}')
            self._running = False
        return events

    def _compute_batch(self, period: float, base: float, n: int) -> SetpointBatch:
        """The messages of the COMPUTE_S (a move: BATCH_S) from period n on, in one pass (lock held)."""
        p, span = self.params, COMPUTE_S if self.seq.vectorised else BATCH_S
        return self._batcher.batch(self.seq.setpoints, period, base, n, max(1, round(span / period)), p.lookahead_s,
                                   p.lookahead_stride, p.joint_names, self.seq.revision, p)

    def destroy_node(self) -> None:
        self._running = False
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        if self._native is not None:
            self._native.stop()  # before the publishers it publishes on go
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    # Shorter GIL slices: the stream thread gets back to its deadline sooner while a callback
    # (a 1444-point profile arriving, say) runs on the executor thread.
    sys.setswitchinterval(0.0005)
    run_node('trajectory_node', TrajectoryNode, SingleThreadedExecutor, args)


if __name__ == '__main__':
    main()
