"""cycle_s: auto - toppra retiming keeps the path, meets the limits, keeps the dwells."""

from pathlib import Path

import numpy as np
import pytest

from fivebar_packing.cell.state import CellRequest, doc_profile, paper_state
from fivebar_packing.motion.timescale import packages_per_minute, time_optimal
from fivebar_packing.motion.trajectory import ServoLimits, check_profile

CONFIG = Path(__file__).resolve().parents[2] / 'config'


@pytest.fixture(scope='module')
def profile():
    return doc_profile(paper_state(CellRequest(), CONFIG / 'paper_mechanism.yaml'))


@pytest.mark.parametrize('limits', [ServoLimits(), ServoLimits(max_velocity=3.0, max_acceleration=15.0)])
def test_retimed_profile_keeps_path_dwells_and_limits(profile, limits):
    fast = time_optimal(profile, limits)
    check_profile(fast, limits)
    assert [e.name for e in fast.events] == [e.name for e in profile.events]
    assert [e.dwell_s for e in fast.events] == pytest.approx([e.dwell_s for e in profile.events])
    # Every retimed configuration lies on the original joint-space path.
    dense = profile.sample(np.linspace(0, profile.cycle_s, 40001))[0]
    d = np.linalg.norm(fast.pos[:, :, None] - dense[:, None, :], axis=0).min(axis=1)
    assert d.max() < 2e-3
    np.testing.assert_allclose(fast.winding, profile.winding, atol=1e-9)


def test_faster_limits_give_a_shorter_cycle(profile):
    slow = time_optimal(profile, ServoLimits(max_velocity=2.0, max_acceleration=10.0))
    fast = time_optimal(profile, ServoLimits(max_velocity=6.0, max_acceleration=40.0))
    assert fast.cycle_s < slow.cycle_s
    assert packages_per_minute(fast) == pytest.approx(120.0 / fast.cycle_s)
    assert packages_per_minute(fast) > 10.0  # the paper's 6 s per pick-and-place


def test_jerk_does_not_depend_on_the_sampling(profile):
    """The acceleration is continuous (the time law is smoothed, not stepped): sampled four times
    finer, the finite-difference jerk still keeps the limit (a step would read four times higher)."""
    limits = ServoLimits()
    coarse = time_optimal(profile, limits)
    fine = time_optimal(profile, limits, samples=4 * 1440)
    check_profile(coarse, limits)
    check_profile(fine, limits)
    assert fine.cycle_s == pytest.approx(coarse.cycle_s)
    jerk = np.abs(np.diff(fine.acc, axis=1) / np.diff(fine.t)).max()
    assert 0.3 * limits.max_jerk < jerk <= limits.max_jerk


def _weak_servo(mech, peak_nm):
    from dataclasses import replace

    from fivebar_packing.motion.servo import drive_model
    d = drive_model(mech, CONFIG / 'servo.yaml')
    return replace(d, servo=replace(d.servo, peak_torque=((0.0, peak_nm), (6000.0, peak_nm))))


def test_a_weaker_servo_gives_a_slower_cycle_within_its_curve(profile):
    import yaml

    from fivebar_packing.linkage.kinematics import mechanism_from_dict
    from fivebar_packing.motion.timescale import time_optimal_bound
    mech = mechanism_from_dict(yaml.safe_load((CONFIG / 'paper_mechanism.yaml').read_text())['mechanism'])
    limits = ServoLimits(max_velocity=12.0, max_acceleration=200.0, max_jerk=20000.0)
    strong, weak = _weak_servo(mech, 4.46), _weak_servo(mech, 1.6)
    fast = time_optimal(profile, limits, drive=strong)
    slow = time_optimal(profile, limits, drive=weak)
    check_profile(slow, limits)
    assert slow.cycle_s > 1.05 * fast.cycle_s
    for drive, prof in ((strong, fast), (weak, slow)):
        report = drive.torque_check(prof.t, prof.pos, prof.vel, prof.acc)
        assert report['within'], report
        # No timing is shorter than toppra's bound without the jerk limit.
        assert prof.cycle_s >= time_optimal_bound(profile, limits, drive) - 1e-6
    # The weak servo is the binding limit: it runs close to its usable torque.
    assert max(weak.torque_check(slow.t, slow.pos, slow.vel, slow.acc)['peak_use']) > 0.9


