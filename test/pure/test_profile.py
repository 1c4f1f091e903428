"""Crank profiles: the spline, its exact smoothness integrals, stop points, timing and relaxation."""

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from fivebar_packing.linkage.kinematics import Mechanism
from fivebar_packing.linkage.path import default_points_file, load_points
from fivebar_packing.motion import splines, timing
from fivebar_packing.motion.fit import fit_profile, mechanism_angles
from fivebar_packing.synthesis import paper
from fivebar_packing.synthesis.requirements import verify

PATH = load_points(default_points_file())


def _paper_mechanism():
    g, r = paper.TABLE5['gra_c'], paper.TABLE8['gra_c']
    mech = Mechanism(xA=g['xA'], yA=g['yA'], L1=g['L1'], L2=g['L2'], L3=r['L3'], L4=r['L4'], L5=r['L5'],
                     L6=r['L6'], alpha=r['alpha'], beta=r['beta'], assembly=-1)
    th1, th5 = mechanism_angles(PATH, mech, -1, -1)
    return mech, th1, th5


def _knots_and_y(settings):
    _, th1, th5 = _paper_mechanism()
    knots = splines.make_knots(PATH, settings)
    y = np.stack([th1[knots.point_of_knot], th5[knots.point_of_knot]])
    winds = (splines.winding(th1), splines.winding(th5))
    return knots, y, winds


def test_periodic_spline_equals_scipy():
    s = splines.ProfileSettings()
    knots, y, winds = _knots_and_y(s)
    h = splines.initial_durations(y, winds, s.cycle_s)
    tl = splines.make_timeline(h, knots)
    t = np.linspace(0, tl.cycle_s, 997, endpoint=False)
    th, om, al = splines.fit_splines(knots, tl, y, np.array(winds)).evaluate(t)
    for c in range(2):
        tk = tl.knot_t
        vals = np.append(y[c], y[c, 0] + winds[c]) - winds[c] * tk / tl.cycle_s
        vals[-1] = vals[0]
        ref = CubicSpline(tk, vals, bc_type='periodic')
        np.testing.assert_allclose(th[c], ref(t) + winds[c] * t / tl.cycle_s, atol=1e-9)
        np.testing.assert_allclose(om[c], ref(t, 1) + winds[c] / tl.cycle_s, atol=1e-7)
        np.testing.assert_allclose(al[c], ref(t, 2), atol=1e-5)


def test_exact_integrals_match_dense_samples():
    s = splines.ProfileSettings()
    knots, y, winds = _knots_and_y(s)
    h = splines.initial_durations(y, winds, s.cycle_s)
    tl = splines.make_timeline(h, knots)
    layout = splines.spline_layout(knots)
    delta = splines.knot_steps(y, np.array(winds))
    samples = splines.sample_profile(knots, tl, y, winds, 200000)
    vs, as_ = splines.reference_scales(tl.cycle_s)
    expected = (samples.omega.var(axis=1) / vs**2 + samples.alpha.var(axis=1) / as_**2).sum()
    cost = timing.timing_costs(knots, layout, h[None], delta, np.array(winds), tl.cycle_s)[0]
    # The reversal penalty is the only other term; it is non-negative.
    assert cost >= expected * (1 - 1e-3)
    d, mask = splines.direction_masks(delta)
    assert mask.any() and d.shape == delta.shape


def test_key_points_exact_and_rmse_within_budget():
    mech, th1, th5 = _paper_mechanism()
    cp = fit_profile(PATH, mech, th1, th5, splines.ProfileSettings(rmse_target_mm=0.5))
    m = verify(PATH, mech, cp)
    # Table 8's link lengths are rounded to 0.1 um, so the key points are exact to a few um.
    assert m['key_max_error_mm'] < 0.01
    assert m['rmse_mm'] <= 0.5 + 1e-9
    assert m['assembles']
    assert cp.samples.t.size >= 720


@pytest.mark.parametrize('stops', [False, True], ids=['periodic', 'stops'])
@pytest.mark.parametrize('acc_cap', [None, 3.0], ids=['no_cap', 'cap'])
def test_timing_gradient_is_that_of_the_cost(stops, acc_cap):
    s = splines.ProfileSettings(stop_points=stops, dwell_p_s=0.3 if stops else 0.0)
    knots, y, winds = _knots_and_y(s)
    layout = splines.spline_layout(knots)
    w = np.array(winds)
    delta = splines.knot_steps(y, w)
    motion = s.cycle_s - s.total_dwell_s
    # Uneven step times, so that the reversal penalty is active somewhere.
    h = splines.initial_durations(y, winds, motion) * np.exp(np.random.default_rng(0).normal(0.0, 0.3, delta.shape[1]))
    h *= motion / h.sum()
    cost, grad = timing.timing_cost_grad(layout, h, delta, w, s.cycle_s, acc_cap)
    batch = timing.timing_costs(knots, layout, h[None], delta, w, s.cycle_s, acc_cap)
    assert cost == pytest.approx(batch[0], rel=1e-12)
    step = np.diag(h * 1e-7)
    up = timing.timing_costs(knots, layout, h + step, delta, w, s.cycle_s, acc_cap)
    down = timing.timing_costs(knots, layout, h - step, delta, w, s.cycle_s, acc_cap)
    central = (up - down) / (2e-7 * h)
    np.testing.assert_allclose(grad, central, rtol=0, atol=1e-6 * np.abs(central).max())


