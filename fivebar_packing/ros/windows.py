"""Setpoint messages -> the bridge's checked setpoint windows (drives.setpoints)."""

from __future__ import annotations

import numpy as np
from rclpy.serialization import deserialize_message
from trajectory_msgs.msg import JointTrajectory

from ..drives.native import mc as _motor_core
from ..drives.setpoints import JointLimits, SetpointError, SetpointWindow, check_window, checked_window
from .messages import seconds, stamp_seconds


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
    """msg_to_window of a serialized message. A well-formed window of the two joints, the
    stream's every message, is read by the motor core's CDR reader (native: some 20 us here,
    where rclpy's conversion to Python objects and back to arrays took 0.6 ms); anything else by
    rclpy and msg_to_window, which name what is wrong. Bytes that are no JointTrajectory are a
    SetpointError too (rclpy raises TypeError or RuntimeError for them), never an error that
    ends the node."""
    if len(joint_names) == 2:
        fields = _motor_core.window_from_cdr(raw, list(joint_names))
        if fields is not None:
            return checked_window(*fields, limits, joint_names)
    try:
        msg = deserialize_message(raw, JointTrajectory)
    except (TypeError, RuntimeError) as exc:
        raise SetpointError(f'unreadable message ({len(raw)} bytes): {exc}') from None
    return msg_to_window(msg, joint_names, limits)
