"""trajectory_node's sequencing in simulated time: an injected clock and no stream thread.

The test makes the node with `clock=` (a fake monotonic clock it advances itself) and
`stream_thread=False`, and calls `step()` once a period, as the stream thread does at each deadline.
What the node publishes is recorded at its publishers, and inputs (profile, feedback, the CAN
bridge's state, the services) are handed to its callbacks directly, so nothing depends on the
host's timing: every event, every counter and every setpoint is the same on every run.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, String
from std_srvs.srv import Trigger

from fivebar_packing.cell import state as cell
from fivebar_packing.cell.handshake import START_HOLD_S
from fivebar_packing.config import shipped_config
from fivebar_packing.nodes.trajectory_node import TrajectoryNode
from fivebar_packing.ros.cdr import cdr_to_trajectory
from fivebar_packing.ros.messages import profile_to_msg

RATE = 100
PERIOD = 1.0 / RATE
DOUBLE = ['pick:P', 'place:M', 'pick:P', 'place:N']


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class Recorder:
    """A publisher's publish, recorded: (stream time, what was published)."""

    def __init__(self, node: TrajectoryNode, pub: Any) -> None:
        self.node, self.items = node, []
        pub.publish = lambda msg: self.items.append((node.stream_time, msg))


class Sim:
    """One TrajectoryNode, stepped in simulated time."""

    def __init__(self, context: Context, raw_profile: bytes, **params: Any) -> None:
        self.clock = FakeClock()
        overrides = [Parameter('motor_rate_hz', value=RATE), Parameter('lookahead_s', value=0.05)]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        self.node = TrajectoryNode(context=context, clock=self.clock, stream_thread=False,
                                   parameter_overrides=overrides)
        self.raw_profile = raw_profile
        self.traj = Recorder(self.node, self.node.traj_pub)
        self.events = Recorder(self.node, self.node.event_pub)
        self.suction = Recorder(self.node, self.node.suction_pub)
        self.states = Recorder(self.node, self.node.state_pub)
        self.decimated = Recorder(self.node, self.node.decimated_pub)

    def run(self, seconds: float, until: Any = None) -> list[str]:
        """Step for `seconds` of simulated time (or until until(events so far) holds); the
        clock moves one period a step, the cycle_state timer's work is done every 0.2 s."""
        out: list[str] = []
        for k in range(round(seconds * RATE)):
            self.clock.t += PERIOD
            out += self.node.step()
            if k % round(0.2 * RATE) == 0:
                self.node._publish_state()
            if until is not None and until(out):
                break
        return out

    def state(self) -> dict[str, Any]:
        self.node._publish_state()
        return json.loads(self.states.items[-1][1].data)

    def setpoints(self, since: float = -1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Stamps (s since the node's start), positions and velocities of points[0] streamed after `since`."""
        rows = []
        for t, raw in self.traj.items:
            if t > since:
                msg = cdr_to_trajectory(raw)
                rows.append((t, list(msg.points[0].positions), list(msg.points[0].velocities)))
        return (np.array([r[0] for r in rows]), np.array([r[1] for r in rows]), np.array([r[2] for r in rows]))

    def event_names(self) -> list[str]:
        return [deserialize_message(raw, String).data for _, raw in self.events.items]

    def suction_values(self) -> list[bool]:
        return [deserialize_message(raw, Bool).data for _, raw in self.suction.items]

    def call(self, name: str) -> Trigger.Response:
        handler = {'start': self.node._start, 'stop': self.node._stop, 'resume': self.node._resume}[name]
        return handler(Trigger.Request(), Trigger.Response())

    def bridge(self, state: str, position: list[float] | None = None) -> None:
        doc: dict[str, Any] = {'state': state, 'reason': 'test'}
        if position is not None:
            doc['position'] = position
        self.node._on_bridge_state(String(data=json.dumps(doc)))


@pytest.fixture(scope='module')
def raw_profile() -> bytes:
    doc = cell.paper_state(cell.CellRequest(cycle_s=None), shipped_config('paper_mechanism.yaml'))
    return bytes(serialize_message(profile_to_msg(cell.doc_profile(doc))))


@pytest.fixture
def context():
    ctx = Context()
    rclpy.init(context=ctx)
    nodes: list[TrajectoryNode] = []
    try:
        yield ctx, nodes
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)


@pytest.fixture
def sim(context, raw_profile):
    def make(**params: Any) -> Sim:
        s = Sim(context[0], raw_profile, **params)
        context[1].append(s.node)
        return s
    return make


def _in_order(events: list[str]) -> bool:
    """Every place right after a pick (a restart goes back to the cycle's start: P, then M)."""
    return all(i > 0 and events[i - 1] == 'pick:P' for i, e in enumerate(events) if e.startswith('place'))


def test_no_thread_runs_and_nothing_streams_until_stepped(sim):
    s = sim()
    assert not s.node._thread.is_alive()
    s.clock.t += 5.0
    assert s.traj.items == [] and s.events.items == []
    s.run(0.1)
    assert len(s.traj.items) == 10  # one message a step
    t, _pos, vel = s.setpoints()
    assert np.allclose(np.diff(t), PERIOD) and (vel == 0).all() and s.state()['state'] == 'idle'


def test_the_decimated_copy_is_every_nth_message_byte_for_byte(sim, raw_profile):
    s = sim(decimated_rate_hz=25)  # every 4th period at 100 Hz
    s.node._on_profile(raw_profile)
    s.run(2.0)
    whole = dict(s.traj.items)
    assert len(s.decimated.items) == len(s.traj.items) // 4
    for t, raw in s.decimated.items:
        assert whole[t] == raw
    assert np.allclose(np.diff([t for t, _ in s.decimated.items]), 4 * PERIOD)


def test_a_decimated_rate_at_or_above_the_motor_rate_copies_every_message_and_0_none(sim, raw_profile):
    for rate, copies in ((1000, 50), (0, 0)):
        s = sim(decimated_rate_hz=rate)
        s.node._on_profile(raw_profile)
        s.run(0.5)
        assert len(s.traj.items) == 50 and len(s.decimated.items) == copies


def test_a_double_cycle_then_the_next_pick_with_suction_and_counters(sim, raw_profile):
    s = sim()
    s.node._on_profile(raw_profile)  # auto_start: the start from rest holds START_HOLD_S, then moves
    assert s.state()['state'] == 'starting'
    t_start = s.node.stream_time
    events = s.run(30.0, until=lambda ev: len(ev) >= 5)
    assert events == [*DOUBLE, 'pick:P']  # P -> M -> P -> N -> P
    assert s.event_names() == events
    # suction on at each pick, off at each place, one message per event
    assert s.suction_values() == [True, False, True, False, True]
    assert s.node._carrying
    st = s.state()
    assert (st['state'], st['packages_placed'], st['cycles'], st['crate_fill']) == ('cycling', 2, 1, 2)
    assert st['last_event'] == 'pick:P' and not st['crate_full']
    # the start hold, then motion; the events come at the profile's times, a period after the start
    t, pos, vel = s.setpoints(since=t_start)
    held = t < t_start + START_HOLD_S - 1e-9
    assert held.any() and (vel[held] == 0).all() and np.ptp(pos[held], axis=0).max() == 0.0
    assert np.abs(vel[~held]).max() > 0
    pick2 = [t for t, raw in s.events.items][4]
    place_n = [t for t, raw in s.events.items][3]
    prof = s.node.seq.profile
    t_place_n = next(ev.t for ev in prof.events if ev.name == 'place:N')
    assert pick2 - place_n == pytest.approx(prof.cycle_s - t_place_n, abs=2 * PERIOD)
    # stamps: exactly one period apart, the stream's own clock
    assert np.allclose(np.diff(t), PERIOD)


def test_stop_holds_and_a_start_mid_carry_places_without_a_second_pick(sim, raw_profile):
    s = sim()
    s.node._on_profile(raw_profile)
    s.run(30.0, until=lambda ev: ev[-1:] == ['pick:P'])  # a package in the cup
    assert s.node._carrying
    r = s.call('stop')
    assert r.success and r.message == 'state stopping'
    s.run(3.0)
    assert s.state()['state'] == 'holding'
    t_hold = s.node.stream_time
    assert s.run(10.0) == []  # no events while holding
    _, pos, vel = s.setpoints(since=t_hold)
    assert (vel == 0).all() and np.ptp(pos, axis=0).max() == 0.0  # at rest, in one place
    assert s.call('resume').message == 'not paused'
    assert s.call('start').success
    events = s.run(30.0, until=lambda ev: len(ev) >= 4)
    # back to P with the package still in the cup: the next event is its place, not a pick
    assert events == ['place:M', 'pick:P', 'place:N', 'pick:P']
    all_events = s.event_names()
    assert all_events == ['pick:P', 'place:M', 'pick:P', 'place:N', 'pick:P']  # nothing doubled or lost
    assert _in_order(all_events)
    st = s.state()
    assert (st['packages_placed'], st['cycles'], st['crate_fill']) == (2, 1, 2)


def test_a_fault_holds_and_ready_restarts_from_the_fed_back_position(sim, raw_profile):
    s = sim()
    s.node._on_profile(raw_profile)
    s.run(30.0, until=lambda ev: len(ev) >= 2)  # pick:P, place:M
    s.bridge('fault')
    t_fault = s.node.stream_time
    assert s.run(5.0) == []  # holding where the setpoints were
    _, pos, vel = s.setpoints(since=t_fault)
    assert (vel == 0).all() and np.ptp(pos, axis=0).max() == 0.0
    assert s.state()['state'] == 'holding'
    # the drives were stopped a little elsewhere; the bridge, recovered, reports where they are
    fed_back = pos[-1] + np.array([0.05, -0.03])
    s.node._on_feedback(JointState(name=['crank_ab', 'crank_fe'], position=list(fed_back), velocity=[0.0, 0.0]))
    s.bridge('ready', list(fed_back))
    t_ready = s.node.stream_time
    assert s.state()['state'] == 'starting'
    s.run(0.05)
    s.bridge('following')  # the bridge took up the stream, which starts where the cranks are
    events = s.run(30.0, until=lambda ev: len(ev) >= 3)
    # from exactly the fed-back position: held there START_HOLD_S, then the jerk-limited start
    t, pos, vel = s.setpoints(since=t_ready)
    held = t < t_ready + START_HOLD_S - 1e-9
    assert held.sum() == pytest.approx(START_HOLD_S * RATE, abs=1)
    assert np.allclose(pos[held], fed_back, atol=1e-12) and (vel[held] == 0).all()
    moving = ~held
    assert np.abs(vel[moving][:20]).max() > 0 and np.abs(pos[moving][0] - fed_back).max() < 1e-3  # no jump
    assert events == ['pick:P', 'place:M', 'pick:P']  # the restart goes back to the cycle's start at P
    assert _in_order(s.event_names())
    st = s.state()
    assert (st['state'], st['packages_placed'], st['cycles']) == ('cycling', 2, 1)


def test_ready_while_idle_with_auto_start_off_only_holds(sim, raw_profile):
    s = sim(auto_start=False)
    s.node._on_profile(raw_profile)
    s.bridge('ready', [0.1, 0.2])
    assert s.run(10.0) == [] and s.state()['state'] == 'idle'
    _, pos, vel = s.setpoints()
    assert np.allclose(pos[-1], [0.1, 0.2]) and (vel == 0).all()


def test_a_full_crate_pauses_at_p_until_resumed(sim, raw_profile):
    s = sim(crate_rows=1, crate_layers=1)  # two packages fill it
    s.node._on_profile(raw_profile)
    events = s.run(30.0, until=lambda ev: len(ev) >= 4)
    assert events == DOUBLE
    assert s.run(20.0) == []  # paused at P: no pick for the next crate
    st = s.state()
    assert (st['state'], st['crate_fill'], st['crate_capacity'], st['crate_full']) == ('paused', 2, 2, True)
    _, pos, vel = s.setpoints(since=s.node.stream_time - 5.0)
    assert (vel == 0).all() and np.ptp(pos, axis=0).max() == 0.0
    r = s.call('resume')
    assert r.success and r.message == 'resumed with an empty crate'
    events = s.run(30.0, until=lambda ev: len(ev) >= 4)
    assert events == DOUBLE
    assert s.run(5.0) == []  # on to the cycle's end at P, full again
    st = s.state()
    assert (st['packages_placed'], st['cycles'], st['crate_fill'], st['state']) == (4, 2, 2, 'paused')
    assert s.suction_values() == [True, False] * 4


def test_a_bridge_fault_while_paused_leaves_the_cell_paused_for_resume(sim, raw_profile):
    """The crate full, the cranks at P: a drive fault and its recovery (ready at the fed-back
    position) keep the cell paused with the crate full, and resume (packing_cell's, in simulation)
    goes on with an empty one."""
    s = sim(crate_rows=1, crate_layers=1)
    s.node._on_profile(raw_profile)
    assert s.run(30.0, until=lambda ev: len(ev) >= 4) == DOUBLE
    s.run(5.0)
    assert s.state()['state'] == 'paused'
    at_p = s.node.seq.setpoint(s.node.stream_time).pos
    s.bridge('fault')
    assert s.run(1.0) == [] and s.state()['state'] == 'paused'
    s.bridge('ready', list(at_p + 0.001))
    assert s.run(5.0) == []
    st = s.state()
    assert (st['state'], st['crate_fill'], st['crate_full']) == ('paused', 2, True)
    r = s.call('resume')
    assert r.success and r.message == 'resumed with an empty crate'
    assert s.run(30.0, until=lambda ev: len(ev) >= 4) == DOUBLE
    assert s.state()['packages_placed'] == 4


def test_a_missed_deadline_resynchronises_the_stream_without_changing_the_plan(sim, raw_profile):
    s = sim()
    s.node._on_profile(raw_profile)
    s.run(30.0, until=lambda ev: len(ev) >= 1)
    s.clock.t += 1.0  # the thread was a second late: it resynchronises to now, the plan goes on
    s.node.resync()
    events = s.run(30.0, until=lambda ev: len(ev) >= 4)
    assert events == ['place:M', 'pick:P', 'place:N', 'pick:P']
    st = s.state()
    assert (st['packages_placed'], st['cycles']) == (2, 1)


def test_a_bridge_that_does_not_take_up_the_stream_gets_a_longer_hold_at_the_fed_back_position(sim, raw_profile):
    s = sim()
    s.node._on_profile(raw_profile)
    s.run(30.0, until=lambda ev: len(ev) >= 1)
    fed_back = [0.3, -0.2]
    s.node._on_feedback(JointState(name=['crank_ab', 'crank_fe'], position=fed_back, velocity=[0.0, 0.0]))
    s.bridge('ready', fed_back)
    s.run(0.5)  # held within the take-up time: no retry yet
    assert s.node.handshake.take_up_hold == START_HOLD_S
    s.node._on_feedback(JointState(name=['crank_ab', 'crank_fe'], position=fed_back, velocity=[0.0, 0.0]))
    s.run(0.7)  # still 'ready' after BRIDGE_TAKE_UP_S: the start is made again, holding twice as long
    assert s.node.handshake.take_up_hold == 2 * START_HOLD_S
    t_retry = s.node.stream_time
    s.bridge('following')
    assert s.node.handshake.take_up_hold == START_HOLD_S
    events = s.run(30.0, until=lambda ev: len(ev) >= 2)
    # the retry holds at the fed-back position (where the drives, not following, still are)
    _t, pos, vel = s.setpoints(since=t_retry)
    assert np.allclose(pos[:10], fed_back) and (vel[:10] == 0).all()
    assert events == ['place:M', 'pick:P']  # back at P with the package in the cup: placed, not picked again
    assert _in_order(s.event_names())
