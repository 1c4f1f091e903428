"""Serialized setpoint messages to checked windows (ros/windows.py, ros/cdr.py)."""

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from hypothesis import given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from fivebar_packing.drives.native import mc
from fivebar_packing.drives.setpoints import JointLimits, SetpointError
from fivebar_packing.ros.cdr import (
    CdrPoint,
    CdrTrajectory,
    JointStateCdr,
    SetpointsCdr,
    _trajectory_writer,
    cdr_first_point,
    cdr_joint_positions,
    cdr_to_trajectory,
    peek_stamp,
    trajectory_to_cdr,
)
from fivebar_packing.ros.messages import MessageError, msg_to_profile, raw_to_profile, setpoints_to_msg
from fivebar_packing.ros.windows import raw_to_window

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


# -- raw_to_profile: the crank profile read from CDR, as msg_to_profile reads the message ---------
finite = st.floats(-1e6, 1e6, allow_nan=False)
EFFORTS = [[], [], [1.0, 0.3], [2.0, 0.2], [3.0, 0.0], [7.0, 1.0]]  # no event, pick/place events, a bad code


@st.composite
def _trajectories(draw):
    n = draw(st.integers(0, 12))
    msg = JointTrajectory(joint_names=draw(st.sampled_from([['crank_ab', 'crank_fe'], ['crank_ab'], ['a', 'bé']])))
    # ROS strings are C strings: no NUL inside (rclpy would cut the frame_id there)
    msg.header.frame_id = draw(st.text(st.characters(codec='utf-8', blacklist_characters='\x00'), max_size=5))
    msg.header.stamp.sec = draw(st.integers(-2**31, 2**31 - 1))
    t = 0.0
    for _ in range(n):
        t += draw(st.floats(1e-3, 1.0))
        size = draw(st.sampled_from([2, 2, 2, 1, 0, 3]))
        pt = JointTrajectoryPoint(positions=draw(st.lists(finite, min_size=size, max_size=size)),
                                  velocities=draw(st.lists(finite, min_size=2, max_size=2)),
                                  accelerations=draw(st.lists(finite, min_size=2, max_size=2)),
                                  effort=draw(st.sampled_from(EFFORTS)))
        pt.time_from_start.sec, pt.time_from_start.nanosec = int(t), int((t % 1) * 1e9)
        msg.points.append(pt)
    return msg


def _outcome(fn, arg):
    try:
        p = fn(arg)
    except MessageError as exc:
        return 'refused', str(exc).split(':')[0]
    return 'ok', (p.t.tolist(), p.pos.tolist(), p.vel.tolist(), p.acc.tolist(), p.events)


@settings(derandomize=True, max_examples=300, deadline=None)
@given(_trajectories())
def test_raw_to_profile_reads_what_msg_to_profile_reads(msg):
    assert _outcome(lambda raw: raw_to_profile(raw), serialize_message(msg)) == _outcome(msg_to_profile, msg)


@settings(derandomize=True, max_examples=200, deadline=None)
@given(st.data())
def test_a_cut_or_garbled_profile_is_refused_never_a_crash(data):
    raw = bytearray(serialize_message(data.draw(_trajectories())))
    cut = data.draw(st.integers(0, len(raw)))
    garbled = bytes(raw[:cut]) + data.draw(st.binary(max_size=16))
    try:
        raw_to_profile(garbled)
    except MessageError:
        pass


# -- the CDR encoder beside the decoder, against rclpy's own serialization ----------------------
def _plain(msg):
    pts = [CdrPoint(list(p.positions), list(p.velocities), list(p.accelerations), list(p.effort),
                    (p.time_from_start.sec, p.time_from_start.nanosec)) for p in msg.points]
    return CdrTrajectory((msg.header.stamp.sec, msg.header.stamp.nanosec), msg.header.frame_id,
                         list(msg.joint_names), pts)


def _assert_same_bytes(mine, theirs):
    """Equal byte for byte where the value lies: rclpy leaves padding unset, and its buffer may
    run on past the value with unset bytes (its size estimate is generous)."""
    padding = set(_trajectory_writer(cdr_to_trajectory(mine))[0].padding)
    assert len(theirs) >= len(mine)
    assert [i for i in range(len(mine)) if mine[i] != theirs[i] and i not in padding] == []


@settings(derandomize=True, max_examples=300, deadline=None)
@given(_trajectories(), st.integers(0, 999_999_999))
def test_the_encoder_writes_what_rclpy_writes_and_both_read_it_back(msg, nanosec):
    msg.header.stamp.nanosec = nanosec
    theirs = serialize_message(msg)
    mine = trajectory_to_cdr(_plain(msg))
    _assert_same_bytes(mine, theirs)
    assert deserialize_message(mine, JointTrajectory) == msg
    back = cdr_to_trajectory(theirs)
    assert back.stamp == (msg.header.stamp.sec, nanosec) and back.frame_id == msg.header.frame_id
    assert back.joint_names == list(msg.joint_names)
    assert [[list(getattr(b, f)) for f in ('positions', 'velocities', 'accelerations', 'effort')]
            + [b.time_from_start] for b in back.points] == \
        [[list(getattr(p, f)) for f in ('positions', 'velocities', 'accelerations', 'effort')]
         + [(p.time_from_start.sec, p.time_from_start.nanosec)] for p in msg.points]
    assert trajectory_to_cdr(back) == mine
    if msg.points:  # the page's reader of points[0] alone
        names, first = cdr_first_point(theirs)
        assert names == list(msg.joint_names) and list(first) == list(msg.points[0].positions)
    else:
        with pytest.raises(ValueError, match='no points'):
            cdr_first_point(theirs)


