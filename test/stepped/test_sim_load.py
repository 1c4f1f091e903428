"""The simulated drives feel the load (issue 19, point 5): with the linkage's dynamics and the
servo's peak curve (drives/sim_load.py) on the SimBus, the cell's default profile runs a whole
double cycle within the curve, and the same path 2.5 times as fast (a 2 s double cycle) asks for
more torque than the curve gives, lags and ends in the core's following-error fault naming the
drive. (Under the nodes' default caps: at 1.5 times the speed the torque passes the curve for a
few SYNCs only, at 1.75 times the lag reaches half the cell's 0.2 rad, from twice on it faults.)
Late and skipped SYNCs, as a busy host sends them, cost the drives nothing of their own.

Deterministic: a CanBridge on a SteppedClock, one `step()` per period, no thread and no sleep.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

import fivebar_packing._motor_core as mc
from fivebar_packing.cell.state import CellRequest, doc_mechanism, doc_profile, paper_state, shipped_cell_request
from fivebar_packing.config import shipped_config
from fivebar_packing.drives.bridge import BridgeConfig, BridgeState, CanBridge, SimSpec, SteppedClock, sim_spec
from fivebar_packing.drives.setpoints import JointCalibration, JointLimits, SetpointWindow
from fivebar_packing.drives.sim_load import load_table, sim_load_doc
from fivebar_packing.drives.sim_od import od_entries
from fivebar_packing.motion.servo import drive_model
from fivebar_packing.motion.trajectory import CycleProfile

EDS = Path(__file__).resolve().parents[2] / 'config' / 'hybrid_servo.eds'
# The gear of config/servo.yaml (10:1): with 10000 counts a motor turn, a count is 6e-5 rad at the
# crank, fine enough that the lag's response to a one-count step of the target needs little torque.
JOINTS = (JointCalibration('crank_ab', 1, gear_ratio=10.0),
          JointCalibration('crank_fe', 2, gear_ratio=10.0, direction=-1, zero_offset=500))
FAST = 2.5
RATE = 500
PERIOD = 1.0 / RATE
POINTS = 11  # a window like trajectory_node's: now + k periods


def paper_cell(req: CellRequest) -> tuple[CycleProfile, SimSpec]:
    """The cell profile of the paper's mechanism under req (cycle_s: auto, config/servo.yaml) and
    the simulated drives with that mechanism's load."""
    doc = paper_state(req, shipped_config('paper_mechanism.yaml'))
    return doc_profile(doc), sim_spec(load_file='paper_mechanism.yaml')


@pytest.fixture(scope='module')
def cell() -> tuple[CycleProfile, SimSpec]:
    """Under the nodes' default caps (6 rad/s, 40 rad/s^2, 5000 rad/s^3)."""
    return paper_cell(CellRequest(cycle_s=None))


@pytest.fixture(scope='module')
def shipped_cell() -> tuple[CycleProfile, SimSpec]:
    """Under the caps of config/packing_cell.yaml, where the torque curve binds."""
    return paper_cell(shipped_cell_request())


def run_cycle(profile: CycleProfile, sim: SimSpec, speed: float = 1.0,
              late: Callable[[int], float] | None = None) -> tuple[CanBridge, float]:
    """Stream one double cycle of `profile` played `speed` times as fast to a bridge on simulated
    drives; ends at the cycle's end or at a fault. late(k): how late the host wakes for the k-th
    SYNC, in periods: whole periods are slots the loop skips (the next one's targets sampled at
    its slot), the fraction a wake that late in its slot. Returns the bridge and the largest
    following error seen (rad)."""
    cfg = BridgeConfig(joints=JOINTS, eds=EDS, motor_rate_hz=RATE,
                       limits=JointLimits(max_velocity=30.0, max_acceleration=500.0))  # the core passes both profiles
    start = profile.sample(0.0)[0][:, 0]
    bridge = CanBridge(cfg, sim=SimSpec(lag_s=sim.lag_s, initial_rad=(start[0], start[1]), load=sim.load),
                       clock=SteppedClock())
    bridge.open()
    t0 = bridge.clock.now + 0.37 * PERIOD
    worst = 0.0
    k = 0
    while bridge.clock.now - t0 < profile.cycle_s / speed:
        k += 1
        skip, frac = divmod(late(k), 1.0) if late is not None else (0.0, 0.0)
        bridge.clock.now_ns += int(skip) * round(PERIOD * 1e9)
        tt = bridge.clock.now + 0.37 * PERIOD + np.arange(POINTS) * PERIOD
        pos, vel, acc = profile.sample(speed * (tt - t0))
        why = bridge.submit(SetpointWindow(tt, pos.T, speed * vel.T, speed**2 * acc.T))
        assert why == '', why
        bridge.step(late_ns=round(frac * PERIOD * 1e9))
        snap = bridge.poll()
        if bridge.state == BridgeState.FAULT:
            break
        worst = max(worst, *(abs(a.following_error) for a in snap.axes))
    return bridge, worst


