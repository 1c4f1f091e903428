"""Soak: a whole shift of the packing cell's motion chain in accelerated simulated time.

The chain is the one the nodes run, without the clocks: CellSequencer (trajectory_node) ->
setpoint windows with the look-ahead -> check_window / check_continuity and sampling at the
SYNC times (the CAN bridge) -> int32 drive counts (JointCalibration) -> drives with a
first-order lag -> counts back to unwrapped angles. 1000 pick/place cycles (500 double
cycles, 50 crates with a crate swap each) run in about half a minute of wall time.

Then the real thing on the wall clock: packing_cell in simulation at 500 Hz for 10 double cycles
(about 75 s, one full crate), watched from outside; the 10-minute run is
`bench/cell_bench.py --rates 500 --duration 600 --soak` (bench/run --soak).
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fivebar_packing.canbus.logstats import bus_timing, read_log
from fivebar_packing.cli.probe import CellProbe, tree_usage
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


SOAK_CYCLES = 10
# Missed SYNC periods allowed over the soak: 1 %. This shared 2-core VM has shown stalls of the
# whole machine of 10-100 ms while the cell (about one core) and the watching client run; the
# figure is printed, and the 10-minute bench run reports it against the goal of none.
MISSED_BUDGET = 0.01


@pytest.mark.slow
def test_the_cell_for_ten_cycles_counts_every_package_and_stays_flat(tmp_path, monkeypatch):
    env = dict(os.environ, ROS_DOMAIN_ID=str(130 + os.getpid() % 20), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    monkeypatch.setenv('ROS_DOMAIN_ID', env['ROS_DOMAIN_ID'])  # the probe joins the cell's domain
    log, out_file = tmp_path / 'can.log', tmp_path / 'cell.out'
    cell_proc = subprocess.Popen(
        [str(Path(sys.executable).parent / 'packing_cell'), '--plain', '--cycles', str(SOAK_CYCLES), '--log-dir',
         str(tmp_path / 'logs'), '--ros-args', '-p', f'can_log_file:={log}', '-p', f'state_dir:={tmp_path / "s"}'],
        env=env, stdout=out_file.open('w'), stderr=subprocess.STDOUT, start_new_session=True)
    probe = CellProbe(watch_stream=False)
    rss = []
    try:
        probe.wait(lambda r: r.events, 90.0, 'first cycle event')
        w0 = time.time()
        while cell_proc.poll() is None:
            rss.append((time.monotonic(), tree_usage(cell_proc.pid)[1]))
            time.sleep(5.0)
        w1 = time.time()
        time.sleep(0.5)
        events = [e for _, e in probe.rec.events]
        states = [s for _, s in probe.rec.states]
        follow = list(probe.rec.following)
    finally:
        probe.close()
        if cell_proc.poll() is None:
            os.killpg(cell_proc.pid, signal.SIGINT)
            cell_proc.wait(30)
    out = out_file.read_text()
    assert cell_proc.returncode == 0, out[-3000:]
    # counters match the events exactly: every pick and place seen once, the cell's own count the same
    placed = sum(e.startswith('place') for e in events)
    # the probe may join just after the first pick (the cell picks right after its start hold), and
    # the next cycle's pick may come with the last boundary: otherwise picks and places alternate
    seq = events[1:] if events and events[0].startswith('place') else events
    assert placed == 2 * SOAK_CYCLES, events
    assert all(e == 'pick:P' for e in seq[0::2]) and all(e.startswith('place') for e in seq[1::2]), events
    assert f'done after {SOAK_CYCLES} cycles, {2 * SOAK_CYCLES} packages placed' in out, out[-2000:]
    assert states[-1]['packages_placed'] == 2 * SOAK_CYCLES
    # SYNC periods missed within the budget
    bus = bus_timing(read_log(log), 1 / 500, (0x201, 0x202), t0=w0, t1=w1)
    print(f'soak: {bus.syncs} SYNCs over {bus.duration_s:.0f} s, {bus.missed_periods} missed, p99 period error '
          f'{bus.period_error_p99_ms:.3f} ms, max {bus.period_error_max_ms:.2f} ms')
    assert bus.missed_periods <= MISSED_BUDGET * bus.syncs
    # following error: no growth (the peak of the last third against the first third)
    third = len(follow) // 3
    first, last = max(f for _, f in follow[:third]), max(f for _, f in follow[-third:])
    print(f'soak: following error peak {first:.4f} rad in the first third, {last:.4f} rad in the last')
    assert last <= 1.5 * first + 0.005
    # memory flat: under 5 % growth from 30 s on
    start = next(r for t, r in rss if t - rss[0][0] >= 30.0)
    print(f'soak: resident memory {start / 2**20:.0f} MB after 30 s, {rss[-1][1] / 2**20:.0f} MB at the end')
    assert rss[-1][1] <= 1.05 * start
