"""Setpoint messages -> the bridge's checked setpoint windows (drives.setpoints)."""

from __future__ import annotations

import struct

import numpy as np
from rclpy.serialization import deserialize_message
from trajectory_msgs.msg import JointTrajectory

from ..drives.setpoints import JointLimits, SetpointError, SetpointWindow, check_window
from .cdr import RaggedError, trajectory_arrays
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
    """msg_to_window of a serialized message, read with the project's CDR reader (ros/cdr.py):
    rclpy's conversion to Python objects and back to arrays cost the bridge ~0.6 ms a window.
    Points of unequal sizes go through rclpy, for msg_to_window's own refusals. Bytes that are no
    JointTrajectory are a SetpointError too, never an error that ends the node."""
    try:
        arr = trajectory_arrays(raw)
    except RaggedError:
        try:
            msg = deserialize_message(raw, JointTrajectory)
        except (TypeError, RuntimeError) as exc:
            raise SetpointError(f'unreadable message ({len(raw)} bytes): {exc}') from None
        return msg_to_window(msg, joint_names, limits)
    except (struct.error, ValueError, UnicodeDecodeError) as exc:
        raise SetpointError(f'unreadable message ({len(raw)} bytes): {exc}') from None
    n = len(arr.joint_names)
    if arr.t.size == 0:
        raise SetpointError('no points')
    if arr.pos.shape[1] != n:
        raise SetpointError(f'every point needs {n} positions')
    has_va = arr.vel.shape[1] == n and arr.acc.shape[1] == n
    t = (arr.stamp[0] + arr.stamp[1] * 1e-9) + arr.t
    return check_window(arr.joint_names, joint_names, t, arr.pos, arr.vel if has_va else None,
                        arr.acc if has_va else None, limits)
