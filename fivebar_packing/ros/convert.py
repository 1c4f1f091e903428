"""Message <-> core conversion, in one place.

/fivebar/crank_profile (trajectory_msgs/JointTrajectory) carries one whole double cycle:
  * joint_names = [crank_ab, crank_fe]; every sample has positions (rad, unwrapped: the last
    sample is the first plus the cranks' whole turns per cycle), velocities (rad/s),
    accelerations (rad/s^2) and time_from_start (s from the cycle start at P);
  * the P/M/N events are marked on the sample at which the cranks arrive there: that sample's
    `effort` is [event code, dwell in s], with code 1 = pick at P, 2 = place at M, 3 = place at
    N. Every other sample has an empty `effort`. Such a sample is inserted at each event time.
/fivebar/joint_trajectory carries setpoints: header.stamp is the time of points[0]; the other
points follow at time_from_start k * period (the look-ahead).
"""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np
from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from ..core.drive import JointLimits, SetpointError, SetpointWindow, check_window
from ..core.motion import EVENT_CODES, EVENT_NAMES, JOINTS, CycleEvent, CycleProfile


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


def msg_to_profile(msg: JointTrajectory, joint_names: tuple[str, ...] = JOINTS) -> CycleProfile:
    if tuple(msg.joint_names) != tuple(joint_names):
        raise MessageError(f'crank profile names joints {list(msg.joint_names)}, expected {list(joint_names)}')
    if len(msg.points) < 2:
        raise MessageError(f'crank profile has {len(msg.points)} points')
    try:
        t = np.array([seconds(p.time_from_start) for p in msg.points])
        pos = np.array([list(p.positions) for p in msg.points], dtype=float).T
        vel = np.array([list(p.velocities) for p in msg.points], dtype=float).T
        acc = np.array([list(p.accelerations) for p in msg.points], dtype=float).T
    except ValueError:
        raise MessageError('crank profile points must all carry 2 positions, velocities and accelerations') from None
    if pos.shape[0] != 2 or vel.shape != pos.shape or acc.shape != pos.shape:
        raise MessageError('crank profile points must all carry 2 positions, velocities and accelerations')
    events = []
    for p in msg.points:
        if len(p.effort) == 2:
            code = round(p.effort[0])
            if code not in EVENT_NAMES:
                raise MessageError(f'unknown cycle event code {p.effort[0]}')
            events.append(CycleEvent(t=seconds(p.time_from_start), name=EVENT_NAMES[code], dwell_s=float(p.effort[1])))
    try:
        return CycleProfile(t=t, pos=pos, vel=vel, acc=acc, events=tuple(events))
    except ValueError as exc:
        raise MessageError(f'crank profile: {exc}') from None


def setpoints_to_msg(stamp: Any, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, period: float,
                     joint_names: tuple[str, ...] = JOINTS) -> JointTrajectory:
    """points[k] is the setpoint at stamp + k * period; pos/vel/acc are (m, 2)."""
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
