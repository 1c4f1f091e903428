"""synthesis/nsga_arrays: each array piece against pymoo's own on seeded random populations (the
same results and the same random stream after), and whole NSGA-II runs against stock pymoo.

Random populations are coarse on purpose (objectives and constraints on a few levels, decision
vectors from a few rows), so that ties, equal objective vectors, duplicates and infeasible
candidates are common: those are where the random draws happen.
"""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymoo.algorithms.moo.nsga2 import NSGA2, binary_tournament
from pymoo.core.duplicate import DefaultDuplicateElimination
from pymoo.core.evaluator import Evaluator
from pymoo.core.individual import calc_cv
from pymoo.core.population import Population
from pymoo.core.problem import Problem
from pymoo.operators.crossover.sbx import SBX
from pymoo.operators.sampling.rnd import FloatRandomSampling
from pymoo.operators.survival.rank_and_crowding import RankAndCrowding
from pymoo.util.misc import random_permutations

from fivebar_packing.linkage.path import default_points_file, load_points
from fivebar_packing.synthesis import nsga_arrays
from fivebar_packing.synthesis.nsga_arrays import (
    ArrayEvaluator,
    ArrayMating,
    ArrayNSGA2,
    ArrayRankAndCrowding,
    array_binary_tournament,
    crowding_distances,
    default_cv,
)
from fivebar_packing.synthesis.problems import (
    Stage1Choice,
    Stage1Problem,
    Stage2Problem,
    SynthesisError,
    SynthesisSettings,
    evaluate_stage1,
    run_nsga2,
    seeded_start,
)

PATH = load_points(default_points_file())
TINY = SynthesisSettings(pop_size=16, n_gen=6)
SEEDED = settings(max_examples=40, deadline=None, derandomize=True)


class Coarse(Problem):
    """A cheap vectorised problem on a coarse grid: many equal objectives and violations."""

    def __init__(self, n_var=3, n_ieq_constr=2):
        super().__init__(n_var=n_var, n_obj=2, n_ieq_constr=n_ieq_constr, xl=np.zeros(n_var), xu=np.ones(n_var))

    def _evaluate(self, x, out, *args, **kwargs):
        q = np.floor(x * 4)
        out['F'] = np.column_stack([q[:, 0], 3 - q[:, 0] + q[:, 1]])
        out['G'] = np.column_stack([q[:, 1] - 2, q[:, 2] - q[:, 0] - 1])[:, :self.n_ieq_constr]


def coarse_population(seed: int, n: int, rows: int | None = None, problem: Problem | None = None) -> Population:
    """An evaluated population of n; X drawn from `rows` distinct rows if given."""
    rng = np.random.default_rng(seed)
    problem = problem or Coarse()
    X = rng.random((rows or n, problem.n_var))
    if rows is not None:
        X = X[rng.integers(0, rows, n)]
    pop = Population.new(X=X)
    Evaluator().eval(problem, pop)
    return pop


def same_individuals(a: Population, b: Population) -> bool:
    return len(a) == len(b) and all(x is y for x, y in zip(a, b, strict=True))


def ranked(seed: int, n: int, problem: Problem) -> Population:
    """A population as NSGA-II's survival leaves it (rank and crowding on the feasible ones)."""
    pop = coarse_population(seed, n, problem=problem)
    return RankAndCrowding().do(problem, pop, n_survive=n, random_state=np.random.default_rng(seed))


def stock_algorithm(seed: int) -> NSGA2:
    alg = NSGA2()
    alg.random_state = np.random.default_rng(seed)
    return alg


@SEEDED
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 40), n_constr=st.integers(1, 2), nan_cv=st.booleans())
def test_tournament_picks_and_draws_as_pymoo(seed, n, n_constr, nan_cv):
    problem = Coarse(n_ieq_constr=n_constr)
    pop = ranked(seed, n, problem)
    if nan_cv:  # pymoo compares NaN violations too (a tie, so a draw)
        pop[0].CV = np.array([np.nan])
    P = random_permutations(4, n, random_state=np.random.default_rng(seed + 1)).reshape(-1, 2)
    ours, theirs = stock_algorithm(seed), stock_algorithm(seed)
    S_ours = array_binary_tournament(pop, P, ours)
    S_theirs = binary_tournament(pop, P, theirs)
    assert S_ours.dtype == S_theirs.dtype and S_ours.shape == S_theirs.shape
    assert np.array_equal(S_ours, S_theirs)
    assert ours.random_state.bit_generator.state == theirs.random_state.bit_generator.state


