"""can_bridge_node's native feedback path without its thread: the take rule (which setpoint
messages go to the core, in which order, and what is refused and named) and joint_states from the
core's feedback, on a bridge of simulated drives and a SteppedClock. No thread, no sleep."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fivebar_packing._motor_core as mc
from fivebar_packing._motor_core import testing as mct
from fivebar_packing.drives.bridge import BridgeConfig, BridgeState, CanBridge, SimSpec, SteppedClock
from fivebar_packing.drives.setpoints import JointCalibration
from fivebar_packing.ros.cdr import JointStateCdr, SetpointsCdr
from fivebar_packing.ros.streams import describe_streams, stream_identity

EDS = Path(__file__).resolve().parents[2] / 'config' / 'hybrid_servo.eds'
JOINTS = (JointCalibration('crank_ab', 1), JointCalibration('crank_fe', 2))
NAMES = [j.name for j in JOINTS]
RATE = 500
PERIOD = 1.0 / RATE
POINTS = 11
A = stream_identity('/fivebar/trajectory_node', 0xA)
B = stream_identity('/fivebar/trajectory_node', 0xB)


@pytest.fixture
def cell(tmp_path):
    f = Feed(tmp_path)
    yield f
    f.bridge.close()


class Feed:
    """A stepped bridge, ready, and the take rule feeding it."""

    def __init__(self, tmp_path: Path):
        cfg = BridgeConfig(joints=JOINTS, eds=EDS, motor_rate_hz=RATE, can_log_file=str(tmp_path / 'can.log'))
        self.bridge = CanBridge(cfg, sim=SimSpec(), clock=SteppedClock())
        self.bridge.open()
        assert self.bridge.state == BridgeState.READY
        self.take = mct.SetpointTake(NAMES)
        self.home = np.array(self.bridge.positions())
        self._cdr: dict[str, SetpointsCdr] = {}

    def message(self, frame_id: str, offset: float = 0.0, delay: float = 0.0) -> bytes:
        """A window at rest at the fed-back positions (+ offset), stamped now (+ delay)."""
        cdr = self._cdr.setdefault(frame_id, SetpointsCdr(POINTS, PERIOD, tuple(NAMES), frame_id=frame_id))
        pos = np.broadcast_to(self.home + offset, (1, POINTS, 2))
        zeros = np.zeros((1, POINTS, 2))
        stamp = round((self.bridge.clock.now + 0.37 * PERIOD + delay) * 1e9)
        return bytes(cdr.encode(np.array([stamp]), pos, zeros, zeros)[0])

    def run(self, *messages: bytes) -> mc.Snapshot:
        self.take.take(list(messages), self.bridge.core, PERIOD)
        self.bridge.step()
        return self.bridge.poll()


def test_of_one_take_the_newest_message_goes_to_the_core_and_is_followed(cell):
    f = cell
    s = f.run(f.message(A), f.message(A, delay=1e-4), f.message(A, delay=2e-4))
    assert s.state is mc.State.FOLLOWING
    assert s.following_tag == 3  # the tag is the message's number among all taken: the newest
    assert f.take.counters() == {'taken': 3, 'unreadable': 0, 'submitted': 1, 'refusals_dropped': 0}
    s = f.run(f.message(A))
    assert f.take.followed == s.following_stream == mct.stream_number(A.encode()) and s.following_tag == 4
    # a quarter of the look-ahead (10 periods), within [a period, 8 ms]
    assert f.take.take_interval == pytest.approx(10 * PERIOD / 4)
    assert f.take.pop_refusals() == []


def test_another_stream_is_refused_by_the_core_and_named_while_one_is_followed(cell):
    f = cell
    f.run(f.message(A))
    f.run(f.message(A))
    for _ in range(3):
        s = f.run(f.message(B, offset=0.001), f.message(A))  # B's first: A's still goes in first
        assert s.following_stream == mct.stream_number(A.encode())
    assert s.refused == 3 and s.following_tag == 2 * 3 + 2
    refusals = f.take.pop_refusals()
    assert [(r[0], r[2], r[3]) for r in refusals] == [(mct.stream_number(B.encode()), True, None)] * 3
    assert all(why == refusals[0][1] and why for _, why, _, _ in refusals)
    streams = f.take.streams()
    assert [(frame_id, refused) for _, frame_id, refused in streams] == [(A, 0), (B, 3)]
    text = describe_streams(streams, f.take.followed)
    assert text == ('following /fivebar/trajectory_node (session 000000000000000a); refused: '
                    '/fivebar/trajectory_node (session 000000000000000b) (3 windows)')


def test_unreadable_messages_are_counted_and_handed_back_never_to_the_core(cell):
    f = cell
    three = SetpointsCdr(POINTS, PERIOD, ('crank_ab', 'crank_fe', 'x'), n_joints=3, frame_id=A)
    z = np.zeros((1, POINTS, 3))
    bad = [b'\x00\x01\x00\x00garbage', bytes(three.encode(np.array([10**9]), z, z, z)[0])]
    for raw in bad:
        s = f.run(raw)
        assert s.state is mc.State.READY and s.refused == 0 and s.following_tag == 0
    assert f.take.counters()['unreadable'] == 2 and f.take.counters()['submitted'] == 0
    assert [(raw, why) for _, why, _, raw in f.take.pop_refusals()] == [(bad[0], ''), (bad[1], '')]
    assert f.take.pop_refusals() == []


def test_while_none_is_followed_the_stream_followed_last_is_picked_else_the_last_message(cell):
    f = cell
    a, b = mct.stream_number(A.encode()), mct.stream_number(B.encode())
    s = f.run(f.message(B), f.message(A))  # none followed yet: the last message's stream
    assert s.following_stream == a
    f.run(f.message(A))
    assert f.take.followed == a  # seen at the take after the core took it up
    f.bridge.disable()  # following none; A was followed last
    f.bridge.enable()
    assert f.bridge.state == BridgeState.READY
    s = f.run(f.message(A), f.message(B))
    assert s.following_stream == a, 'the stream followed last comes first when none is followed'
    f.bridge.disable()
    f.bridge.enable()
    s = f.run(f.message(B))
    assert s.following_stream == b


def test_refusals_not_drained_are_dropped_oldest_first_and_counted(cell):
    f = cell
    for i in range(40):  # one take each: of one take only a stream's newest message is read
        f.take.take([bytes([0, 1, 0, 0, i])], f.bridge.core, PERIOD)
    kept = f.take.pop_refusals()
    assert [raw[-1] for _, _, _, raw in kept] == list(range(8, 40))
    assert f.take.counters()['refusals_dropped'] == 8 and f.take.counters()['unreadable'] == 40


def test_stream_numbers_are_stable_distinct_and_never_zero():
    ids = [b'', A.encode(), B.encode(), b'x' * 300]
    numbers = [mct.stream_number(i) for i in ids]
    assert numbers == [mct.stream_number(i) for i in ids]
    assert len(set(numbers)) == len(numbers) and 0 not in numbers


def test_joint_states_are_the_python_encoders_bytes_once_per_new_feedback_time(cell):
    f = cell
    cdr = JointStateCdr(tuple(NAMES))
    feed = mct.JointStateFeed(cdr.template, cdr.pos_at, cdr.vel_at)
    for _ in range(3):
        f.run(f.message(A, offset=0.01))
        msg = feed.next(f.bridge.core)
        axes = f.bridge.poll().axes
        t = min(a.feedback_time for a in axes)
        assert msg == cdr.encode(round(t * 1e9), [a.position for a in axes], [a.velocity for a in axes])
        assert feed.next(f.bridge.core) is None  # no new feedback since
    with pytest.raises(ValueError, match='template'):
        mct.JointStateFeed(cdr.template[:20], cdr.pos_at, cdr.vel_at)
