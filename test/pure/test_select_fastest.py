"""Selection 'fastest' (issue 19): the shortest time-optimal cycle among the stage-2 candidates
that meet every requirement, against the default GRA-C pick of the same seed."""

import math

import pytest

from fivebar_packing.cell.state import CycleTimer
from fivebar_packing.linkage.path import default_points_file, load_points
from fivebar_packing.motion.splines import ProfileSettings
from fivebar_packing.motion.trajectory import LimitError
from fivebar_packing.synthesis.pipeline import synthesize
from fivebar_packing.synthesis.problems import SynthesisSettings
from fivebar_packing.synthesis.requirements import Requirements

PATH = load_points(default_points_file())
# The smallest budget of fivebar-synth's quick test (24 x 10): it meets every requirement on the
# first pivot, and its candidates differ in cycle time by some 20 %.
SYNTH = SynthesisSettings(pop_size=24, n_gen=10, seed=1)
PROFILE = ProfileSettings(stop_points=True)
# Three stage-2 candidates rather than ten: each is timed with toppra (about 2.5 s).
REQ = Requirements(vel_std=None, acc_std=None, stage2_tries=3)


@pytest.fixture(scope='module')
def runs():
    gra = synthesize(PATH, SYNTH, PROFILE, requirements=REQ)
    fast = synthesize(PATH, SYNTH, PROFILE, requirements=REQ, selection='fastest', cycle_time=CycleTimer(PATH))
    return gra, fast


@pytest.mark.slow  # two whole syntheses (about 20 s, shared): left out of scripts/test --quick
def test_fastest_takes_the_shortest_cycle_of_the_candidates_that_meet_the_requirements(runs):
    gra, fast = runs
    sel = fast.metrics['selection']
    assert sel['criterion'] == 'fastest' and fast.metrics['requirements_met']
    timed = [t for t in sel['stage2_tried'] if not t['failures'] and t['cycle_s'] is not None]
    assert len(timed) >= 2, sel['stage2_tried']  # a choice to make
    assert len(sel['stage2_tried']) == REQ.stage2_tries  # every candidate fitted, not only up to the first met
    chosen = next(t for t in sel['stage2_tried'] if t['index'] == sel['stage2'])
    assert chosen['cycle_s'] == min(t['cycle_s'] for t in timed)
    assert chosen['packages_per_minute'] == pytest.approx(120.0 / chosen['cycle_s'])
    for t in sel['stage2_tried']:  # unmet ones are not timed
        assert (t['cycle_s'] is None) == bool(t['failures'] or 'timing_error' in t)
    # No slower than the GRA-C pick of the same seed, timed the same way.
    assert chosen['cycle_s'] <= CycleTimer(PATH)(gra.mechanism, gra.branch_ab, gra.branch_fe) + 1e-9


@pytest.mark.slow  # two whole syntheses (about 20 s, shared): left out of scripts/test --quick
def test_gra_c_keeps_the_first_candidate_in_g_c_order_that_meets_the_requirements(runs):
    gra, fast = runs
    g, f = gra.metrics['selection'], fast.metrics['selection']
    assert g['criterion'] == 'gra-c' and 'gra_c_with_cycle' not in g
    assert all('cycle_s' not in t for t in g['stage2_tried'])
    # Both fit the same pivot's candidates in the same order; GRA-C stops at the first that meets
    # every requirement, and that is its mechanism.
    assert g['stage1'] == f['stage1']
    n = len(g['stage2_tried'])
    assert [(t['index'], t['failures']) for t in f['stage2_tried'][:n]] == \
        [(t['index'], t['failures']) for t in g['stage2_tried']]
    first_met = next(t['index'] for t in f['stage2_tried'] if not t['failures'])
    assert g['stage2'] == first_met == g['stage2_tried'][-1]['index']
    assert gra.stage2.pick == first_met


@pytest.mark.slow  # two whole syntheses (about 20 s, shared): left out of scripts/test --quick
def test_gra_c_with_the_cycle_column_weighs_speed(runs):
    _, fast = runs
    sel = fast.metrics['selection']
    g = sel['gra_c_with_cycle']
    assert g['objectives'][-1] == 'cycle_s' and len(g['weights']) == len(g['objectives']) == 3
    assert math.isclose(sum(g['weights']), 1.0) and g['weights'][-1] > 0.0
    timed = {t['index']: t['cycle_s'] for t in sel['stage2_tried'] if t.get('cycle_s') is not None}
    assert {c['index']: c['cycle_s'] for c in g['candidates']} == timed
    assert g['best'] == max(g['candidates'], key=lambda c: c['gc_index'])['index']


def test_a_candidate_that_cannot_be_timed_is_recorded_and_not_taken():
    """A cycle-time function of the caller's own (a closure: timed in this process, not the pool):
    the one that would be fastest cannot be timed, so the next fastest is taken."""
    seen = []

    def cycle_time(mech, branch_ab, branch_fe):
        seen.append(mech)
        if len(seen) == 1:
            raise LimitError('too tight')
        return mech.total_length / 100.0  # a stand-in measure: shorter linkage, shorter cycle

    res = synthesize(PATH, SYNTH, PROFILE, requirements=REQ, selection='fastest', cycle_time=cycle_time, workers=2)
    sel = res.metrics['selection']
    met = [t for t in sel['stage2_tried'] if not t['failures']]
    assert met[0]['cycle_s'] is None and 'too tight' in met[0]['timing_error']
    assert sel['stage2'] != met[0]['index']
    assert res.mechanism.total_length / 100.0 == min(t['cycle_s'] for t in met[1:])


@pytest.mark.parametrize('kwargs, message', [
    (dict(selection='quickest'), 'gra-c, fastest'),
    (dict(selection='fastest'), 'cycle_time'),
])
def test_a_bad_selection_is_refused_naming_the_problem(kwargs, message):
    with pytest.raises(ValueError, match=message):
        synthesize(PATH, SYNTH, PROFILE, **kwargs)
