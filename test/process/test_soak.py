"""Soak: a whole shift of the packing cell's motion chain in accelerated simulated time.

A model of the chain, without the clocks: the product's CellSequencer (trajectory_node) ->
setpoint windows with the look-ahead, checked by the Python reference of the core's continuity
check (test/support/continuity.py) -> int32 drive counts (the product's JointCalibration) ->
a numpy model of the drives with a first-order lag -> counts back to unwrapped angles. It shows
the sequencer's counters and the calibration's wrap-around over 1000 pick/place cycles (500
double cycles, 50 crates with a crate swap each); the native core and simulated drives are not
in it (they are in the stepped tests, frame by frame, and in the wall-clock run below).

Then the real thing on the wall clock: packing_cell in simulation at 500 Hz for 10 double cycles
(about 75 s, one full crate), watched from outside: what it does (every package counted once, the
events in order, the crate swapped, memory flat), not how punctual the host is. The SYNC timing and
missed periods are bench's: the 10-minute run is `bench/cell_bench.py --rates 500 --duration 600 --soak`
(bench/run --soak).
"""

import os
import subprocess
import sys
import time
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest

from fivebar_packing.cell import state as cell
from fivebar_packing.cell.sequencer import CellSequencer, CrateConfig, Phase
from fivebar_packing.cli.probe import CellProbe, tree_usage
from fivebar_packing.config import shipped_config
from fivebar_packing.drives.setpoints import JointCalibration, JointLimits, SetpointWindow
from fivebar_packing.motion.trajectory import ServoLimits

from ..support.continuity import check_continuity
from ..support.domains import process_domain
from ..support.rclpy_harness import stop_process

RATE = 500
PERIOD = 1.0 / RATE
WINDOW = 50  # SYNC periods per setpoint window (0.1 s, the look-ahead of config/packing_cell.yaml)
LAG_S = 0.004
PICK_PLACE_CYCLES = 1000


SPAN = 2**32


def _wrap(c):
    """int32 wrap-around, as the drive's counter (floats or ints, elementwise)."""
    return (c + 2**31) % SPAN - 2**31


class _Drives:
    """Both drives over one window at a time, in numpy: the int32 targets of JointCalibration.to_counts,
    a counter that follows them the short way round with a first-order lag, read back as unwrapped
    angles as JointCalibration.to_rad does. The per-period recursion is one matrix product a window;
    each window's last target and reading are checked against JointCalibration itself."""

    def __init__(self, cal, alpha: float, n: int):
        self.cal = cal
        self.cpr = np.array([c.counts_per_rad for c in cal])
        self.zero = np.array([c.zero_offset for c in cal], dtype=float)
        self.counts = np.array([c.to_counts(0.0) for c in cal], dtype=float)  # the drives' actual counters
        # u[k] = (1 - alpha)^(k+1) u0 + sum_j<=k alpha (1 - alpha)^(k-j) c[j]
        k = np.arange(n)
        self.decay = (1.0 - alpha) ** (k + 1)
        self.gain = np.tril(alpha * (1.0 - alpha) ** np.maximum(k[:, None] - k[None, :], 0))

    def follow(self, targets: np.ndarray) -> np.ndarray:
        """targets (n, 2) rad, one a period: the drives' readings (n, 2) rad after each period."""
        c = _wrap(np.round(self.zero + targets * self.cpr))  # the int32 targets sent (0x607A)
        # the short way round: unwrapped against the counter, then from one target to the next
        c_unw = self.counts + np.cumsum(_wrap(np.diff(np.vstack([self.counts, c]), axis=0)), axis=0)
        u = self.decay[:, None] * self.counts + self.gain @ c_unw
        self.counts = _wrap(u[-1])
        raw = _wrap(np.round(u)) - self.zero  # the counters as read, less the zero offset
        expected = targets * self.cpr
        angles = (raw + SPAN * np.round((expected - raw) / SPAN)) / self.cpr
        for j, cal in enumerate(self.cal):
            assert int(c[-1, j]) == cal.to_counts(float(targets[-1, j]))
            assert angles[-1, j] == pytest.approx(cal.to_rad(round(self.counts[j]), near=float(targets[-1, j])),
                                                  abs=1e-9)
        return angles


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
    drives = _Drives(cal, alpha, WINDOW)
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
        # one SYNC a period: the drives take pos[1:], one target each
        actual = drives.follow(pos[1:])
        target = pos[-1]
        err_now = max(err_now, float(np.abs(pos[1:] - actual).max()))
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
    # no drift in the angles: each of the double cycle's two picks at P happens at the same crank
    # pose every time, whole turns apart. The pose is sampled at the end of the window the pick
    # falls in, somewhere in the dwell at P: the dwell's own stillness (the profile's) is allowed.
    picks = np.array(pick_pos)
    for k, ev in enumerate(e for e in profile.events if e.name == 'pick:P'):
        dwell, _, _ = profile.sample(np.linspace(ev.t, ev.t + ev.dwell_s, 200))
        still = float(np.ptp(dwell, axis=1).max())
        dev = (picks[k::2] - picks[k] + np.pi) % (2 * np.pi) - np.pi
        assert np.abs(dev).max() <= still + 1e-9, (k, np.abs(dev).max(), still)
    # memory flat: under 5 % growth from the 100th package to the 1000th
    assert _rss_bytes() <= rss_warm * 1.05, (rss_warm, _rss_bytes())