def test_tournament_draws_happen():
    """The random populations above do hold ties: some tournaments draw."""
    pop = ranked(3, 30, Coarse())
    P = random_permutations(4, 30, random_state=np.random.default_rng(4)).reshape(-1, 2)
    alg = stock_algorithm(0)
    array_binary_tournament(pop, P, alg)
    assert alg.random_state.bit_generator.state != np.random.default_rng(0).bit_generator.state


@SEEDED
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 60), keep=st.floats(0.1, 1.0), n_constr=st.integers(1, 2))
def test_survival_keeps_what_pymoo_keeps(seed, n, keep, n_constr):
    problem = Coarse(n_ieq_constr=n_constr)
    n_survive = max(1, int(keep * n))
    pop_a = coarse_population(seed, n, problem=problem)
    pop_b = Population.new(X=pop_a.get('X'))
    Evaluator().eval(problem, pop_b)
    ra, rb = np.random.default_rng(seed), np.random.default_rng(seed)
    ours = ArrayRankAndCrowding().do(problem, pop_a, n_survive=n_survive, random_state=ra)
    theirs = RankAndCrowding().do(problem, pop_b, n_survive=n_survive, random_state=rb)
    assert np.array_equal(ours.get('X'), theirs.get('X'))
    for a, b in zip(pop_a, pop_b, strict=True):  # rank and crowding of every member, kept or not
        assert a.data.get('rank') == b.data.get('rank')
        assert np.array_equal(a.data.get('crowding', np.nan), b.data.get('crowding', np.nan), equal_nan=True)
        assert np.array_equal(a.CV, b.CV)
    assert ra.bit_generator.state == rb.bit_generator.state


@SEEDED
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(4, 40), n_off=st.integers(1, 41),
       rows=st.sampled_from([None, 1, 2, 3]))
def test_mating_makes_the_offspring_pymoo_makes(seed, n, n_off, rows):
    problem = Coarse()
    pop = coarse_population(seed, n, rows=rows)
    pop = RankAndCrowding().do(problem, pop, n_survive=n, random_state=np.random.default_rng(seed))
    ours, theirs = ArrayNSGA2(), stock_algorithm(seed)
    ours.random_state = np.random.default_rng(seed)
    assert isinstance(ours.mating, ArrayMating) and ours.mating.arrays_apply(problem, ours)
    off_a = ours.mating.do(problem, pop, n_off, algorithm=ours, random_state=ours.random_state)
    off_b = theirs.mating.do(problem, pop, n_off, algorithm=theirs, random_state=theirs.random_state)
    assert np.array_equal(off_a.get('X'), off_b.get('X'))
    assert ours.random_state.bit_generator.state == theirs.random_state.bit_generator.state
    assert all(ind.data == {} and not ind.evaluated for ind in off_a)


def test_mating_runs_out_of_new_offspring_as_pymoo():
    """A population of one repeated point: duplicates everywhere, the mating loop's limit."""
    problem = Coarse()
    pop = coarse_population(2, 10, rows=1)
    pop = RankAndCrowding().do(problem, pop, n_survive=10, random_state=np.random.default_rng(0))
    ours, theirs = ArrayNSGA2(), stock_algorithm(9)
    ours.random_state = np.random.default_rng(9)
    off_a = ours.mating.do(problem, pop, 10, algorithm=ours, random_state=ours.random_state, n_max_iterations=3)
    off_b = theirs.mating.do(problem, pop, 10, algorithm=theirs, random_state=theirs.random_state,
                             n_max_iterations=3)
    assert np.array_equal(off_a.get('X').reshape(-1, 3), off_b.get('X').reshape(-1, 3))
    assert ours.random_state.bit_generator.state == theirs.random_state.bit_generator.state


