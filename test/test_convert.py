"""Serialized setpoint messages to checked windows (ros/convert.py)."""

import pytest
from rclpy.serialization import serialize_message
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from fivebar_packing.core.drive import JointLimits, SetpointError
from fivebar_packing.ros.convert import peek_stamp, raw_to_window

NAMES = ('crank_ab', 'crank_fe')


def _raw(names=NAMES, value=0.5):
    m = JointTrajectory(joint_names=list(names))
    m.header.stamp.sec, m.header.stamp.nanosec = 1_797_000_000, 250_000_000
    m.points = [JointTrajectoryPoint(positions=[value, value], velocities=[0.0, 0.0], accelerations=[0.0, 0.0])]
    return serialize_message(m)


def test_stamp_is_read_from_the_bytes_and_the_window_checked():
    raw = _raw()
    assert peek_stamp(raw) == pytest.approx(1_797_000_000.25)
    w = raw_to_window(raw, NAMES, JointLimits())
    assert w.stamp == pytest.approx(1_797_000_000.25) and w.pos[0, 1] == 0.5
    with pytest.raises(SetpointError, match='joint names'):
        raw_to_window(_raw(names=('a', 'b')), NAMES, JointLimits())


def test_unreadable_bytes_are_a_refusal_not_a_crash():
    assert peek_stamp(b'\x01\x00') is None
    with pytest.raises(SetpointError, match='unreadable message'):
        raw_to_window(b'\x00\x01\x00\x00garbage', NAMES, JointLimits())