def test_timing_optimisation_lowers_the_smoothness_cost():
    s = splines.ProfileSettings()
    knots, y, winds = _knots_and_y(s)
    layout = splines.spline_layout(knots)
    delta = splines.knot_steps(y, np.array(winds))
    h0 = splines.initial_durations(y, winds, s.cycle_s)
    h1 = timing.optimise_durations(knots, y, winds, s.cycle_s, h0)
    assert h1.sum() == pytest.approx(s.cycle_s)
    c0, c1 = timing.timing_costs(knots, layout, np.stack([h0, h1]), delta, np.array(winds), s.cycle_s)
    assert c1 < 0.75 * c0


def test_stop_points_halt_both_cranks_for_the_dwell():
    mech, th1, th5 = _paper_mechanism()
    s = splines.ProfileSettings(dwell_p_s=0.3, dwell_m_s=0.2, dwell_n_s=0.25, samples=2400)
    cp = fit_profile(PATH, mech, th1, th5, s)
    tl = cp.timeline
    assert tl.cycle_s == pytest.approx(12.0)
    kop = cp.knots.knot_of_point
    for point, dwell in ((0, 0.3), (PATH.boundary, 0.3), (PATH.place_m, 0.2), (PATH.place_n, 0.25)):
        k = kop[point]
        assert tl.depart_t[k] - tl.knot_t[k] == pytest.approx(dwell)
        inside = (cp.samples.t > tl.knot_t[k] + 1e-9) & (cp.samples.t < tl.depart_t[k] - 1e-9)
        assert inside.sum() > 10
        np.testing.assert_allclose(cp.samples.omega[:, inside], 0.0, atol=1e-12)
        np.testing.assert_allclose(cp.samples.theta[:, inside], cp.y[:, [k]] * np.ones((1, inside.sum())), atol=1e-12)
    # Arriving at and leaving a stop, the velocity is zero (clamped ends): no jump.
    near = np.abs(cp.samples.omega[:, 1:] - cp.samples.omega[:, :-1]).max()
    assert near < 0.2


def test_settings_reject_bad_values():
    with pytest.raises(ValueError, match='cycle time'):
        splines.ProfileSettings(cycle_s=0)
    with pytest.raises(ValueError, match='dwell'):
        splines.ProfileSettings(dwell_m_s=-1)
    with pytest.raises(ValueError, match='too little'):
        splines.ProfileSettings(cycle_s=1.0, dwell_p_s=0.5)
    with pytest.raises(ValueError, match='720'):
        splines.ProfileSettings(samples=100)


def _dense_blocks(layout):
    """The moment equations as one block, the whole dense system: block_matrix, block_rhs and
    block_solve then do what moment_matrix, moment_rhs and solve_moments_full do."""
    U, L, R = layout.n_moments, layout.left, layout.right
    at = np.arange(U)
    return splines.MomentBlocks(n_blocks=1, size=U, at=at, left=L, right=R, diag_left=L * U + L, diag_right=R * U + R,
                                upper=L * U + R, lower=R * U + L, padding=np.array([], dtype=int))


@pytest.mark.parametrize('stops', [False, True], ids=['periodic', 'stops'])
def test_stacked_stretch_blocks_solve_as_the_dense_system_to_the_bit(stops):
    s = splines.ProfileSettings(stop_points=stops, dwell_p_s=0.3 if stops else 0.0)
    knots, y, winds = _knots_and_y(s)
    layout = splines.spline_layout(knots)
    mb = splines.moment_blocks(layout)
    assert mb.n_blocks == (knots.stop_knots.size if stops else 1)
    delta = splines.knot_steps(y, np.array(winds))
    rng = np.random.default_rng(3)
    h = splines.initial_durations(y, winds, 11.0) * np.exp(rng.normal(0.0, 0.4, (20, delta.shape[1])))
    dense = splines.solve_moments_full(layout, h, delta)
    blocks = splines.block_solve(mb, splines.block_matrix(mb, h), splines.block_rhs(mb, h, delta))
    assert np.array_equal(blocks[:, :, mb.at], dense)
    assert not blocks[:, :, np.setdiff1d(np.arange(mb.n_blocks * mb.size), mb.at)].any()  # the padding
    # The adjoint solve: any right-hand side.
    g = rng.normal(size=(1, 2, layout.n_moments))
    gb = np.zeros((1, 2, mb.n_blocks * mb.size))
    gb[:, :, mb.at] = g
    A = splines.moment_matrix(layout, h[:1])
    lam = splines.block_solve(mb, splines.block_matrix(mb, h[:1]), gb)[:, :, mb.at]
    assert np.array_equal(lam[0], np.linalg.solve(A[0], g[0].T).T)


def test_paper_cell_profile_is_that_of_the_dense_row_by_row_fit(monkeypatch):
    """The fit with the stretch blocks and the predicted branch runs gives, to the bit, the
    profile that the dense moment system and the row-by-row continuation give."""
    from fivebar_packing.motion import chords

    from .test_chords import _loop

    mech, th1, th5 = _paper_mechanism()
    s = splines.ProfileSettings(stop_points=True)
    fast = fit_profile(PATH, mech, th1, th5, s)
    monkeypatch.setattr(timing, 'moment_blocks', _dense_blocks)
    monkeypatch.setattr(chords, '_continue_branches', _loop)
    ref = fit_profile(PATH, mech, th1, th5, s)
    assert fast.knots.stop_knots.size == 4
    for a, b in ((fast.timeline.h, ref.timeline.h), (fast.y, ref.y), (fast.point_t, ref.point_t),
                 (fast.samples.theta, ref.samples.theta), (fast.samples.omega, ref.samples.omega),
                 (fast.samples.alpha, ref.samples.alpha)):
        assert np.array_equal(a, b)
    assert verify(PATH, mech, fast) == verify(PATH, mech, ref)