def test_auto_cycle_of_the_default_cell_under_the_default_servo():
    doc = paper_state(CellRequest(cycle_s=None), CONFIG / 'paper_mechanism.yaml')
    assert doc['packages_per_minute'] >= 22.0  # 6 rad/s, 40 rad/s^2, 5000 rad/s^3 (today's caps)
    drive = doc['metrics']['drive']
    assert drive['within'] and 'SGM7J' in drive['servo']
    assert max(drive['rms_use']) < 1.0 and max(drive['peak_use']) < 1.0


@pytest.mark.parametrize('limits', [ServoLimits(6.0, 40.0, 500.0), ServoLimits(6.0, 400.0, 2000.0)])
def test_a_tight_jerk_limit_gives_a_slower_valid_cycle(profile, limits):
    """A jerk limit far under what the path's curves take at full speed: the retiming slows down
    on them (or, failing that, plans the stretch inside the limits) instead of giving up."""
    tight = time_optimal(profile, limits)
    check_profile(tight, limits)
    assert tight.cycle_s > time_optimal(profile, ServoLimits(limits.max_velocity, limits.max_acceleration)).cycle_s


def test_the_retiming_is_within_5_percent_of_the_jerk_free_bound(profile):
    """Issue 19, done-means 2: the cell's profile under today's caps and the default servo against
    toppra's bound on a fine grid with the same velocity, acceleration and torque limits, no jerk
    limit and no safety factor; and the smoothing leaves the path by little."""
    import yaml

    from fivebar_packing.linkage.kinematics import mechanism_from_dict
    from fivebar_packing.motion.servo import drive_model
    from fivebar_packing.motion.timescale import time_optimal_bound
    mech = mechanism_from_dict(yaml.safe_load((CONFIG / 'paper_mechanism.yaml').read_text())['mechanism'])
    drive = drive_model(mech, CONFIG / 'servo.yaml')
    limits = ServoLimits()
    fast = time_optimal(profile, limits, drive=drive)
    check_profile(fast, limits)
    bound = time_optimal_bound(profile, limits, drive)
    assert bound <= fast.cycle_s <= 1.05 * bound, (fast.cycle_s, bound)
    assert drive.torque_check(fast.t, fast.pos, fast.vel, fast.acc)['within']


def _cool_servo(mech, continuous_nm):
    from dataclasses import replace

    from fivebar_packing.motion.servo import drive_model
    d = drive_model(mech, CONFIG / 'servo.yaml')
    return replace(d, servo=replace(d.servo, continuous_torque=((0.0, continuous_nm), (6000.0, continuous_nm))))


@pytest.mark.slow
def test_where_the_rms_torque_passes_the_continuous_rating_the_cycle_slows_until_it_holds(profile):
    """The heat limit: an RMS over the cycle, which toppra's pointwise torque constraint cannot
    take. A servo with two thirds of the default's continuous rating (the same peak curve) gets
    the fastest cycle whose RMS torque is within it, a few percent from it."""
    import yaml

    from fivebar_packing.linkage.kinematics import mechanism_from_dict
    from fivebar_packing.motion.timescale import time_optimal_thermal
    from fivebar_packing.motion.trajectory import LimitError
    mech = mechanism_from_dict(yaml.safe_load((CONFIG / 'paper_mechanism.yaml').read_text())['mechanism'])
    limits = ServoLimits(max_velocity=12.0, max_acceleration=200.0, max_jerk=20000.0)
    cool = _cool_servo(mech, 1.27 * 0.6)
    fast = time_optimal(profile, limits, drive=cool)
    hot = cool.torque_check(fast.t, fast.pos, fast.vel, fast.acc)
    assert max(hot['rms_use']) > 1.05 and not hot['within']
    held, how = time_optimal_thermal(profile, limits, cool)
    check_profile(held, limits)
    report = cool.torque_check(held.t, held.pos, held.vel, held.acc)
    assert report['within'], report
    assert 0.9 < max(report['rms_use']) <= 1.0  # the fastest that holds, not just any slower one
    assert held.cycle_s > fast.cycle_s and how['knob'] in ('torque', 'clock') and 0 < how['scale'] < 1.0
    # where the rating holds at once nothing changes
    same, none = time_optimal_thermal(profile, limits, _cool_servo(mech, 1.27))
    assert none == {}
    np.testing.assert_array_equal(same.pos, time_optimal(profile, limits, drive=_cool_servo(mech, 1.27)).pos)
    # a rating that gravity alone passes is refused, naming the servo and the rating
    with pytest.raises(LimitError, match=r'RMS torque passes the continuous rating of .*SGM7J.* at every speed tried'):
        time_optimal_thermal(profile, limits, _cool_servo(mech, 0.05))
