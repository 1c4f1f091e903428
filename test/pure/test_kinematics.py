"""Kinematic identities, the paper's derived link lengths, and the reversal count."""

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from fivebar_packing.linkage.kinematics import (
    Mechanism,
    count_reversals,
    dyad_branches,
    dyad_inverse,
    forward,
    max_step,
    unwrap,
)
from fivebar_packing.linkage.path import default_points_file, load_points
from fivebar_packing.synthesis import paper
from fivebar_packing.synthesis.problems import Stage1Choice, evaluate_stage1, evaluate_stage2

PATH = load_points(default_points_file())


@pytest.mark.parametrize('row', paper.NSGA2_ROWS)
def test_stage1_link_lengths_match_table5(row):
    r = paper.TABLE5[row]
    ev = evaluate_stage1(PATH, np.array([[r['xA'], r['yA']]]))
    assert ev.L1[0] == pytest.approx(r['L1'], abs=0.05)
    assert ev.L2[0] == pytest.approx(r['L2'], abs=0.05)


@pytest.mark.parametrize('row', paper.NSGA2_ROWS)
def test_stage2_link_lengths_match_table8(row):
    g = paper.TABLE5['gra_c']
    s1 = Stage1Choice.from_eval(evaluate_stage1(PATH, np.array([[g['xA'], g['yA']]])), 0)
    r = paper.TABLE8[row]
    ev = evaluate_stage2(PATH, s1, np.array([[r['L3'], r['L6'], r['alpha'], r['beta']]]))
    assert ev.L4[0] == pytest.approx(r['L4'], abs=0.05)
    assert ev.L5[0] == pytest.approx(r['L5'], abs=0.05)


def test_crank_ab_turns_fully_round_through_the_branch_flips():
    g = paper.TABLE5['gra_c']
    ev = evaluate_stage1(PATH, np.array([[g['xA'], g['yA']]]))
    th = ev.theta1[0]
    # Two full turns over the double cycle: one per pick-and-place.
    assert th[-1] - th[0] == pytest.approx(4 * np.pi, abs=1e-9)
    assert th[35] - th[0] == pytest.approx(2 * np.pi, abs=1e-9)
    assert max_step(ev.theta1)[0] < 0.6  # no jump where the sign of angle BAC flips


def _mechanism_from(x1, x2):
    ev1 = evaluate_stage1(PATH, np.array([x1]))
    s1 = Stage1Choice.from_eval(ev1, 0)
    ev2 = evaluate_stage2(PATH, s1, np.array([x2]))
    mech = Mechanism(xA=s1.xA, yA=s1.yA, L1=s1.L1, L2=s1.L2, L3=x2[0], L4=float(ev2.L4[0]), L5=float(ev2.L5[0]),
                     L6=x2[1], alpha=x2[2], beta=x2[3], assembly=int(ev2.assembly[0]))
    return mech, s1.theta1, ev2.theta5[0], ev2


def test_forward_of_inverse_returns_the_points_paper_mechanism():
    g, r = paper.TABLE5['gra_c'], paper.TABLE8['gra_c']
    mech, th1, th5, _ = _mechanism_from([g['xA'], g['yA']], [r['L3'], r['L6'], r['alpha'], r['beta']])
    pose = forward(mech, th1, th5)
    assert pose.assembles.all()
    np.testing.assert_allclose(pose.C, PATH.xy, atol=1e-8)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(xA=st.floats(240, 320), yA=st.floats(360, 420), L3=st.floats(250, 450), L6=st.floats(150, 450),
       alpha=st.floats(2.0, 3.0), beta=st.floats(1.0, 2.0))
def test_forward_of_inverse_returns_the_points(xA, yA, L3, L6, alpha, beta):
    mech, th1, th5, ev2 = _mechanism_from([xA, yA], [L3, L6, alpha, beta])
    assume(ev2.G[0, 1:4].max() <= 0)  # B-D-E keeps one assembly mode
    pose = forward(mech, th1, th5)
    np.testing.assert_allclose(pose.C, PATH.xy, atol=1e-6)


def test_vectorised_evaluation_equals_one_at_a_time():
    rng = np.random.default_rng(7)
    X1 = rng.uniform(0, 1000, (40, 2))
    batch = evaluate_stage1(PATH, X1)
    for i in range(X1.shape[0]):
        one = evaluate_stage1(PATH, X1[i:i + 1])
        np.testing.assert_array_equal(one.F[0], batch.F[i])
        np.testing.assert_array_equal(one.G[0], batch.G[i])
    g = paper.TABLE5['gra_c']
    s1 = Stage1Choice.from_eval(evaluate_stage1(PATH, np.array([[g['xA'], g['yA']]])), 0)
    X2 = np.column_stack([rng.uniform(0, 1000, 40), rng.uniform(0, 1000, 40), rng.uniform(0, np.pi, (40, 2))])
    batch2 = evaluate_stage2(PATH, s1, X2)
    for i in range(X2.shape[0]):
        one = evaluate_stage2(PATH, s1, X2[i:i + 1])
        np.testing.assert_allclose(one.F[0], batch2.F[i], rtol=0, atol=0)
        np.testing.assert_allclose(one.G[0], batch2.G[i], rtol=0, atol=0)