doubles = st.floats(allow_nan=False, allow_infinity=True, width=64)


@settings(derandomize=True, max_examples=150, deadline=None)
@given(st.data(), st.integers(1, 60), st.sampled_from([0.001, 0.002, 0.004, 0.0025, 0.02, 1 / 3]),
       st.sampled_from([('crank_ab', 'crank_fe'), ('a',), ('x', 'bé', 'abcdefg')]), st.integers(1, 4))
def test_the_setpoint_template_is_setpoints_to_msg_serialized(data, n_points, step, names, batch):
    ns = np.array(data.draw(st.lists(st.integers(0, 2**31 * 10**9 - 1), min_size=batch, max_size=batch)))
    shape = (batch, n_points, 2)
    pos, vel, acc = (np.array(data.draw(st.lists(doubles, min_size=batch * n_points * 2,
                                                 max_size=batch * n_points * 2))).reshape(shape) for _ in range(3))
    out = SetpointsCdr(n_points, step, names).encode(ns, pos, vel, acc)
    for i in range(batch):
        stamp = Time(sec=int(ns[i]) // 10**9, nanosec=int(ns[i]) % 10**9)
        msg = setpoints_to_msg(stamp, pos[i], vel[i], acc[i], step, names)
        mine = out[i].tobytes()
        _assert_same_bytes(mine, serialize_message(msg))
        assert deserialize_message(mine, JointTrajectory) == msg


# -- the bridge's fast paths: windows read natively, joint_states from a template ---------------
@settings(derandomize=True, max_examples=200, deadline=None)
@given(_trajectories(), st.integers(0, 999_999_999), st.booleans())
def test_the_native_window_reader_reads_what_rclpy_reads(msg, nanosec, swap):
    """The motor core's CDR reader (window_from_cdr) against rclpy's serialisation: the same
    doubles, in the order of the names asked for, for every message of the two joints whose every
    point carries two positions, velocities and accelerations; None for every other (the Python
    path then names what is wrong)."""
    msg.header.stamp.nanosec = nanosec
    names = tuple(msg.joint_names)
    want = (names[::-1] if swap else names) if len(names) == 2 else NAMES
    fields = mc.window_from_cdr(serialize_message(msg), list(want))
    well_formed = len(names) == 2 and set(names) == set(want) and len(msg.points) > 0 and all(
        len(p.positions) == len(p.velocities) == len(p.accelerations) == 2 for p in msg.points)
    assert (fields is not None) == well_formed
    if fields is None:
        return
    t, pos, vel, acc = fields
    expect_t = (msg.header.stamp.sec + nanosec * 1e-9) + np.array(
        [p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in msg.points])
    order = [names.index(n) for n in want]
    assert np.array_equal(t, expect_t)
    for got, field in ((pos, 'positions'), (vel, 'velocities'), (acc, 'accelerations')):
        assert np.array_equal(got, np.array([list(getattr(p, field)) for p in msg.points])[:, order], equal_nan=True)


def test_truncated_or_foreign_bytes_are_left_to_the_python_reader():
    raw = _raw()
    assert mc.window_from_cdr(raw, list(NAMES)) is not None
    end = len(trajectory_to_cdr(cdr_to_trajectory(raw)))  # rclpy's buffer may run on past the message
    for cut in range(end):  # every prefix: never a crash, never a window
        assert mc.window_from_cdr(raw[:cut], list(NAMES)) is None
    assert mc.window_from_cdr(raw, ['crank_ab', 'other']) is None
    assert mc.window_from_cdr(_raw(names=('crank_ab', 'crank_ab')), list(NAMES)) is None
    assert mc.window_from_cdr(b'\x01\x00' + raw[2:], list(NAMES)) is None  # big-endian: not read here


@settings(derandomize=True, max_examples=60, deadline=None)
@given(st.lists(doubles, min_size=4, max_size=4), st.integers(0, 2**31 * 10**9 - 1),
       st.sampled_from([('crank_ab', 'crank_fe'), ('a', 'bé')]))
def test_joint_states_from_the_template_are_what_rclpy_writes(values, stamp_ns, names):
    mine = JointStateCdr(names).encode(stamp_ns, values[:2], values[2:])
    msg = deserialize_message(mine, JointState)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(stamp_ns, 1_000_000_000)
    assert tuple(msg.name) == names and msg.header.frame_id == '' and list(msg.effort) == []
    assert list(msg.position) == values[:2] and list(msg.velocity) == values[2:]
    theirs = serialize_message(msg)
    assert len(theirs) >= len(mine) and deserialize_message(theirs, JointState) == msg


@settings(derandomize=True, max_examples=60, deadline=None)
@given(st.lists(doubles, max_size=4), st.integers(-2**31, 2**31 - 1), st.integers(0, 999_999_999),
       st.text(st.characters(codec='utf-8', blacklist_characters='\x00'), max_size=4),
       st.sampled_from([['crank_ab', 'crank_fe'], ['a', 'bé', 'c'], []]))
def test_the_page_reads_joint_states_as_rclpy_wrote_them(positions, sec, nanosec, frame_id, names):
    msg = JointState(name=names, position=positions, velocity=[1.0] * len(positions))
    msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id = sec, nanosec, frame_id
    raw = serialize_message(msg)
    t, got_names, got = cdr_joint_positions(raw)
    assert t == sec + nanosec * 1e-9 and got_names == names and got.tolist() == positions
    for bad in (raw[:3], b'\x01\x00' + raw[2:]):  # too short; big-endian, not read here
        with pytest.raises(ValueError):
            cdr_joint_positions(bad)
