"""pymoo's NSGA-II with its per-generation bookkeeping done on arrays: the same steps, the same
random draws in the same order, so the same fronts bit for bit (test_nsga_arrays compares).

pymoo keeps a population as an array of Individual objects and reads every value through
Individual.get (hasattr, getattr), one individual and one key at a time, in its tournament,
crossover, mutation, repair, duplicate elimination, evaluator and survival: for our vectorised
problems that cost twice the evaluations. Here each population is read once into arrays and
pymoo's own operator kernels (SBX._do, PM._do, random_permutations, cdist, the non-dominated
sorting) do the numerics, so pymoo stays the optimiser; what is done here on arrays (the
tournament's comparisons, the constraint violation, the crowding distance of all fronts at once)
repeats pymoo's float operations on the same operands. Each piece falls back to pymoo's own code
where it is configured in a way these shortcuts do not cover.

ArrayNSGA2.generations goes one step further: the whole run on arrays, with no Individual made
after the start population. pymoo's Algorithm loop (the population objects, their merge, the
evaluator's bookkeeping, the optimum's filter every generation) cost as much again as the steps.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymoo.algorithms.moo.nsga2 import NSGA2, binary_tournament
from pymoo.core.callback import Callback
from pymoo.core.crossover import Crossover
from pymoo.core.duplicate import DefaultDuplicateElimination, default_attr
from pymoo.core.evaluator import Evaluator
from pymoo.core.individual import Individual
from pymoo.core.mating import Mating
from pymoo.core.mutation import Mutation
from pymoo.core.operator import Operator
from pymoo.core.population import Population
from pymoo.core.repair import NoRepair
from pymoo.core.variable import get as variable_value
from pymoo.operators.selection.tournament import TournamentSelection
from pymoo.operators.survival.rank_and_crowding import RankAndCrowding
from pymoo.operators.survival.rank_and_crowding.metrics import FunctionalDiversity, calc_crowding_distance
from pymoo.termination.max_gen import MaximumGenerationTermination
from pymoo.util import default_random_state
from pymoo.util.misc import cdist, random_permutations
from pymoo.util.randomized_argsort import randomized_argsort


def tournament_winners(P: np.ndarray, cv: np.ndarray, F: np.ndarray, crowding: np.ndarray,
                       random_state: np.random.Generator) -> np.ndarray:
    """pymoo's binary_tournament ('comp_by_dom_and_crowding') on arrays: the winner of each pair
    P (k, 2) of population indices, given each member's CV (n,), F (n, m) and crowding (n,).

    Either infeasible: the smaller CV wins; both feasible: the dominating one, else the larger
    crowding. pymoo breaks each remaining tie by random_state.choice([a, b]), tournament by
    tournament; that is one integers(0, 2) draw each, so one draw of all ties is the same stream.
    """
    a, b = P[:, 0], P[:, 1]
    cva, cvb = cv[a], cv[b]
    either_infeasible = (cva > 0.0) | (cvb > 0.0)
    less = (F[a] < F[b]).any(axis=1)
    more = (F[b] < F[a]).any(axis=1)
    a_dominates = less & ~more
    b_dominates = more & ~less
    ca, cb = crowding[a], crowding[b]
    a_wins = np.where(either_infeasible, cva < cvb, a_dominates | (~b_dominates & (ca > cb)))
    b_wins = np.where(either_infeasible, cva > cvb, b_dominates | (~a_dominates & (ca < cb)))
    S = np.where(a_wins, a, b)
    tie = np.flatnonzero(~a_wins & ~b_wins)
    if tie.size:
        S[tie] = np.where(random_state.integers(0, 2, size=tie.size) == 0, a[tie], b[tie])
    return S.astype(int, copy=False)


def population_arrays(pop: Population) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """X, F, CV and crowding of an evaluated population, each read once per individual
    (crowding NaN where survival set none; CV through pymoo's own, cached, property)."""
    X = np.array([ind._X for ind in pop], dtype=float)
    F = np.array([ind._F for ind in pop], dtype=float)
    cv = np.array([ind.CV[0] for ind in pop], dtype=float)
    crowding = np.array([ind.data.get('crowding', np.nan) for ind in pop], dtype=float)
    return X, F, cv, crowding


def array_binary_tournament(pop: Population, P: np.ndarray, algorithm: Any, **kwargs: Any) -> np.ndarray:
    """Drop-in for pymoo's binary_tournament (same signature, same winners, same draws)."""
    if P.shape[1] != 2:
        raise ValueError('Only implemented for binary tournament!')
    if algorithm.tournament_type != 'comp_by_dom_and_crowding':
        return binary_tournament(pop, P, algorithm, **kwargs)
    _, F, cv, crowding = population_arrays(pop)
    return tournament_winners(P, cv, F, crowding, algorithm.random_state)[:, None]


def new_population(X: np.ndarray) -> Population:
    """Population.new('X', X) without Population.set's per-individual checks: the same individuals."""
    pop = Population.empty(len(X))
    for ind, x in zip(pop, X, strict=True):
        ind._X = x.copy()
    return pop


def default_cv(G: np.ndarray) -> np.ndarray:
    """pymoo's calc_cv under its default config, for inequality constraints G (n, k) only: the
    sum of the positive G per row, as pymoo computes it one individual at a time (the same
    floats: numpy sums each row alike)."""
    return np.maximum(0.0, G - 0.0).sum(axis=1) + 0.0


def crowding_distances(F: np.ndarray, fronts: list[np.ndarray]) -> list[np.ndarray]:
    """pymoo's crowding distance ('cd': calc_crowding_distance, inf for fronts of two or fewer)
    of each front of F's rows, all fronts in one pass: the same float operations on the same
    operands (sorted neighbours' gaps over each front's range per objective, summed per point
    and divided by the number of objectives), so the same values."""
    out = [np.full(len(f), np.inf) for f in fronts]
    big = [k for k, f in enumerate(fronts) if len(f) > 2]
    if not big:
        return out
    idx = np.concatenate([fronts[k] for k in big])
    sizes = np.array([len(fronts[k]) for k in big])
    seg = np.repeat(np.arange(len(big)), sizes)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    ends = starts + sizes - 1
    Fc = np.asarray(F, dtype=np.double)[idx]
    n_obj = Fc.shape[1]
    gaps = np.empty_like(Fc)
    for j in range(n_obj):
        order = np.lexsort((Fc[:, j], seg))  # stable within a front, as pymoo's mergesort
        v = Fc[order, j]
        prev = np.empty_like(v)
        prev[1:] = v[:-1]
        prev[starts] = -np.inf
        nxt = np.empty_like(v)
        nxt[:-1] = v[1:]
        nxt[ends] = np.inf
        norm = np.maximum.reduceat(v, starts) - np.minimum.reduceat(v, starts)
        norm[norm == 0] = np.nan
        to_last = (v - prev) / norm[seg]
        to_next = (nxt - v) / norm[seg]
        to_last[np.isnan(to_last)] = 0.0
        to_next[np.isnan(to_next)] = 0.0
        gaps[order, j] = to_last + to_next
    cd = np.sum(gaps, axis=1) / n_obj
    for k, (a, b) in zip(big, zip(starts, ends + 1, strict=True), strict=True):
        out[k] = cd[a:b]
    return out


def _plain(op: Any, base: type[Crossover] | type[Mutation]) -> bool:
    """Whether op runs base's do() and Operator.__call__ unchanged, without a vtype or repair."""
    cls: Any = type(op)
    return (isinstance(op, base) and cls.do is base.do and cls.__call__ is Operator.__call__
            and op.vtype is None and op.repair is None)


class ArrayMating(Mating):
    """pymoo's Mating with its defaults (binary tournament, a two-parent two-child crossover, a
    mutation, no repair, duplicate elimination by distance in X) on arrays.

    The steps of InfillCriterion.do, TournamentSelection, Crossover.do, Mutation.do and
    DefaultDuplicateElimination.do in their order, with their random draws; the numerics are the
    operators' own _do. Any other configuration goes to pymoo's Mating.
    """

    def arrays_apply(self, problem: Any, algorithm: Any) -> bool:
        sel, cx, mut, dup = self.selection, self.crossover, self.mutation, self.eliminate_duplicates
        return (type(sel) is TournamentSelection and sel.pressure == 2
                and sel.func_comp in (binary_tournament, array_binary_tournament)
                and getattr(algorithm, 'tournament_type', None) == 'comp_by_dom_and_crowding'
                and _plain(cx, Crossover) and cx.n_parents == 2 and cx.n_offsprings == 2
                and _plain(mut, Mutation) and type(self.repair) is NoRepair
                and type(dup) is DefaultDuplicateElimination and dup.func is default_attr)

    def do(self, problem, pop, n_offsprings, random_state=None, n_max_iterations=None, **kwargs):
        algorithm = kwargs.get('algorithm')
        if random_state is None or len(pop) == 0 or not self.arrays_apply(problem, algorithm):
            return super().do(problem, pop, n_offsprings, random_state=random_state,
                              n_max_iterations=n_max_iterations, **kwargs)
        X, F, cv, crowding = population_arrays(pop)
        return new_population(self.offspring(problem, X, F, cv, crowding, n_offsprings, random_state,
                                             n_max_iterations, kwargs))

    def offspring(self, problem: Any, X: np.ndarray, F: np.ndarray, cv: np.ndarray, crowding: np.ndarray,
                  n_offsprings: int, random_state: np.random.Generator, n_max_iterations: int | None,
                  kwargs: dict[str, Any]) -> np.ndarray:
        """The offspring's X (up to n_offsprings rows, unique) of a population given as arrays."""
        n_max_iterations = self.n_max_iterations if n_max_iterations is None else n_max_iterations
        off = np.empty((0, problem.n_var))
        n_infills = 0
        while len(off) < n_offsprings:
            new = self._offspring(problem, X, F, cv, crowding, n_offsprings - len(off), random_state, kwargs)
            new = self._unique(new, X, off)
            off = np.concatenate([off, new[:n_offsprings - len(off)]])
            n_infills += 1
            if n_infills >= n_max_iterations:
                break
        return off

    def _offspring(self, problem, X, F, cv, crowding, n_remaining, random_state, kwargs) -> np.ndarray:
        """One round of selection, crossover and mutation: (2 * matings, n_var)."""
        cx, mut = self.crossover, self.mutation
        n_matings = math.ceil(n_remaining / cx.n_offsprings)
        n_random = n_matings * cx.n_parents * self.selection.pressure
        P = random_permutations(math.ceil(n_random / len(X)), len(X), random_state=random_state)[:n_random]
        S = tournament_winners(np.reshape(P, (n_matings * cx.n_parents, 2)), cv, F, crowding, random_state)
        parents = X[np.reshape(S, (n_matings, cx.n_parents)).T]  # (n_parents, n_matings, n_var)
        cross = random_state.random(n_matings) < variable_value(cx.prob, size=n_matings)
        Xp = parents.copy()  # without crossover a mating passes its parents on (n_offsprings == n_parents)
        if np.any(cross):
            Q = cx._do(problem, parents, random_state=random_state, **kwargs)
            Xp[:, cross] = Q[:, cross]
        Xc = Xp.reshape(-1, X.shape[1])
        Xm = mut._do(problem, Xc, random_state=random_state, **kwargs)
        mutate = random_state.random(size=len(Xc)) <= variable_value(mut.prob, size=len(Xc))
        return np.where(mutate[:, None], Xm, Xc)

    def duplicates(self, new: np.ndarray, X: np.ndarray, off: np.ndarray) -> np.ndarray:
        """Which rows of new DefaultDuplicateElimination.do(new, pop, off) removes: those within
        epsilon of an earlier row of new, of a parent or of an offspring so far. pymoo filters in
        three steps; whether a row goes depends on that row's distances alone, so one cdist
        decides alike."""
        close = cdist(new, np.concatenate([new, X, off])) <= self.eliminate_duplicates.epsilon
        n = len(new)
        return np.tril(close[:, :n], k=-1).any(axis=1) | close[:, n:].any(axis=1)

    def _unique(self, new: np.ndarray, X: np.ndarray, off: np.ndarray) -> np.ndarray:
        return new[~self.duplicates(new, X, off)]


def set_evaluated(pop: Population, out: dict[str, Any]) -> None:
    """What Evaluator._eval does with a problem's output: each value to its individual (a copy
    of its row, as Population.set makes), then the keys marked as evaluated."""
    for key, val in out.items():
        if val is None:
            continue
        each = hasattr(val, '__len__') and not isinstance(val, str)
        if each and len(val) != len(pop):
            raise ValueError(f'{key}: {len(val)} values for {len(pop)} individuals')
        if not each:
            vals: Any = [val] * len(pop)
        elif isinstance(val, np.ndarray) and val.ndim > 1:
            vals = [row.copy() for row in val]
        else:
            vals = [v.copy() if isinstance(v, np.ndarray) and not v.flags['OWNDATA'] else v for v in val]
        if hasattr(Individual, key):
            for ind, v in zip(pop, vals, strict=True):
                setattr(ind, key, v)
        else:
            for ind, v in zip(pop, vals, strict=True):
                ind.data[key] = v
    keys = out.keys()
    for ind in pop:
        ind.evaluated.update(keys)


class ArrayEvaluator(Evaluator):
    """pymoo's Evaluator, reading X once and writing each result straight to the individuals."""

    def _eval(self, problem, pop, evaluate_values_of, **kwargs):
        X = np.array([ind._X for ind in pop])
        set_evaluated(pop, problem.evaluate(X, return_values_of=evaluate_values_of, return_as_dictionary=True,
                                            **kwargs))


class ArrayRankAndCrowding(RankAndCrowding):
    """pymoo's NSGA-II survival (RankAndCrowding), reading each individual once.

    pymoo's own split by feasibility reads F, CV and FEAS through every individual's get() (and
    computes CV through its configurable calc_cv) each generation: that cost more than our
    vectorised evaluations. This takes the same steps on arrays: the same survivors in the same
    order, the same rank and crowding, the same random draws (test_nsga_arrays compares the two).
    Only for pymoo's default constraint handling (inequalities, CV = sum of positive G).
    """

    def applies(self, problem: Any) -> bool:
        return problem.n_eq_constr == 0 and problem.has_constraints()

    @property
    def default_crowding(self) -> bool:
        """Whether the crowding is pymoo's default 'cd', which crowding_distances computes."""
        c = self.crowding_func
        return type(c) is FunctionalDiversity and c.function is calc_crowding_distance and not c.filter_out_duplicates

    @default_random_state
    def do(self, problem, pop, *args, n_survive=None, random_state=None, return_indices=False, **kwargs):
        if len(pop) == 0 or return_indices or not self.applies(problem):
            return super().do(problem, pop, *args, n_survive=n_survive, random_state=random_state,
                              return_indices=return_indices, **kwargs)
        fresh = [ind for ind in pop if ind._CV is None]
        if fresh:  # pymoo's calc_cv with its default config, for all at once
            for ind, v in zip(fresh, default_cv(np.array([ind._G for ind in fresh], dtype=float)), strict=True):
                ind._CV = np.array([v])
        cv = np.array([ind._CV[0] for ind in pop], dtype=float)
        F = np.array([ind._F for ind in pop], dtype=float)
        order, rank, crowding = self.select(F, cv, n_survive, random_state)
        self._write(pop, rank, crowding)
        return pop[order]

    def select(self, F: np.ndarray, cv: np.ndarray, n_survive: int | None,
               random_state: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Survival on arrays: (survivors in order, rank, crowding), rank -1 and crowding NaN
        where pymoo would set none. Feasible (CV <= 0) first by rank and crowding, then the
        infeasible by CV, as Survival.do with split_by_feasibility."""
        n_survive = len(cv) if n_survive is None else min(n_survive, len(cv))
        ok = cv <= 0.0
        feas = np.flatnonzero(ok)
        infeas = np.flatnonzero(~ok)
        infeas = infeas[np.argsort(cv[infeas])]
        rank = np.full(len(cv), -1)
        crowding = np.full(len(cv), np.nan)
        kept = np.empty(0, dtype=int)
        if feas.size:
            kept, rank[feas], crowding[feas] = self._fronts(F[feas], min(feas.size, n_survive), random_state)
            kept = feas[kept]
        return np.concatenate([kept, infeas[:n_survive - kept.size]]), rank, crowding

    def _fronts(self, F, n_survive, random_state):
        """RankAndCrowding._do on arrays: (survivors, rank, crowding) of F's rows."""
        survivors: list[int] = []
        rank = np.full(len(F), -1)
        crowding = np.full(len(F), np.nan)
        fronts = self.nds.do(F, n_stop_if_ranked=n_survive)
        # pymoo's 'cd' takes no notice of n_remove: all fronts at once
        cds = crowding_distances(F, fronts) if self.default_crowding else [None] * len(fronts)
        for k, front in enumerate(fronts):
            keep = np.arange(len(front))
            if len(survivors) + len(keep) > n_survive:
                n_remove = len(survivors) + len(front) - n_survive
                cd = self.crowding_func.do(F[front, :], n_remove=n_remove) if cds[k] is None else cds[k]
                keep = randomized_argsort(cd, order='descending', method='numpy', random_state=random_state)[:-n_remove]
            else:
                cd = self.crowding_func.do(F[front, :], n_remove=0) if cds[k] is None else cds[k]
            rank[front] = k
            crowding[front] = cd
            survivors.extend(front[keep])
        return np.array(survivors, dtype=int), rank, crowding

    @staticmethod
    def _write(pop: Population, rank: np.ndarray, crowding: np.ndarray) -> None:
        """What RankAndCrowding._do sets on the members of the fronts it ranked (Individual.set
        of keys that are not attributes: data)."""
        for i in np.flatnonzero(rank >= 0):
            pop[i].data['rank'] = int(rank[i])
            pop[i].data['crowding'] = crowding[i]

    def _do(self, problem, pop, *args, random_state=None, n_survive=None, **kwargs):
        survivors, rank, crowding = self._fronts(np.array([ind._F for ind in pop], dtype=float), n_survive,
                                                 random_state)
        self._write(pop, rank, crowding)
        return pop[survivors]


def evaluate_arrays(problem: Any, X: np.ndarray, **kwargs: Any) -> tuple[np.ndarray, np.ndarray]:
    """F and G of the rows of X, as ArrayEvaluator asks the problem for them."""
    out = problem.evaluate(X, return_values_of=['F', 'G', 'H'], return_as_dictionary=True, **kwargs)
    return np.asarray(out['F'], dtype=float), np.asarray(out['G'], dtype=float)


def seeded_survivors(problem: Any, X: np.ndarray, n_survive: int, random_state: np.random.Generator) -> Population:
    """An evaluated population of the rows of X that NSGA-II's survival keeps, the same as
    ArrayRankAndCrowding().do(problem, evaluated Population(X)), making individuals only for those."""
    survival = ArrayRankAndCrowding()
    if not survival.applies(problem):
        pop = new_population(X)
        ArrayEvaluator().eval(problem, pop)
        return survival.do(problem, pop, n_survive=n_survive, random_state=random_state)
    out = problem.evaluate(X, return_values_of=['F', 'G', 'H'], return_as_dictionary=True)
    F = np.asarray(out['F'], dtype=float)
    cv = default_cv(np.asarray(out['G'], dtype=float))
    order, rank, crowding = survival.select(F, cv, n_survive, random_state)
    pop = new_population(X[order])
    set_evaluated(pop, {k: v[order] if isinstance(v, np.ndarray) else v for k, v in out.items()})
    for ind, v in zip(pop, cv[order], strict=True):
        ind._CV = np.array([v])
    survival._write(pop, rank[order], crowding[order])
    return pop


@dataclass(frozen=True)
class Generation:
    """An NSGA-II population after a generation, as arrays in pymoo's order of its individuals;
    rank -1 and crowding NaN where survival set none (the infeasible members)."""

    X: np.ndarray
    F: np.ndarray
    G: np.ndarray
    cv: np.ndarray
    rank: np.ndarray
    crowding: np.ndarray
    n_gen: int  # generations so far, the initial one included
    n_eval: int  # evaluations counted as pymoo's Evaluator counts them

    @property
    def feasible(self) -> bool:
        return bool((self.cv <= 0.0).any())

    def optimum(self) -> np.ndarray:
        """Indices of what NSGA2 sets as its optimum: the rank-0 members, else the least
        infeasible one."""
        if not self.feasible:
            return np.array([int(np.argmin(self.cv))])
        return np.flatnonzero(self.rank == 0)


class ArrayNSGA2(NSGA2):
    """pymoo's NSGA2 with the array survival, tournament, mating and evaluator above."""

    mating: Mating

    def __init__(self, pop_size: int = 100, **kwargs: Any):
        kwargs.setdefault('selection', TournamentSelection(func_comp=array_binary_tournament))
        kwargs.setdefault('survival', ArrayRankAndCrowding())
        kwargs.setdefault('evaluator', ArrayEvaluator())
        super().__init__(pop_size=pop_size, **kwargs)
        m = self.mating
        if type(m) is Mating:
            self.mating = ArrayMating(m.selection, m.crossover, m.mutation, repair=m.repair,
                                      eliminate_duplicates=m.eliminate_duplicates,
                                      n_max_iterations=m.n_max_iterations)

    def runs_on_arrays(self, problem: Any) -> bool:
        """Whether generations() applies: this class's own survival, mating and evaluator with
        the defaults that the array steps repeat, nothing that watches the individuals
        (callback, archive, history), and a termination by generations alone."""
        ev = self.evaluator
        return (type(self.survival) is ArrayRankAndCrowding and self.survival.applies(problem)
                and self.survival.default_crowding
                and type(self.mating) is ArrayMating and self.mating.arrays_apply(problem, self)
                and type(ev) is ArrayEvaluator and ev.skip_already_evaluated and ev.callback is None
                and list(ev.evaluate_values_of) == ['F', 'G', 'H']
                and type(self.callback) is Callback and self.archive is None and not self.save_history
                and type(self.termination) is MaximumGenerationTermination
                and type(self.repair) is NoRepair)

    def generations(self, problem: Any) -> Iterator[Generation]:
        """The run that next() would make after setup(problem, ...), generation by generation,
        without Individual objects: the same steps on arrays, the same random draws in the same
        order, so the same populations (test_nsga_arrays compares). Only where runs_on_arrays.

        pymoo's steps: the initial population (the sampling, duplicates removed, evaluated where
        it is not) goes through survival keeping all; then each generation mates, evaluates the
        offspring, merges them after the population and keeps pop_size by survival. A mating that
        yields no offspring ends the run after a last survival of the population alone.
        """
        rs = self.random_state
        kwargs = dict(algorithm=self)
        mating, survival = self.mating, self.survival
        assert isinstance(mating, ArrayMating) and isinstance(survival, ArrayRankAndCrowding)
        start = self.initialization.sampling
        if isinstance(start, Population):
            X = np.array([ind._X for ind in start], dtype=float)
            done = np.array([len(ind.evaluated) > 0 for ind in start], dtype=bool)
        else:
            X = np.asarray(start(problem, self.pop_size, random_state=rs, **kwargs).get('X'), dtype=float)
            done = np.zeros(len(X), dtype=bool)
        none = np.empty((0, problem.n_var))
        keep = ~mating.duplicates(X, none, none)  # Initialization's elimination: within the sampling
        X, done = X[keep], done[keep]
        F = np.empty((len(X), problem.n_obj))
        G = np.empty((len(X), problem.n_ieq_constr))
        cv = np.empty(len(X))
        if done.any():
            members = [ind for ind, k in zip(start, keep, strict=True) if k]
            kept = [ind for ind, d in zip(members, done, strict=True) if d]
            F[done] = [ind._F for ind in kept]
            G[done] = [ind._G for ind in kept]
            cv[done] = [ind.CV[0] for ind in kept]
        n_eval = int((~done).sum())
        if n_eval:
            F[~done], G[~done] = evaluate_arrays(problem, X[~done], **kwargs)
            cv[~done] = default_cv(G[~done])
        n_survive = len(X)
        n_gen = 0
        while True:
            order, rank, crowding = survival.select(F, cv, n_survive, rs)
            X, F, G, cv = X[order], F[order], G[order], cv[order]
            n_gen += 1
            gen = Generation(X=X, F=F, G=G, cv=cv, rank=rank[order], crowding=crowding[order], n_gen=n_gen,
                             n_eval=n_eval)
            yield gen
            if n_gen >= self.termination.n_max_gen:
                return
            off = mating.offspring(problem, X, F, cv, gen.crowding, self.n_offsprings, rs, None, kwargs)
            n_survive = self.pop_size
            if len(off) == 0:  # pymoo forces termination: a last survival of the population alone
                order, rank, crowding = survival.select(F, cv, n_survive, rs)
                yield Generation(X=X[order], F=F[order], G=G[order], cv=cv[order], rank=rank[order],
                                 crowding=crowding[order], n_gen=n_gen + 1, n_eval=n_eval)
                return
            Fo, Go = evaluate_arrays(problem, off, **kwargs)
            n_eval += len(off)
            X, F, G = np.concatenate([X, off]), np.concatenate([F, Fo]), np.concatenate([G, Go])
            cv = np.concatenate([cv, default_cv(Go)])

    def _set_optimum(self, **kwargs):
        """NSGA2's: the rank-0 members, or the least infeasible one if none is feasible."""
        pop = self.pop
        if not any(ind.FEAS[0] for ind in pop):
            self.opt = pop[[int(np.argmin([ind.CV[0] for ind in pop]))]]
        else:
            self.opt = pop[np.array([ind.data.get('rank') == 0 for ind in pop], dtype=bool)]