def test_scalar_reference_of_stage1_objectives():
    """Eqs. 1-5 written out point by point for one pivot, against the vectorised code."""
    g = paper.TABLE5['gra_c']
    A = np.array([g['xA'], g['yA']])
    d = [float(np.hypot(*(p - A))) for p in PATH.xy]
    L1, L2 = (max(d) - min(d)) / 2, (max(d) + min(d)) / 2
    ev = evaluate_stage1(PATH, A[None])
    assert ev.F[0, 1] == pytest.approx(L1 + L2, rel=1e-12)
    theta = ev.theta1[0]
    B = A + L1 * np.column_stack([np.cos(theta), np.sin(theta)])
    np.testing.assert_allclose(np.hypot(*(PATH.xy - B).T), L2, rtol=1e-9)


@pytest.mark.parametrize('theta, cyclic, expected', [
    ([0, 1, 2, 3], True, 0),
    ([0, 1, 0, 1], False, 2),
    ([0, 1, 0, 1], True, 2),
    ([0, 1, 1, 2], True, 0),  # a zero step is a dwell, not a reversal
    ([0, 1, 1, 0], False, 1),
    ([0, 1, 1, 0], True, 2),  # and the motion back to the start reverses again
    ([0, 0, 0, 0], True, 0),
    ([0, 2, 1, 3, 2, 4], True, 4),
])
def test_reversal_count(theta, cyclic, expected):
    assert count_reversals(np.array([theta], dtype=float), cyclic=cyclic)[0] == expected


def test_reversal_count_of_the_paper_gra_c_crank():
    g = paper.TABLE5['gra_c']
    ev = evaluate_stage1(PATH, np.array([[g['xA'], g['yA']]]), branch=-1)
    assert ev.reversals[0] == 4


@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), rows=st.integers(1, 4), n=st.integers(1, 40),
       step=st.sampled_from([0.3, 2.0, 4.0, 20.0]), special=st.booleans())
def test_unwrap_is_numpys(seed, rows, n, step, special):
    """kinematics.unwrap gives np.unwrap's values to the bit: steps of exactly +-pi, NaN (which
    spreads along the row) and inf included."""
    rng = np.random.default_rng(seed)
    p = np.cumsum(rng.normal(0.0, step, (rows, n)), axis=-1)
    if special:
        p = np.where(rng.random(p.shape) < 0.15, np.pi * rng.choice([-3.0, -1.0, 1.0, 3.0], p.shape), p)
        p = np.where(rng.random(p.shape) < 0.05, rng.choice([np.nan, np.inf, -np.inf], p.shape), p)
    with np.errstate(invalid='ignore'):
        assert np.array_equal(unwrap(p), np.unwrap(p, axis=-1), equal_nan=True)


def test_dyad_branches_are_dyad_inverse_per_branch():
    """Both mirror branches from one dyad_branches call: each as dyad_inverse gives it alone."""
    path = load_points(default_points_file())
    rng = np.random.default_rng(5)
    pivots = rng.uniform(-200.0, 900.0, (30, 2))
    same = np.zeros(len(path.xy), dtype=bool)
    both = dyad_branches(pivots[:, 0], pivots[:, 1], path.xy[:, 0], path.xy[:, 1], same, np.array([1.0, -1.0]))
    for k, b in enumerate((1.0, -1.0)):
        one = dyad_inverse(pivots, path.xy, same, np.full(30, b))
        for name in ('crank', 'coupler', 'theta', 'reach_min'):
            assert np.array_equal(getattr(both.solution(k), name), getattr(one, name), equal_nan=True)


def _reversals_one_by_one(row: np.ndarray, cyclic: bool) -> int:
    steps = [np.sign(d) for d in np.diff(row) if abs(d) > 1e-9]
    changes = sum(a != b for a, b in itertools.pairwise(steps))
    return int(changes + (cyclic and len(steps) > 1 and steps[0] != steps[-1]))


@settings(max_examples=80, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), rows=st.integers(1, 5), n=st.integers(1, 30),
       all_dwell=st.floats(0.0, 0.6), some_dwell=st.floats(0.0, 0.6), cyclic=st.booleans())
def test_count_reversals_counts_each_moving_step_against_the_last(seed, rows, n, all_dwell, some_dwell, cyclic):
    """Dwells where every row stops (the repeated P) and where only some rows stop: each row's
    count is that of its moving steps taken one by one."""
    rng = np.random.default_rng(seed)
    steps = rng.choice([-1.0, 1.0], (rows, n)) * rng.uniform(0.01, 1.0, (rows, n))
    steps[:, rng.random(n) < all_dwell] = 0.0
    steps[rng.random((rows, n)) < some_dwell] = 0.0
    theta = np.concatenate([np.zeros((rows, 1)), np.cumsum(steps, axis=1)], axis=1)
    got = count_reversals(theta, cyclic=cyclic)
    assert got.tolist() == [_reversals_one_by_one(r, cyclic) for r in theta]