SOAK_CYCLES = 10


@pytest.mark.slow
def test_the_cell_for_ten_cycles_counts_every_package_and_stays_flat(tmp_path, monkeypatch):
    env = dict(os.environ, ROS_DOMAIN_ID=process_domain(130), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    monkeypatch.setenv('ROS_DOMAIN_ID', env['ROS_DOMAIN_ID'])  # the probe joins the cell's domain
    log, out_file = tmp_path / 'can.log', tmp_path / 'cell.out'
    probe = CellProbe(watch_stream=False)  # listening before the cell starts
    rss = []
    try:
        with out_file.open('w') as f:
            cell_proc = subprocess.Popen(
                [str(Path(sys.executable).parent / 'packing_cell'), '--plain', '--cycles', str(SOAK_CYCLES),
                 '--log-dir', str(tmp_path / 'logs'), '--ros-args', '-p', f'can_log_file:={log}', '-p',
                 f'state_dir:={tmp_path / "s"}'],
                env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            probe.wait(lambda r: r.events, 120.0, 'first cycle event')
            end = time.monotonic() + 600.0  # a hang, not a slow host, fails this
            while cell_proc.poll() is None and time.monotonic() < end:
                rss.append((time.monotonic(), tree_usage(cell_proc.pid)[1]))
                time.sleep(5.0)
            assert cell_proc.poll() is not None, 'packing_cell did not end'
            time.sleep(0.5)  # what was still on its way
            events = [e for _, e in probe.rec.events]
            states = [s for _, s in probe.rec.states]
            follow = list(probe.rec.following)
        finally:
            stop_process(cell_proc, timeout=30.0)
    finally:
        probe.close()
    out = out_file.read_text()
    assert cell_proc.returncode == 0, out[-3000:]
    last = out.strip().splitlines()[-1]
    assert last.startswith(f'packing_cell: done after {SOAK_CYCLES} cycles, {2 * SOAK_CYCLES} packages placed'), \
        out[-2000:]
    # counters exact: every place seen once, the node's own count the same, never past it
    placed = sum(e.startswith('place') for e in events)
    assert placed == 2 * SOAK_CYCLES, events
    # trajectory_node's count as packing_cell read it, holding after the stop (the probe's last
    # cycle_state may be older: the node goes right after)
    assert f"(trajectory_node's cycle_state: {SOAK_CYCLES} cycles, {2 * SOAK_CYCLES} packages)" in last, last
    assert max(s['packages_placed'] for s in states) <= 2 * SOAK_CYCLES
    # in order: every place right after a pick; P -> M -> P -> N throughout when no stream-stall
    # stop interrupted the cycle (a restart goes back to P). The probe may join just after the
    # first pick (the cell picks right after its start hold).
    seq = ['pick:P', *events] if events[:1] == ['place:M'] else events
    assert all(i > 0 and seq[i - 1] == 'pick:P' for i, e in enumerate(seq) if e.startswith('place')), events
    if ' 0 stream-stall recoveries' in last:
        assert seq[:4 * SOAK_CYCLES] == ['pick:P', 'place:M', 'pick:P', 'place:N'] * SOAK_CYCLES, events
    # one crate (2 x 2 x 5) filled package by package, none swapped: the 20th place fills it
    fills = [s['crate_fill'] for s in states]
    assert max(fills) <= 20 and all(b >= a for a, b in pairwise(fills)), fills
    assert all(s['packages_placed'] == s['crate_fill'] for s in states), states[-1]
    # the drives report their following error all along (its size under a busy host is bench's)
    assert len(follow) >= 10
    # memory flat: under 5 % growth from 30 s on
    start = next(r for t, r in rss if t - rss[0][0] >= 30.0)
    print(f'soak: resident memory {start / 2**20:.0f} MB after 30 s, {rss[-1][1] / 2**20:.0f} MB at the end')
    assert rss[-1][1] <= 1.05 * start
