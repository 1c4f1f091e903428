"""Messages <-> the cell's types: crank profiles, setpoints, joint states, JSON strings.

/fivebar/crank_profile (trajectory_msgs/JointTrajectory) carries one whole double cycle:
  * joint_names = [crank_ab, crank_fe]; every sample has positions (rad, unwrapped: the last
    sample is the first plus the cranks' whole turns per cycle), velocities (rad/s),
    accelerations (rad/s^2) and time_from_start (s from the cycle start at P);
  * the P/M/N events are marked on the sample at which the cranks arrive there: that sample's
    `effort` is [event code, dwell in s], with code 1 = pick at P, 2 = place at M, 3 = place at
    N. Every other sample has an empty `effort`. Such a sample is inserted at each event time.
/fivebar/joint_trajectory carries setpoints: header.stamp is the time of points[0]; the other
points follow at time_from_start k * step (the look-ahead; step = lookahead_stride periods).
"""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np
from builtin_interfaces.msg import Duration
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from ..motion.trajectory import EVENT_CODES, EVENT_NAMES, JOINTS, CycleEvent, CycleProfile
from .cdr import cdr_to_trajectory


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


def stamp_seconds(stamp: Any) -> float:
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9
