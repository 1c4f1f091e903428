"""Soak: a whole shift of the packing cell's motion chain in accelerated simulated time.

The chain is the one the nodes run, without the clocks: CellSequencer (trajectory_node) ->
setpoint windows with the look-ahead -> check_window / check_continuity and sampling at the
SYNC times (the CAN bridge) -> int32 drive counts (JointCalibration) -> drives with a
first-order lag -> counts back to unwrapped angles. 1000 pick/place cycles (500 double
cycles, 50 crates with a crate swap each) run in a few seconds of wall time. The wall-clock
soak of the real processes is test_packing_cell's and bench/cell_bench.py --soak's.
"""

from pathlib import Path

import numpy as np
import pytest

from fivebar_packing.core import cell
from fivebar_packing.core.cycle import CellSequencer, CrateConfig, Phase
from fivebar_packing.core.drive import JointCalibration, JointLimits, SetpointWindow, check_continuity
from fivebar_packing.core.motion import ServoLimits
from fivebar_packing.core.paths import shipped_config

RATE = 500
PERIOD = 1.0 / RATE
WINDOW = 50  # SYNC periods per setpoint window (0.1 s, the look-ahead of config/packing_cell.yaml)
LAG_S = 0.004
PICK_PLACE_CYCLES = 1000


def _rss_bytes() -> int:
    return int(Path('/proc/self/statm').read_text().split()[1]) * 4096


@pytest.fixture(scope='module')
def profile():
    doc = cell.paper_state(cell.CellRequest(cycle_s=None), shipped_config('paper_mechanism.yaml'))
    return cell.doc_profile(doc)


@pytest.mark.slow
@pytest.mark.parametrize('cal', [
    (JointCalibration('crank_ab', 1), JointCalibration('crank_fe', 2, direction=-1, zero_offset=123)),
    # 2**20 counts per motor turn through a 50:1 gear: the int32 counters wrap every ~25 crank turns
    (JointCalibration('crank_ab', 1, counts_per_rev=1 << 20, gear_ratio=50.0, zero_offset=(1 << 31) - 5),
     JointCalibration('crank_fe', 2, counts_per_rev=1 << 20, gear_ratio=50.0, direction=-1)),
], ids=['10000_counts', 'wrapping_int32'])
def test_a_thousand_pick_place_cycles_lose_nothing_and_drift_nowhere(profile, cal):
    limits = ServoLimits()
    bus_limits = JointLimits(max_velocity=limits.max_velocity, max_acceleration=limits.max_acceleration)
    crate = CrateConfig(rows=2, layers=5)
    seq = CellSequencer(limits, crate, initial=np.zeros(2))
    seq.offer_profile(profile)
    seq.start(0.0, np.zeros(2), np.zeros(2))
    alpha = 1.0 - np.exp(-PERIOD / LAG_S)
    counts = np.array([c.to_counts(0.0) for c in cal], dtype=float)  # the drives' actual counters
    actual = np.zeros(2)
    target = np.zeros(2)
    t = 0.0
    events: list[str] = []
    crates = 0
    err_per_cycle: list[float] = []
    err_now = 0.0
    pick_pos: list[np.ndarray] = []
    rss_warm = None
    names = tuple(c.name for c in cal)
    while seq.packages < PICK_PLACE_CYCLES:
        ts = t + PERIOD * np.arange(WINDOW + 1)
        pos, vel, acc = seq.setpoints(ts)
        window = SetpointWindow(ts, pos, vel, acc)
        # the bridge takes a window only if it joins up with the last target
        check_continuity(window, ts[1], target, bus_limits, PERIOD, names)
        for k in range(1, WINDOW + 1):
            target = pos[k]
            c = np.array([cal[j].to_counts(float(target[j])) for j in range(2)], dtype=float)
            # the drive follows its int32 counter the short way round, as a real one does
            step = (c - counts + 2**31) % 2**32 - 2**31
            counts = (counts + alpha * step + 2**31) % 2**32 - 2**31
            actual = np.array([cal[j].to_rad(round(counts[j]), near=float(actual[j])) for j in range(2)])
            err_now = max(err_now, float(np.abs(target - actual).max()))
        t = float(ts[-1])
        new = seq.advance(t)
        for ev in new:
            if ev == 'pick:P':
                pick_pos.append(pos[-1].copy())
            if ev == 'place:N':
                err_per_cycle.append(err_now)
                err_now = 0.0
        events += new
        if seq.phase == Phase.PAUSED:
            crates += 1
            assert seq.resume(t)  # the next crate is in place
        if rss_warm is None and seq.packages >= 100:
            rss_warm = _rss_bytes()
    # counters match the events exactly: none lost, none doubled
    places = [e for e in events if e.startswith('place')]
    assert len(places) == seq.packages == PICK_PLACE_CYCLES
    assert events[:4] == ['pick:P', 'place:M', 'pick:P', 'place:N']
    assert all(events[i:i + 4] == events[:4] for i in range(0, len(events) - 3, 4))
    n_double = events.count('place:N')
    assert seq.cycles in (n_double - 1, n_double)  # the last boundary at P may lie past the end
    assert crates in (seq.packages // crate.capacity - 1, seq.packages // crate.capacity)
    # following error: the same in the last cycles as in the first (no growth with the turns)
    first, last = max(err_per_cycle[1:11]), max(err_per_cycle[-10:])
    assert last <= first * 1.01 + 1e-6, (first, last)
    assert first < limits.max_velocity * LAG_S * 1.5
    # every pick happens at the same crank pose, whole turns apart: no drift in the angles
    picks = np.array(pick_pos)
    turns = (picks - picks[0]) / (2 * np.pi)
    assert np.abs(turns - np.round(turns)).max() * 2 * np.pi < 1e-6
    # memory flat: under 5 % growth from the 100th package to the 1000th
    assert _rss_bytes() <= rss_warm * 1.05, (rss_warm, _rss_bytes())
