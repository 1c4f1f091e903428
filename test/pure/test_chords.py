"""Chords through the stops: the branch continuation of chord_ik against a row-by-row loop."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fivebar_packing.motion.chords import _continue_branches


def _loop(cand: np.ndarray, valid: np.ndarray, start: np.ndarray) -> np.ndarray | None:
    """The continuation rule, one row at a time in Python floats (what _continue_branches was)."""
    two_pi = 2 * np.pi
    p0, p1 = (float(v) for v in start)
    out = []
    for row, ok in zip(cand.tolist(), valid.tolist(), strict=True):
        best, b0, b1 = float('inf'), 0.0, 0.0
        for (c0, c1), good in zip(row, ok, strict=True):
            if not good:
                continue
            c0 += two_pi * round((p0 - c0) / two_pi)
            c1 += two_pi * round((p1 - c1) / two_pi)
            jump = max(abs(c0 - p0), abs(c1 - p1))
            if jump < best:
                best, b0, b1 = jump, c0, c1
        if best > 0.25:
            return None
        p0, p1 = b0, b1
        out.append((b0, b1))
    return np.array(out)


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def _candidates(seed: int, m: int, meet: bool, holes: float, jump_at: int | None) -> tuple[np.ndarray, np.ndarray,
                                                                                           np.ndarray]:
    """Four branches (two per crank, as chord_ik's) of smooth angle curves, wrapped to (-pi, pi]
    as arctan2 gives them, that meet (as at a singular pose) where meet, with invalid entries."""
    rng = np.random.default_rng(seed)
    s = np.linspace(1.0, 0.0, m)
    base = rng.uniform(-np.pi, np.pi, 2)[:, None] + rng.uniform(-8.0, 8.0, 2)[:, None] * s  # wraps several times
    split = np.abs(s - (0.0 if meet else -0.5))[None] ** rng.uniform(0.5, 1.0, (2, 1)) * rng.uniform(0.01, 0.3, (2, 1))
    th1 = np.stack([base[0] + split[0], base[0] - split[0]])
    th5 = np.stack([base[1] + split[1], base[1] - split[1]])
    cand = np.stack([np.stack([th1[b], th5[e]], axis=-1) for b in range(2) for e in range(2)], axis=1)
    if jump_at is not None:
        cand[jump_at % m:] += 0.3
    valid = rng.uniform(size=(m, 4)) >= holes
    valid[np.arange(m), rng.integers(4, size=m)] = True  # one at least: a far one may still end it
    return _wrap(cand), valid, cand[0, int(rng.integers(4))] + 2 * np.pi * rng.integers(-2, 3, 2)


@settings(derandomize=True, max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(1, 700), meet=st.booleans(),
       holes=st.sampled_from([0.0, 0.05, 0.3]), jump_at=st.none() | st.integers(0, 699))
def test_continuation_is_the_row_by_row_loop_to_the_bit(seed, m, meet, holes, jump_at):
    cand, valid, start = _candidates(seed, m, meet, holes, jump_at)
    got = _continue_branches(cand, valid, start)
    ref = _loop(cand, valid, start)
    assert (got is None) == (ref is None)
    if ref is not None:
        assert got is not None and got.shape == ref.shape
        assert np.array_equal(got.view(np.int64), ref.view(np.int64))  # the bits, signed zeros included


def test_continuation_follows_a_branch_through_wraps_and_stops_at_a_jump():
    m = 500
    t = np.linspace(0.0, 12.0, m)
    cand = np.zeros((m, 4, 2))
    cand[:, 0] = np.stack([t, -t], axis=1)  # the branch to follow: winds twice the other way round
    cand[:, 1:] = 1.5  # far from it
    wrapped = _wrap(cand)
    out = _continue_branches(wrapped, np.ones((m, 4), dtype=bool), np.array([0.0, 0.0]))
    assert out is not None
    np.testing.assert_allclose(out, cand[:, 0], atol=1e-12)
    cut = wrapped.copy()
    cut[300:, 0] += 0.3  # the branch jumps by more than 0.25 rad, and no other is near
    assert _continue_branches(cut, np.ones((m, 4), dtype=bool), np.array([0.0, 0.0])) is None
