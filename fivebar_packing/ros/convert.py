"""Message <-> core conversion, in one place.

/fivebar/crank_profile (trajectory_msgs/JointTrajectory) carries one whole double cycle:
  * joint_names = [crank_ab, crank_fe]; every sample has positions (rad, unwrapped: the last
    sample is the first plus the cranks' whole turns per cycle), velocities (rad/s),
    accelerations (rad/s^2) and time_from_start (s from the cycle start at P);
  * the P/M/N events are marked on the sample at which the cranks arrive there: that sample's
    `effort` is [event code, dwell in s], with code 1 = pick at P, 2 = place at M, 3 = place at
    N. Every other sample has an empty `effort`. Such a sample is inserted at each event time.
/fivebar/joint_trajectory carries setpoints: header.stamp is the time of points[0]; the other
points follow at time_from_start k * step (the look-ahead; step = lookahead_stride periods).
/fivebar/markers (visualization_msgs/MarkerArray) draws core.scene in the paper's XOY frame,
scaled mm -> m (x right, y up, z = 0 the linkage plane), in the frame `markers_frame`.
"""

from __future__ import annotations

import json
import struct
from typing import Any, NamedTuple

import numpy as np
from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import ColorRGBA, String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
from visualization_msgs.msg import Marker, MarkerArray

from ..core.drive import JointLimits, SetpointError, SetpointWindow, check_window
from ..core.motion import EVENT_CODES, EVENT_NAMES, JOINTS, CycleEvent, CycleProfile
from ..core.scene import (
    PACKAGE_HEIGHT_MM,
    PACKAGE_WIDTH_MM,
    Scene,
    carried_package,
    crate_outline,
    linkage_pose,
    packed_packages,
)


def duration(t: float) -> Duration:
    ns = round(t * 1e9)
    return Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def seconds(d: Duration) -> float:
    return float(d.sec) + float(d.nanosec) * 1e-9


def profile_to_msg(profile: CycleProfile, joint_names: tuple[str, ...] = JOINTS) -> JointTrajectory:
    t = profile.t
    pos, vel, acc = profile.pos, profile.vel, profile.acc
    # Insert a sample at every event time so the marks sit exactly where the cranks arrive.
    ev_t = np.array([e.t for e in profile.events])
    near = np.array([np.abs(t - te).min() < 1e-6 for te in ev_t], dtype=bool)
    extra = ev_t[~near]
    if extra.size:
        p, v, a = profile.sample(extra)
        t = np.concatenate([t, extra])
        order = np.argsort(t, kind='stable')
        t = t[order]
        pos = np.concatenate([pos, p], axis=1)[:, order]
        vel = np.concatenate([vel, v], axis=1)[:, order]
        acc = np.concatenate([acc, a], axis=1)[:, order]
    marks = {}
    for e in profile.events:
        marks[int(np.argmin(np.abs(t - e.t)))] = [float(EVENT_CODES[e.name]), float(e.dwell_s)]
    msg = JointTrajectory()
    msg.header.frame_id = 'paper'
    msg.joint_names = list(joint_names)
    pts = []
    for i in range(t.size):
        pt = JointTrajectoryPoint()
        pt.positions = pos[:, i].tolist()
        pt.velocities = vel[:, i].tolist()
        pt.accelerations = acc[:, i].tolist()
        pt.effort = marks.get(i, [])
        pt.time_from_start = duration(float(t[i]))
        pts.append(pt)
    msg.points = pts
    return msg


class MessageError(ValueError):
    """A message that cannot be used; the text names the problem."""


# One trajectory point as plain values: time_from_start (s), positions, velocities,
# accelerations, effort.
_Point = tuple[float, Any, Any, Any, Any]


def msg_to_profile(msg: JointTrajectory, joint_names: tuple[str, ...] = JOINTS) -> CycleProfile:
    points = [(seconds(p.time_from_start), p.positions, p.velocities, p.accelerations, p.effort) for p in msg.points]
    return _profile(list(msg.joint_names), points, joint_names)


def raw_to_profile(raw: bytes, joint_names: tuple[str, ...] = JOINTS) -> CycleProfile:
    """msg_to_profile from the serialized message (CDR), without rclpy's conversion.

    rclpy turns a serialized message into Python objects in C, holding the GIL throughout: for a
    1444-point profile that took long enough to stall trajectory_node's setpoint stream (its
    thread needs the GIL every period). Read here in Python, the GIL changes hands as usual.
    """
    try:
        msg = cdr_to_trajectory(raw)
    except (struct.error, ValueError, UnicodeDecodeError) as exc:
        raise MessageError(f'crank profile: unreadable message ({exc})') from None
    points = [(p.time_from_start[0] + p.time_from_start[1] * 1e-9, p.positions, p.velocities, p.accelerations,
               p.effort) for p in msg.points]
    return _profile(msg.joint_names, points, joint_names)