def drives(bridge: CanBridge) -> list[mc.SimDrive]:
    return [bridge.bus.drive(j.node_id) for j in JOINTS]


def test_the_default_profile_runs_a_double_cycle_within_the_torque_curve(cell):
    profile, sim = cell
    bridge, worst = run_cycle(profile, sim)
    assert bridge.state == BridgeState.FOLLOWING, bridge.reason
    assert worst < 0.05  # the lag's own error: far inside the 0.2 rad limit
    for d in drives(bridge):
        assert d.torque_limited_syncs == 0
        # The load is felt (gravity and the inertia) and stays inside the planning margin.
        assert 0.2 < d.peak_torque_use < 0.85, d.peak_torque_use
    bridge.close()


def test_at_the_shipped_caps_late_and_skipped_syncs_cost_no_following_error(shipped_cell):
    """A busy host wakes late for some SYNCs (by up to 0.9 of a period) and misses some slots
    altogether (one to five periods, the next SYNC's targets sampled at its slot). The simulated
    drives move for the slots that passed, the target interpolated linearly, so the torque and
    the lag stay what they are on time: before, a skipped slot read as a step of the target,
    asked the load for a burst of torque past the curve, and at the shipped caps ran the cell
    into a following-error fault."""
    profile, sim = shipped_cell
    on_time, worst_on_time = run_cycle(profile, sim)
    assert on_time.state == BridgeState.FOLLOWING, on_time.reason
    on_time.close()
    bridge, worst = run_cycle(profile, sim, late=lambda k: (k % 7 == 0) + (k % 50 == 0) * 2 + (k % 400 == 0) * 4
                              + (k % 3 == 0) * 0.9 + (k % 11 == 0) * 0.5)
    assert bridge.state == BridgeState.FOLLOWING, bridge.reason
    assert worst < 1.25 * worst_on_time + 0.002, (worst, worst_on_time)
    assert all(d.torque_limited_syncs == 0 for d in drives(bridge))
    bridge.close()


def test_the_same_path_much_faster_ends_in_a_following_error_fault_naming_the_drive(cell):
    profile, sim = cell
    bridge, _ = run_cycle(profile, sim, speed=FAST)
    assert bridge.state == BridgeState.FAULT
    assert 'following error' in bridge.reason, bridge.reason
    named = [j for j in JOINTS if j.name in bridge.reason]
    assert len(named) == 1, bridge.reason
    d = bridge.bus.drive(named[0].node_id)
    assert d.torque_limited_syncs > 0 and d.peak_torque_use > 1.0
    bridge.close()


def test_without_a_load_model_the_fast_profile_follows_on_the_lag_alone(cell):
    profile, _ = cell
    bridge, worst = run_cycle(profile, SimSpec(), speed=FAST)
    assert bridge.state == BridgeState.FOLLOWING, bridge.reason
    assert worst < 0.1
    assert all(d.torque_limited_syncs == 0 and d.peak_torque_use == 0.0 for d in drives(bridge))
    bridge.close()


def test_a_bad_load_model_is_refused_naming_the_problem():
    table = load_table(drive_model(doc_mechanism({'mechanism': {
        'xA': 270.0, 'yA': 381.0, 'L1': 176.0, 'L2': 325.0, 'L3': 344.0, 'L4': 417.0, 'L5': 244.0, 'L6': 201.0,
        'alpha': 2.58, 'beta': 1.46, 'assembly': -1}})), n=8)
    od = od_entries(EDS)
    ok = sim_load_doc(table, JOINTS)
    drives_ = [dict(node_id=1, od=od), dict(node_id=2, od=od)]
    assert len(mc.SimBus(drives_, ok)) == 2
    for change, words in [(dict(values=ok['values'][:-1]), r'11 \* n \* n values'),
                          (dict(node_ids=[1, 3]), 'no simulated drive with node id 3'),
                          (dict(node_ids=[1, 1]), 'different node ids'),
                          (dict(curve_rad_s=[1.0, 2.0, 3.0]), 'from 0 rad/s'),
                          (dict(counts_per_rad=[0.0, 1.0]), 'counts_per_rad')]:
        with pytest.raises(ValueError, match=words):
            mc.SimBus(drives_, {**ok, **change})
    with pytest.raises(KeyError, match='curve_nm'):
        mc.SimBus(drives_, {k: v for k, v in ok.items() if k != 'curve_nm'})