def test_mating_other_configurations_go_to_pymoo():
    """A one-child crossover is not one the arrays cover: pymoo's own mating runs, same offspring."""
    problem = Coarse()
    pop = ranked(5, 20, problem)
    ours, theirs = ArrayNSGA2(crossover=SBX(prob=0.9, n_offsprings=1)), NSGA2(crossover=SBX(prob=0.9, n_offsprings=1))
    assert isinstance(ours.mating, ArrayMating) and not ours.mating.arrays_apply(problem, ours)
    ours.random_state, theirs.random_state = np.random.default_rng(1), np.random.default_rng(1)
    off_a = ours.mating.do(problem, pop, 15, algorithm=ours, random_state=ours.random_state)
    off_b = theirs.mating.do(problem, pop, 15, algorithm=theirs, random_state=theirs.random_state)
    assert len(off_a) == 15 and np.array_equal(off_a.get('X'), off_b.get('X'))
    assert ours.random_state.bit_generator.state == theirs.random_state.bit_generator.state


@SEEDED
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 30), rows=st.sampled_from([None, 1, 3]),
       n_parents=st.integers(1, 20), n_off=st.integers(0, 20), nan=st.booleans())
def test_duplicates_as_pymoo(seed, n, rows, n_parents, n_off, nan):
    """The mating's one-pass elimination against pymoo's three (itself, the parents, the rest)."""
    rng = np.random.default_rng(seed)
    pool = rng.random((rows or n, 3))
    new = pool[rng.integers(0, len(pool), n)]
    new[rng.random(new.shape) < 0.2] += 1e-17  # within pymoo's epsilon of the original or not
    if nan:
        new[0, 0] = np.nan
    parents = np.concatenate([new[rng.integers(0, n, n_parents // 2)], rng.random((n_parents - n_parents // 2, 3))])
    off = np.concatenate([pool[rng.integers(0, len(pool), n_off // 2)], rng.random((n_off - n_off // 2, 3))])
    theirs = DefaultDuplicateElimination().do(Population.new(X=new), Population.new(X=parents),
                                              Population.new(X=off) if n_off else Population.empty())
    ours = ArrayNSGA2().mating._unique(new, parents, off.reshape(-1, 3))
    assert np.array_equal(ours, theirs.get('X').reshape(-1, 3), equal_nan=True)


@pytest.mark.filterwarnings('ignore:invalid value:RuntimeWarning')  # inf - inf, as in pymoo's own
@SEEDED
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 60), n_obj=st.integers(2, 4), levels=st.integers(1, 6),
       special=st.sampled_from([None, np.inf, -np.inf]))
def test_crowding_distances_are_pymoos(seed, n, n_obj, levels, special):
    rng = np.random.default_rng(seed)
    F = rng.integers(0, levels, (n, n_obj)) + rng.choice([0.0, 0.25], (n, n_obj))
    if special is not None:
        F[rng.random(F.shape) < 0.05] = special
    survival = RankAndCrowding()
    # Fronts of any sizes and order (pymoo's crowding does not look at dominance; and its sorting,
    # moocore's pareto_rank, crashes on -inf with three objectives or more).
    cuts = np.sort(rng.choice(np.arange(1, n), size=min(n - 1, int(rng.integers(0, 6))), replace=False))
    fronts = np.split(rng.permutation(n), cuts) + [np.arange(min(n, 2))]
    for front, cd in zip(fronts, crowding_distances(F, fronts), strict=True):
        expected = survival.crowding_func.do(F[front, :])
        assert np.array_equal(cd, expected, equal_nan=True), (front, cd, expected)


@SEEDED
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 30), k=st.integers(1, 9))
def test_default_cv_is_pymoos_calc_cv(seed, n, k):
    rng = np.random.default_rng(seed)
    G = rng.standard_normal((n, k)) * 10.0 ** rng.integers(-8, 8, (n, k))
    expected = np.array([calc_cv(G=g) for g in G])  # what Individual.CV holds, one by one
    assert np.array_equal(default_cv(G), expected)


@pytest.mark.parametrize('problem', [Coarse(), Coarse(n_ieq_constr=1), Coarse(n_ieq_constr=0),
                                     Stage1Problem(PATH, TINY)], ids=['2 constraints', '1', 'none', 'stage 1'])
def test_seeded_start_is_stock_pymoos(problem):
    synth = replace(TINY, pop_size=12, oversample=7)
    ours, theirs = seeded_start(problem, synth), seeded_start(problem, synth, stock=True)
    assert len(ours) == len(theirs) == 12
    for a, b in zip(ours, theirs, strict=True):
        for key in ('X', 'F', 'G', 'H', 'CV'):
            assert np.array_equal(getattr(a, key), getattr(b, key)) and a.get(key).flags['OWNDATA']
        assert a.evaluated == b.evaluated
        assert a.data.keys() == b.data.keys() and a.data.get('rank') == b.data.get('rank')
        assert np.array_equal(a.data.get('crowding', np.nan), b.data.get('crowding', np.nan), equal_nan=True)


def test_evaluator_sets_what_pymoo_sets():
    problem = Stage1Problem(PATH, TINY)
    X = np.random.default_rng(3).uniform(0, 1000, (25, 2))
    a, b = Population.new(X=X), Population.new(X=X)
    ea, eb = ArrayEvaluator(), Evaluator()
    ea.eval(problem, a)
    eb.eval(problem, b)
    ea.eval(problem, a)  # already evaluated: skipped
    assert ea.n_eval == 25 and eb.n_eval == 25
    for x, y in zip(a, b, strict=True):
        for key in ('X', 'F', 'G', 'H', 'CV'):
            assert np.array_equal(getattr(x, key), getattr(y, key))
            assert x.get(key).flags['OWNDATA']
        assert x.evaluated == y.evaluated and x.data == y.data


def test_run_nsga2_takes_the_array_path(monkeypatch):
    """run_nsga2 runs the array pieces (not pymoo's fallbacks), and stock=True none of them."""
    calls = {'offspring': 0, 'crowding': 0}
    offspring, crowding = ArrayMating._offspring, nsga_arrays.crowding_distances

    def counted_offspring(self, *args):
        calls['offspring'] += 1
        return offspring(self, *args)

    def counted_crowding(*args):
        calls['crowding'] += 1
        return crowding(*args)

    monkeypatch.setattr(ArrayMating, '_offspring', counted_offspring)
    monkeypatch.setattr(nsga_arrays, 'crowding_distances', counted_crowding)
    run_nsga2(Stage1Problem(PATH, TINY), TINY, 'stage1', stock=True)
    assert calls == {'offspring': 0, 'crowding': 0}
    run_nsga2(Stage1Problem(PATH, TINY), TINY, 'stage1')
    assert calls['offspring'] >= TINY.n_gen - 1 and calls['crowding'] >= TINY.n_gen


def _fronts_equal(a, b):
    assert a.n_evals == b.n_evals
    assert np.array_equal(a.X, b.X) and np.array_equal(a.F, b.F)
    assert a.X.shape[0] > 0


@pytest.mark.parametrize('synth', [TINY, replace(TINY, seed=11), replace(TINY, oversample=1, seed=4)],
                         ids=['tiny', 'tiny seed 11', 'random start'])
def test_runs_give_stock_pymoos_fronts(synth):
    front1 = run_nsga2(Stage1Problem(PATH, synth), synth, 'stage1')
    _fronts_equal(front1, run_nsga2(Stage1Problem(PATH, synth), synth, 'stage1', stock=True))
    ev1 = evaluate_stage1(PATH, front1.X, synth)
    for i in sorted({0, front1.X.shape[0] - 1}):
        s1 = Stage1Choice.from_eval(ev1, i)
        try:
            ours = run_nsga2(Stage2Problem(PATH, s1, synth), synth, 'stage2')
        except SynthesisError as exc:
            with pytest.raises(SynthesisError) as theirs:
                run_nsga2(Stage2Problem(PATH, s1, synth), synth, 'stage2', stock=True)
            assert str(theirs.value) == str(exc)
            continue
        _fronts_equal(ours, run_nsga2(Stage2Problem(PATH, s1, synth), synth, 'stage2', stock=True))


def test_screen_stops_where_stock_pymoo_stops():
    synth = replace(TINY, pop_size=20, n_gen=12)
    front1 = run_nsga2(Stage1Problem(PATH, synth), synth, 'stage1')
    s1 = Stage1Choice.from_eval(evaluate_stage1(PATH, front1.X, synth), 0)
    seen: dict[bool, list] = {True: [], False: []}
    for stock in (False, True):
        gens = seen[stock]
        try:
            front = run_nsga2(Stage2Problem(PATH, s1, synth), synth, 'screen', lambda s, k, n, g=gens: g.append(k),
                              until_feasible=True, stock=stock)
            gens.append(front.n_evals)
        except SynthesisError as exc:
            gens.append(str(exc))
    assert seen[False] == seen[True] and len(seen[False]) > 1


def _object_generations(algorithm: ArrayNSGA2):
    """ArrayNSGA2's own loop (next(), Individual objects), each generation read as arrays."""
    while algorithm.has_next():
        algorithm.next()
        pop = algorithm.pop
        X, F, cv, crowding = nsga_arrays.population_arrays(pop)
        rank = np.array([ind.data.get('rank', -1) for ind in pop])
        yield X, F, cv, rank, crowding, algorithm.evaluator.n_eval


def _both_ways(problem, pop_size, n_gen, seed, sampling):
    runs = []
    for _ in range(2):
        alg = ArrayNSGA2(pop_size=pop_size, sampling=sampling(), eliminate_duplicates=True)
        alg.setup(problem, termination=('n_gen', n_gen), seed=seed, verbose=False)
        assert alg.runs_on_arrays(problem)
        runs.append(alg)
    objects = list(_object_generations(runs[0]))
    arrays = [(g.X, g.F, g.cv, g.rank, g.crowding, g.n_eval) for g in runs[1].generations(problem)]
    return objects, arrays


@pytest.mark.parametrize('seed', [0, 3, 17])
def test_generations_are_the_object_runs_populations(seed):
    """ArrayNSGA2.generations: every generation's population (order, X, F, CV, rank, crowding)
    and evaluation count as ArrayNSGA2's own next() leaves them, on a coarse problem (ties,
    duplicates, infeasible members) from a random start and from an evaluated one."""
    problem = Coarse()
    starts = [lambda: FloatRandomSampling(), lambda: coarse_population(seed, 24, rows=18, problem=problem)]
    for sampling in starts:
        objects, arrays = _both_ways(problem, 20, 8, seed, sampling)
        assert len(objects) == len(arrays) == 8
        for a, b in zip(objects, arrays, strict=True):
            for x, y in zip(a[:5], b[:5], strict=True):
                assert np.array_equal(x, y, equal_nan=True)
            assert a[5] == b[5]


class Pinned(Problem):
    """Bounds too narrow for two distinct candidates: every offspring is a duplicate."""

    def __init__(self):
        super().__init__(n_var=2, n_obj=2, n_ieq_constr=1, xl=np.zeros(2), xu=np.full(2, 1e-18))

    def _evaluate(self, x, out, *args, **kwargs):
        out['F'] = np.column_stack([x[:, 0], -x[:, 1]])
        out['G'] = np.zeros((len(x), 1))


def test_generations_end_where_mating_yields_nothing_as_pymoo():
    """No new offspring: pymoo forces termination after a last survival; so does generations()."""
    objects, arrays = _both_ways(Pinned(), 6, 10, 1, lambda: FloatRandomSampling())
    assert len(objects) == len(arrays) < 10
    for a, b in zip(objects, arrays, strict=True):
        assert all(np.array_equal(x, y, equal_nan=True) for x, y in zip(a[:5], b[:5], strict=True)) and a[5] == b[5]


def test_run_nsga2_runs_on_arrays_unless_configured_otherwise(monkeypatch):
    """run_nsga2 takes generations() (no Individual is made after the start), and ArrayNSGA2's
    own loop where runs_on_arrays says no: the same front either way."""
    made = {'n': 0}
    real_next = ArrayNSGA2.next

    def counted_next(self):
        made['n'] += 1
        return real_next(self)

    monkeypatch.setattr(ArrayNSGA2, 'next', counted_next)
    arrays = run_nsga2(Stage1Problem(PATH, TINY), TINY, 'stage1')
    assert made['n'] == 0
    monkeypatch.setattr(ArrayNSGA2, 'runs_on_arrays', lambda self, problem: False)
    objects = run_nsga2(Stage1Problem(PATH, TINY), TINY, 'stage1')
    assert made['n'] == TINY.n_gen
    _fronts_equal(arrays, objects)