# -- trajectory_msgs/JointTrajectory as CDR, both ways ------------------------------------------
class CdrPoint(NamedTuple):
    positions: Any  # float64 sequences
    velocities: Any
    accelerations: Any
    effort: Any
    time_from_start: tuple[int, int]  # sec, nanosec


class CdrTrajectory(NamedTuple):
    stamp: tuple[int, int]  # header.stamp: sec, nanosec
    frame_id: str
    joint_names: list[str]
    points: list[CdrPoint]


def cdr_to_trajectory(raw: bytes) -> CdrTrajectory:
    """A serialized JointTrajectory as plain values; raises struct.error, ValueError or
    UnicodeDecodeError for bytes that are not one."""
    cdr = _CdrReader(raw)
    stamp = (cdr.i32(), cdr.u32())
    frame_id = cdr.string()
    names = [cdr.string() for _ in range(cdr.count(4))]
    points = []
    for _ in range(cdr.count(16)):
        pos, vel, acc, eff = cdr.doubles(), cdr.doubles(), cdr.doubles(), cdr.doubles()
        points.append(CdrPoint(pos, vel, acc, eff, (cdr.i32(), cdr.u32())))
    return CdrTrajectory(stamp, frame_id, names, points)


def trajectory_to_cdr(msg: CdrTrajectory) -> bytes:
    """The CDR of a JointTrajectory as rclpy's serialize_message writes it, but with padding
    zeroed and without the unset bytes its buffer may carry on past the end."""
    return bytes(_trajectory_writer(msg)[0].buf)


def _trajectory_writer(msg: CdrTrajectory) -> tuple[_CdrWriter, list[list[int]]]:
    """The writer, and per point the offsets of its positions, velocities and accelerations."""
    w = _CdrWriter()
    w.i32(msg.stamp[0])
    w.u32(msg.stamp[1])
    w.string(msg.frame_id)
    w.u32(len(msg.joint_names))
    for name in msg.joint_names:
        w.string(name)
    w.u32(len(msg.points))
    offsets = []
    for p in msg.points:
        offsets.append([w.doubles(v) for v in (p.positions, p.velocities, p.accelerations)])
        w.doubles(p.effort)
        w.i32(p.time_from_start[0])
        w.u32(p.time_from_start[1])
    return w, offsets


