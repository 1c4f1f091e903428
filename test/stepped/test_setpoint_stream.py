"""The native setpoint stream's queue (native/stream.hpp, testing.StreamQueue), stepped frame by
frame: what is due at each wake, in which order, what a late wake skips (old rows, never an
event), and the submissions it refuses. No thread, no rcl: the thread around it is exercised in
test/ros/test_setpoint_stream.py."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fivebar_packing._motor_core.testing import StreamQueue

MS = 1_000_000


def rows(*values: int, size: int = 4) -> np.ndarray:
    return np.array([[v] * size for v in values], dtype=np.uint8)


def test_each_row_at_its_deadline_with_its_events_after_it() -> None:
    q = StreamQueue()
    q.submit([10 * MS, 12 * MS, 14 * MS], rows(1, 2, 3), [(1, 1, b'pick:P'), (1, 2, b'suction')])
    assert q.take_due(9 * MS) == ([], 0)
    assert q.next_deadline_ns == 10 * MS
    assert q.take_due(10 * MS) == ([(0, bytes([1] * 4))], 0)
    assert q.take_due(12 * MS + 1) == ([(0, bytes([2] * 4)), (1, b'pick:P'), (2, b'suction')], 0)
    assert q.queued == 1 and q.queued_until_ns == 14 * MS
    assert q.take_due(14 * MS) == ([(0, bytes([3] * 4))], 0)
    assert q.next_deadline_ns is None and q.queued == 0


def test_a_late_wake_sends_the_newest_row_and_every_event_it_passed() -> None:
    q = StreamQueue()
    q.submit([2 * MS, 4 * MS, 6 * MS], rows(1, 2, 3), [(0, 1, b'a'), (2, 1, b'c')])
    q.submit([8 * MS, 10 * MS], rows(4, 5), [(0, 1, b'd')])
    out, skipped = q.take_due(9 * MS)  # a stall: rows 1-4 came due, across both batches
    assert out == [(1, b'a'), (1, b'c'), (0, bytes([4] * 4)), (1, b'd')]  # the newest row before its own event
    assert skipped == 3
    assert q.take_due(10 * MS) == ([(0, bytes([5] * 4))], 0)


def test_refusals_name_the_problem_and_queue_nothing() -> None:
    q = StreamQueue()
    q.submit([10 * MS], rows(1), [])
    cases = [
        (([10 * MS], rows(2), []), 'deadlines must rise'),  # not after the queued one
        (([20 * MS, 15 * MS], rows(2, 3), []), 'deadlines must rise'),
        (([20 * MS], rows(2), [(1, 1, b'x')]), 'extras must be by row'),  # no row 1
        (([20 * MS, 30 * MS], rows(2, 3), [(1, 1, b'x'), (0, 1, b'y')]), 'extras must be by row'),
        (([20 * MS], rows(2), [(0, 1, b'')]), 'an empty extra'),
        (([20 * MS, 30 * MS], rows(2), []), 'one row per deadline'),
        (([20 * MS], np.zeros(4, dtype=np.uint8), []), 'one row per deadline'),
        (([], np.zeros((0, 4), dtype=np.uint8), []), 'no rows'),
        (([20 * MS], np.zeros((1, 0), dtype=np.uint8), []), 'empty rows'),
    ]
    for args, why in cases:
        with pytest.raises(ValueError, match=why):
            q.submit(*args)
    assert q.queued == 1 and q.queued_until_ns == 10 * MS


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 6), st.lists(st.integers(0, 5), max_size=3)), min_size=1, max_size=8),
       st.lists(st.integers(0, 7), min_size=1, max_size=40))
def test_whatever_the_wakes_every_event_once_in_order_and_no_row_early(
        batches: list[tuple[int, list[int]]], gaps: list[int]) -> None:
    """Batches of rows 1 ms apart, events on some; wakes at arbitrary times (0-7 ms apart). Every
    event comes out once, in order, never before its row's deadline; each wake sends at most one
    row, the newest due; rows sent plus skipped are every row due."""
    q = StreamQueue()
    t = 0
    deadline_of: dict[bytes, int] = {}
    order: list[bytes] = []
    for size, event_rows in batches:
        ds = [(t + i + 1) * MS for i in range(size)]
        t += size
        events = sorted({r for r in event_rows if r < size})
        extras = []
        for r in events:
            name = f'ev{ds[r]}'.encode()
            deadline_of[name] = ds[r]
            order.append(name)
            extras.append((r, 1, name))
        q.submit(ds, np.array([[d // MS % 256] * 3 for d in ds], dtype=np.uint8), extras)
    now, sent, skipped, seen = 0, 0, 0, []
    for g in [*gaps, t + 1]:
        now += g * MS
        out, k = q.take_due(now)
        assert sum(1 for p, _ in out if p == 0) <= 1
        for p, data in out:
            if p == 1:
                assert deadline_of[data] <= now
                seen.append(data)
        if any(p == 0 for p, _ in out):
            newest_due = min(now // MS, t)
            assert [d for p, d in out if p == 0] == [bytes([newest_due % 256] * 3)]
            sent += 1
        skipped += k
    assert seen == order
    assert sent + skipped == t and q.queued == 0