class SetpointsCdr:
    """/fivebar/joint_trajectory messages (as setpoints_to_msg builds them) serialised for many
    periods at once: the fixed parts (frame_id, joint names, lengths, time_from_start) once, in a
    template; per message only header.stamp and the doubles are patched in, with numpy."""

    def __init__(self, n_points: int, step: float, joint_names: tuple[str, ...] = JOINTS, n_joints: int = 2):
        zeros = np.zeros(n_joints)
        pts = []
        for k in range(n_points):
            d = duration(k * step)
            pts.append(CdrPoint(zeros, zeros, zeros, (), (d.sec, d.nanosec)))
        w, offsets = _trajectory_writer(CdrTrajectory((0, 0), '', list(joint_names), pts))
        self.key = (n_points, step, tuple(joint_names), n_joints)
        self.template = np.frombuffer(bytes(w.buf), dtype=np.uint8)
        # the byte offset of every double, in the order (point, field, joint, byte) of the values
        starts = np.asarray(offsets, dtype=np.intp).reshape(n_points, 3, 1, 1)
        self._index = (starts + 8 * np.arange(n_joints).reshape(1, 1, n_joints, 1)
                       + np.arange(8).reshape(1, 1, 1, 8)).ravel()

    def encode(self, stamp_ns: np.ndarray, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray) -> np.ndarray:
        """(K, message size) uint8: row i is the message stamped stamp_ns[i] (ns since the epoch)
        with the points pos/vel/acc[i], each (K, n_points, n_joints)."""
        ns = np.asarray(stamp_ns, dtype=np.int64).ravel()
        out = np.tile(self.template, (ns.size, 1))
        stamp = np.empty((ns.size, 2), dtype='<u4')
        stamp[:, 0] = (ns // 1_000_000_000).astype('<i4').view('<u4')
        stamp[:, 1] = ns % 1_000_000_000
        out[:, 4:12] = stamp.view(np.uint8).reshape(ns.size, 8)
        values = np.ascontiguousarray(np.stack([pos, vel, acc], axis=2), dtype='<f8')  # (K, points, 3, joints)
        out[:, self._index] = values.view(np.uint8).reshape(ns.size, -1)
        return out


class _CdrReader:
    """Little-endian CDR (the ROS 2 default), aligned from the end of the 4-byte encapsulation."""

    def __init__(self, raw: bytes):
        if len(raw) < 4 or raw[:2] != b'\x00\x01':
            raise ValueError('not little-endian CDR')
        self.raw, self.at = raw, 4

    def _align(self, n: int) -> None:
        self.at += -(self.at - 4) % n

    def u32(self) -> int:
        self._align(4)
        (v,) = struct.unpack_from('<I', self.raw, self.at)
        self.at += 4
        return int(v)

    def i32(self) -> int:
        self._align(4)
        (v,) = struct.unpack_from('<i', self.raw, self.at)
        self.at += 4
        return int(v)

    def count(self, min_size: int) -> int:
        """A sequence length, refused if the rest of the message cannot hold that many."""
        n = self.u32()
        if n * min_size > len(self.raw) - self.at:
            raise ValueError(f'sequence of {n} does not fit the message')
        return n

    def string(self) -> str:
        n = self.count(1)
        s = self.raw[self.at:self.at + max(n - 1, 0)].decode()  # n counts the terminating NUL
        self.at += n
        return s

    def doubles(self) -> np.ndarray:
        n = self.count(8)
        if n:
            self._align(8)
        a = np.frombuffer(self.raw, dtype='<f8', count=n, offset=self.at)
        self.at += 8 * n
        return a


class _CdrWriter:
    """The encoder beside _CdrReader. Padding is zeros, and where it lies is kept: rclpy leaves
    padding bytes unset, so two encodings of one message agree everywhere else."""

    def __init__(self) -> None:
        self.buf = bytearray(b'\x00\x01\x00\x00')
        self.padding: list[int] = []

    def align(self, n: int) -> None:
        pad = -(len(self.buf) - 4) % n
        self.padding += range(len(self.buf), len(self.buf) + pad)
        self.buf += bytes(pad)

    def u32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack('<I', v)

    def i32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack('<i', v)

    def string(self, s: str) -> None:
        b = s.encode()
        self.u32(len(b) + 1)
        self.buf += b + b'\x00'

    def doubles(self, values: Any) -> int:
        """A sequence of float64; returns the offset of its first element."""
        a = np.asarray(values, dtype='<f8').ravel()
        self.u32(a.size)
        if a.size:
            self.align(8)
        at = len(self.buf)
        self.buf += a.tobytes()
        return at


def _profile(names: list[str], points: list[_Point], joint_names: tuple[str, ...]) -> CycleProfile:
    if tuple(names) != tuple(joint_names):
        raise MessageError(f'crank profile names joints {list(names)}, expected {list(joint_names)}')
    if len(points) < 2:
        raise MessageError(f'crank profile has {len(points)} points')
    try:
        t = np.array([p[0] for p in points])
        pos = np.array([list(p[1]) for p in points], dtype=float).T
        vel = np.array([list(p[2]) for p in points], dtype=float).T
        acc = np.array([list(p[3]) for p in points], dtype=float).T
    except ValueError:
        raise MessageError('crank profile points must all carry 2 positions, velocities and accelerations') from None
    if pos.shape[0] != 2 or vel.shape != pos.shape or acc.shape != pos.shape:
        raise MessageError('crank profile points must all carry 2 positions, velocities and accelerations')
    events = []
    for p in points:
        if len(p[4]) == 2:
            code = round(p[4][0])
            if code not in EVENT_NAMES:
                raise MessageError(f'unknown cycle event code {p[4][0]}')
            events.append(CycleEvent(t=p[0], name=EVENT_NAMES[code], dwell_s=float(p[4][1])))
    try:
        return CycleProfile(t=t, pos=pos, vel=vel, acc=acc, events=tuple(events))
    except ValueError as exc:
        raise MessageError(f'crank profile: {exc}') from None


def setpoints_to_msg(stamp: Any, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, period: float,
                     joint_names: tuple[str, ...] = JOINTS) -> JointTrajectory:
    """points[k] is the setpoint at stamp + k * period (s); pos/vel/acc are (m, 2)."""
    msg = JointTrajectory()
    msg.header.stamp = stamp
    msg.joint_names = list(joint_names)
    pts = []
    for k in range(pos.shape[0]):
        pt = JointTrajectoryPoint()
        pt.positions = pos[k].tolist()
        pt.velocities = vel[k].tolist()
        pt.accelerations = acc[k].tolist()
        pt.time_from_start = duration(k * period)
        pts.append(pt)
    msg.points = pts
    return msg


def json_msg(doc: dict[str, Any]) -> String:
    return String(data=json.dumps(doc))


def peek_stamp(raw: bytes) -> float | None:
    """header.stamp (s) of a serialized message that starts with a std_msgs/Header, read without
    unpacking the rest; None unless it is little-endian CDR."""
    if len(raw) < 12 or raw[:2] != b'\x00\x01':
        return None
    sec, nanosec = struct.unpack_from('<iI', raw, 4)
    return sec + nanosec * 1e-9


def stamp_seconds(stamp: Any) -> float:
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def msg_to_window(msg: JointTrajectory, joint_names: tuple[str, ...], limits: JointLimits) -> SetpointWindow:
    """A /fivebar/joint_trajectory message as a checked SetpointWindow (times in s since the
    epoch, the clock of header.stamp); SetpointError names what is unsafe."""
    n = len(msg.joint_names)
    pts = msg.points
    if not pts:
        raise SetpointError('no points')
    if any(len(p.positions) != n for p in pts):
        raise SetpointError(f'every point needs {n} positions')
    has_va = all(len(p.velocities) == n and len(p.accelerations) == n for p in pts)
    t0 = stamp_seconds(msg.header.stamp)
    t = np.array([t0 + seconds(p.time_from_start) for p in pts])
    pos = np.array([list(p.positions) for p in pts], dtype=float).reshape(len(pts), n)
    vel = np.array([list(p.velocities) for p in pts], dtype=float).reshape(len(pts), n) if has_va else None
    acc = np.array([list(p.accelerations) for p in pts], dtype=float).reshape(len(pts), n) if has_va else None
    return check_window(list(msg.joint_names), joint_names, t, pos, vel, acc, limits)


def raw_to_window(raw: bytes, joint_names: tuple[str, ...], limits: JointLimits) -> SetpointWindow:
    """msg_to_window of a serialized message; one that rclpy cannot unpack is a SetpointError too
    (rclpy raises TypeError or RuntimeError for it, which must not end the node)."""
    try:
        msg = deserialize_message(raw, JointTrajectory)
    except (TypeError, RuntimeError) as exc:
        raise SetpointError(f'unreadable message ({len(raw)} bytes): {exc}') from None
    return msg_to_window(msg, joint_names, limits)


def joint_state_msg(stamp: Any, names: tuple[str, ...], pos: list[float], vel: list[float]) -> JointState:
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = list(names)
    msg.position = [float(x) for x in pos]
    msg.velocity = [float(x) for x in vel]
    return msg


def diagnostic_status(name: str, level: str, message: str, values: dict[str, Any],
                      hardware_id: str = '') -> DiagnosticStatus:
    """level: 'OK', 'WARN', 'ERROR' or 'STALE'."""
    return DiagnosticStatus(level=getattr(DiagnosticStatus, level), name=name, message=message,
                            hardware_id=hardware_id,
                            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])


# -- /fivebar/markers -------------------------------------------------------------------------
MM = 1e-3  # the paper's frame is in mm; RViz works in m
_GREY = ColorRGBA(r=0.5, g=0.5, b=0.5, a=1.0)
_BLUE = ColorRGBA(r=0.15, g=0.4, b=0.9, a=1.0)
_ORANGE = ColorRGBA(r=0.95, g=0.55, b=0.1, a=1.0)
_GREEN = ColorRGBA(r=0.2, g=0.7, b=0.3, a=0.9)
_RED = ColorRGBA(r=0.85, g=0.15, b=0.15, a=1.0)
_WHITE = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
_BROWN = ColorRGBA(r=0.6, g=0.45, b=0.25, a=1.0)
_FAINT = ColorRGBA(r=0.2, g=0.7, b=0.3, a=0.35)
LINK_WIDTH_M = 0.012
# The 'links' marker's segments, in this order: frame AF, crank AB, crank FE, link DE.
LINK_ORDER = ('frame', 'crank_ab', 'crank_fe', 'link_de')
LINK_COLOURS = {'frame': _GREY, 'crank_ab': _BLUE, 'crank_fe': _BLUE, 'link_de': _ORANGE}
PACKAGE_SCALE = (PACKAGE_WIDTH_MM * MM, PACKAGE_HEIGHT_MM * MM, PACKAGE_WIDTH_MM * MM)


def _points(xy: np.ndarray) -> list[Point]:
    return [Point(x=float(x) * MM, y=float(y) * MM, z=0.0) for x, y in np.asarray(xy).reshape(-1, 2)]


def _marker(frame: str, ns: str, kind: int, color: ColorRGBA, scale: tuple[float, float, float],
            xy: np.ndarray | None = None, text: str = '', at: np.ndarray | None = None, mid: int = 0) -> Marker:
    m = Marker(ns=ns, id=mid, type=kind, action=Marker.ADD, color=color, text=text)
    m.header.frame_id = frame
    m.scale.x, m.scale.y, m.scale.z = scale
    m.pose.orientation.w = 1.0
    if at is not None:
        m.pose.position.x, m.pose.position.y = float(at[0]) * MM, float(at[1]) * MM
    if xy is not None:
        m.points = _points(xy)
    return m


def _deleted(frame: str, ns: str) -> Marker:
    m = Marker(ns=ns, id=0, action=Marker.DELETE)
    m.header.frame_id = frame
    return m


def scene_static_markers(frame: str, scene: Scene) -> list[Marker]:
    """Markers that change only with the scene: desired path, key points, P/M/N, crate, C's curve."""
    path = scene.path
    line = (0.004, 0.0, 0.0)
    out = [
        _marker(frame, 'desired_path', Marker.LINE_STRIP, _GREEN, line, path.xy),
        _marker(frame, 'key_points', Marker.SPHERE_LIST, _GREEN, (0.012, 0.012, 0.012), path.xy[path.key]),
        _marker(frame, 'crate', Marker.LINE_STRIP, _BROWN, (0.008, 0.0, 0.0), crate_outline()),
    ]
    if len(scene.coupler_path):
        out.append(_marker(frame, 'coupler_curve', Marker.LINE_STRIP, _FAINT, (0.002, 0.0, 0.0), scene.coupler_path))
    for k, (label, idx) in enumerate((('P', 0), ('M', path.place_m), ('N', path.place_n))):
        at = path.xy[idx] + np.array([0.0, 25.0])
        out.append(_marker(frame, 'labels', Marker.TEXT_VIEW_FACING, _WHITE, (0.0, 0.0, 0.03), text=label, at=at,
                           mid=k))
    return out


def scene_markers(stamp: Any, frame: str, scene: Scene, static: list[Marker], theta: np.ndarray, carrying: bool,
                  in_crate: int) -> MarkerArray:
    """The whole view at crank angles theta = [theta1, theta5] (rad)."""
    pose = linkage_pose(scene.mech, float(theta[0]), float(theta[1]))
    seg = pose.segments()
    # The four bars in one LINE_LIST (point pairs, a colour per point), in LINK_ORDER: rclpy's
    # conversion of a Marker costs ~0.1 ms whatever it holds, all of it with the GIL taken.
    links = _marker(frame, 'links', Marker.LINE_LIST, _GREY, (LINK_WIDTH_M, 0.0, 0.0),
                    np.concatenate([seg[name] for name in LINK_ORDER]))
    links.colors = [c for name in LINK_ORDER for c in (LINK_COLOURS[name],) * 2]
    markers = list(static) + [
        links,
        _marker(frame, 'coupler_bcd', Marker.TRIANGLE_LIST, _ORANGE, (1.0, 1.0, 1.0), seg['coupler_bcd'][:3]),
        _marker(frame, 'joints', Marker.SPHERE_LIST, _RED, (0.02, 0.02, 0.02),
                np.stack([pose.A, pose.B, pose.C, pose.D, pose.E, pose.F])),
    ]
    if carrying:
        markers.append(_marker(frame, 'package', Marker.CUBE, _BROWN, PACKAGE_SCALE, at=carried_package(pose.C)))
    else:
        markers.append(_deleted(frame, 'package'))
    packed = packed_packages(scene.path, in_crate, scene.rows)
    if len(packed):
        markers.append(_marker(frame, 'packed', Marker.CUBE_LIST, _BROWN, PACKAGE_SCALE, packed))
    else:
        markers.append(_deleted(frame, 'packed'))
    for m in markers:
        m.header.stamp = stamp
    return MarkerArray(markers=markers)
