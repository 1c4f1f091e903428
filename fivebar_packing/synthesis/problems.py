"""The two synthesis stages (Section 2.3): objectives, constraints and NSGA-II runs.

Stage 1, trajectory realisation: variables (xA, yA) mm; f1 = largest |dtheta1| between adjacent
points, f2 = L1 + L2; constraints: at most 4 reversals of theta1 and yA - L1 > 60 mm.
Stage 2, compensation: variables (L3, L6, alpha, beta); f1 = largest |dtheta5|,
f2 = L3 + L4 + L5 + L6; constraints: at most 4 reversals of theta5 and Eq. 21 (B-D-E closes).

Constraints go to pymoo as inequality values G <= 0 (no big-M penalty), so NSGA-II's
constrained domination ranks infeasible candidates by their violation.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymoo.algorithms.moo.nsga2 import NSGA2
from pymoo.core.evaluator import Evaluator
from pymoo.core.population import Population
from pymoo.core.problem import Problem
from pymoo.operators.sampling.rnd import FloatRandomSampling
from pymoo.operators.survival.rank_and_crowding import RankAndCrowding
from pymoo.termination import get_termination

from ..linkage.kinematics import count_reversals, dyad_branches, max_step
from ..linkage.path import DesiredPath, same_as_next
from .nsga_arrays import ArrayNSGA2, seeded_survivors

# Smallest crank or pivot-to-path distance (mm) that is still a mechanism.
MIN_LINK_MM = 1.0
STAGE1_VARS = ('xA', 'yA')
STAGE2_VARS = ('L3', 'L6', 'alpha', 'beta')


class SynthesisError(RuntimeError):
    """The problem has no usable solution; the message names the cause."""


@dataclass(frozen=True)
class SynthesisSettings:
    """Optimiser and constraint settings of both stages (the paper's values by default)."""

    pop_size: int = 100
    n_gen: int = 100  # the fronts hardly move after 100 generations (bench: 100 vs 200)
    seed: int = 1
    oversample: int = 20  # the start population is the best 1/oversample of a Latin hypercube
    max_reversals: int = 4
    crank_clearance_mm: float = 60.0  # Eq. 16: yA - L1 > clearance
    # Eq. 21 keeps B-D-E off its stretched and folded poses; this is the least distance (mm) of
    # |BE| from those limits, so that the loop keeps one assembly mode and some transmission.
    be_margin_mm: float = 2.0
    # Beyond the paper: a limit on how unevenly the cranks may turn, as the standard deviation of
    # angular velocity (rad/s at a 12 s double cycle) of a quick proxy profile (see
    # velocity_std_proxy). The paper's objectives (largest step, link length) cannot see it, and
    # their Pareto front is full of mechanisms whose crank FE turns in fits. None: no limit.
    # The default is the paper's GRA-C figure (Table 9), so the selection is never worse.
    vel_std_limit: float | None = 0.91
    stage1_lower: tuple[float, float] = (0.0, 0.0)  # Eq. 14
    stage1_upper: tuple[float, float] = (1000.0, 1000.0)
    stage2_lower: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # Eq. 19
    stage2_upper: tuple[float, float, float, float] = (1000.0, 1000.0, float(np.pi), float(np.pi))

    def __post_init__(self) -> None:
        if self.pop_size < 4:
            raise ValueError(f'population {self.pop_size} is too small (at least 4)')
        if self.n_gen < 1:
            raise ValueError(f'generations must be at least 1, got {self.n_gen}')
        if self.oversample < 1:
            raise ValueError(f'oversample must be at least 1, got {self.oversample}')
        if not 0 <= self.seed < 2**32:
            raise ValueError(f'seed must lie in 0..2**32-1, got {self.seed}')


def _best_branch(cv: np.ndarray, f1: np.ndarray) -> np.ndarray:
    """Index 0/1 of the better of two assembly branches: feasible first, then smaller f1."""
    key = np.where(cv > 0, 1e6 + cv, f1)
    return np.argmin(key, axis=0)


def _violation(g: np.ndarray) -> np.ndarray:
    return np.clip(g, 0.0, None).sum(axis=-1)


@dataclass(frozen=True)
class Stage1Eval:
    """Stage-1 evaluation of a population of frame pivots A."""

    x: np.ndarray  # (pop, 2) xA, yA
    L1: np.ndarray
    L2: np.ndarray
    theta1: np.ndarray  # (pop, n)
    branch: np.ndarray  # (pop,) +/-1
    reversals: np.ndarray
    F: np.ndarray  # (pop, 2)
    G: np.ndarray  # (pop, 3) <= 0 when feasible


def evaluate_stage1(
    path: DesiredPath, x: np.ndarray, settings: SynthesisSettings = SynthesisSettings(), branch: int | None = None
) -> Stage1Eval:
    """Objectives and constraints of stage 1 for pivots x (pop, 2).

    branch None tries both mirror assemblies of crank AB and keeps the better per candidate.
    """
    x = np.atleast_2d(np.asarray(x, dtype=float))
    pop = x.shape[0]
    branches = (1, -1) if branch is None else (branch,)
    nb = len(branches)
    sol = dyad_branches(x[:, 0], x[:, 1], path.xy[:, 0], path.xy[:, 1], same_as_next(path), np.array(branches))
    # every branch's rows at once: (nb * pop, n)
    theta = sol.theta.reshape(nb * pop, -1)
    rev = count_reversals(theta).reshape(nb, pop)
    f1 = max_step(theta).reshape(nb, pop)
    length = sol.crank + sol.coupler
    g_clear = settings.crank_clearance_mm - (x[:, 1] - sol.crank)
    g_link = MIN_LINK_MM - np.minimum(sol.crank, sol.reach_min)
    G = np.stack([np.column_stack([rev[k] - settings.max_reversals, g_clear, g_link]).astype(float)
                  for k in range(nb)])
    pick = _best_branch(_violation(G), f1)
    rows = np.arange(pop)
    return Stage1Eval(
        x=x,
        L1=sol.crank,
        L2=sol.coupler,
        theta1=sol.theta[pick, rows],
        branch=np.asarray(branches, dtype=int)[pick],
        reversals=rev[pick, rows],
        F=np.column_stack([f1[pick, rows], length]),
        G=G[pick, rows],
    )


@dataclass(frozen=True)
class Stage1Choice:
    """The stage-1 mechanism that stage 2 builds on: A, L1, L2 and the crank AB motion."""

    xA: float
    yA: float
    L1: float
    L2: float
    theta1: np.ndarray  # (n,)
    branch: int

    @classmethod
    def from_eval(cls, ev: Stage1Eval, i: int) -> Stage1Choice:
        return cls(
            xA=float(ev.x[i, 0]), yA=float(ev.x[i, 1]), L1=float(ev.L1[i]), L2=float(ev.L2[i]),
            theta1=ev.theta1[i].copy(), branch=int(ev.branch[i]),
        )

    @property
    def A(self) -> np.ndarray:
        return np.array([self.xA, self.yA])


@dataclass(frozen=True)
class Stage2Eval:
    """Stage-2 evaluation of a population of (L3, L6, alpha, beta)."""

    x: np.ndarray  # (pop, 4)
    L4: np.ndarray
    L5: np.ndarray
    theta5: np.ndarray  # (pop, n)
    branch: np.ndarray
    reversals: np.ndarray
    assembly: np.ndarray  # (pop,) side of D relative to B->E at the first point
    be_margin: np.ndarray  # (pop,) mm, smallest distance of |BE| from the singular limits
    F: np.ndarray
    G: np.ndarray  # (pop, 6)


def evaluate_stage2(
    path: DesiredPath, s1: Stage1Choice, x: np.ndarray, settings: SynthesisSettings = SynthesisSettings(),
    branch: int | None = None,
) -> Stage2Eval:
    """Objectives and constraints of stage 2 (Eqs. 8-12, 18, 20, 21) for x (pop, 4)."""
    x = np.atleast_2d(np.asarray(x, dtype=float))
    pop = x.shape[0]
    L3, L6, alpha, beta = x.T
    A = s1.A
    # Coordinates apart ((pop, n) arrays of x and of y): the same operations as on (..., 2) pairs.
    Bx = A[0] + s1.L1 * np.cos(s1.theta1)  # (n,)
    By = A[1] + s1.L1 * np.sin(s1.theta1)
    theta2 = np.arctan2(path.xy[:, 1] - By, path.xy[:, 0] - Bx)
    # Eq. 8: D on the ternary link BCD, at angle beta from BC.
    ang = theta2[None, :] + beta[:, None]
    Dx = Bx[None] + L3[:, None] * np.cos(ang)
    Dy = By[None] + L3[:, None] * np.sin(ang)
    Fx = A[0] + L6 * np.cos(alpha)
    Fy = A[1] + L6 * np.sin(alpha)
    branches = (1, -1) if branch is None else (branch,)
    nb = len(branches)
    sol = dyad_branches(Fx, Fy, Dx, Dy, same_as_next(path), np.array(branches))
    theta = sol.theta  # (nb, pop, n)
    L4, L5 = sol.coupler, sol.crank
    bex = Fx[None, :, None] + L5[None, :, None] * np.cos(theta) - Bx
    bey = Fy[None, :, None] + L5[None, :, None] * np.sin(theta) - By
    dist = np.hypot(bex, bey)
    rows5 = theta.reshape(nb * pop, -1)
    rev = count_reversals(rows5).reshape(nb, pop)
    hi = L3 + L4
    lo = np.abs(L3 - L4)
    # Eq. 21, in mm rather than mm^2: |BE| strictly between |L3 - L4| and L3 + L4.
    g_hi = dist.max(axis=-1) - hi
    g_lo = lo - dist.min(axis=-1)
    # D must stay on one side of B->E at every point: a change of side means the loop went
    # through a singular pose between two points, which Eq. 21 at the points cannot see.
    cross = bex * (Dy - By[None]) - bey * (Dx - Bx[None])
    side = np.sign(cross)
    side_changes = (side != side[..., :1]).sum(axis=-1)
    smooth = (velocity_std_proxy(s1.theta1, rows5).reshape(nb, pop) - settings.vel_std_limit
              if settings.vel_std_limit is not None else np.zeros((nb, pop)))
    G = np.stack(np.broadcast_arrays(
        rev - settings.max_reversals,
        g_hi + settings.be_margin_mm,
        g_lo + settings.be_margin_mm,
        side_changes.astype(float),
        MIN_LINK_MM - np.minimum(L5, sol.reach_min),
        smooth,
    ), axis=-1).astype(float)
    f1 = max_step(rows5).reshape(nb, pop)
    pick = _best_branch(_violation(G), f1)
    rows = np.arange(pop)
    return Stage2Eval(
        x=x, L4=L4, L5=L5, theta5=theta[pick, rows], branch=np.asarray(branches, dtype=int)[pick],
        reversals=rev[pick, rows], assembly=np.where(cross[pick, rows, 0] >= 0, 1, -1),
        be_margin=np.minimum(-g_hi, -g_lo)[pick, rows],
        F=np.column_stack([f1[pick, rows], L3 + L4 + L5 + L6]), G=G[pick, rows],
    )


def velocity_std_proxy(theta1: np.ndarray, theta5: np.ndarray, cycle_s: float = 12.0) -> np.ndarray:
    """Angular-velocity standard deviation of both cranks, the larger of the two, per candidate.

    A quick stand-in for the fitted profile: each step between points takes a time in
    proportion to the joint-space step, and the crank moves at constant speed within it.
    theta1: (n,) or (pop, n); theta5: (pop, n). The fitted profile is smoother still (its
    timing is optimised), so this errs on the safe side.
    """
    d1 = np.broadcast_to(np.diff(theta1, axis=-1), (*theta5.shape[:-1], theta5.shape[-1] - 1))
    d5 = np.diff(theta5, axis=-1)
    s = np.sqrt(d1**2 + d5**2)
    total = s.sum(axis=-1, keepdims=True)
    h = cycle_s * s / np.where(total > 0, total, 1.0)
    out = np.zeros(theta5.shape[:-1])
    for d in (d1, d5):
        with np.errstate(divide='ignore', invalid='ignore'):
            v = np.where(h > 0, d / h, 0.0)
        mean = d.sum(axis=-1, keepdims=True) / cycle_s
        var = (h * (v - mean) ** 2).sum(axis=-1) / cycle_s
        out = np.maximum(out, np.sqrt(var))
    return out


class Stage1Problem(Problem):
    """Stage 1 as a vectorised pymoo problem (the whole population in one call)."""

    def __init__(self, path: DesiredPath, settings: SynthesisSettings):
        super().__init__(n_var=2, n_obj=2, n_ieq_constr=3,
                         xl=np.array(settings.stage1_lower), xu=np.array(settings.stage1_upper))
        self.path = path
        self.settings = settings

    def _evaluate(self, x, out, *args, **kwargs):
        ev = evaluate_stage1(self.path, x, self.settings)
        out['F'] = ev.F
        out['G'] = ev.G


class Stage2Problem(Problem):
    """Stage 2 as a vectorised pymoo problem, on top of the chosen stage-1 mechanism."""

    def __init__(self, path: DesiredPath, s1: Stage1Choice, settings: SynthesisSettings):
        super().__init__(n_var=4, n_obj=2, n_ieq_constr=6,
                         xl=np.array(settings.stage2_lower), xu=np.array(settings.stage2_upper))
        self.path = path
        self.s1 = s1
        self.settings = settings

    def _evaluate(self, x, out, *args, **kwargs):
        ev = evaluate_stage2(self.path, self.s1, x, self.settings)
        out['F'] = ev.F
        out['G'] = ev.G


ProgressFn = Callable[[str, int, int], None]


@dataclass(frozen=True)
class Front:
    """Feasible non-dominated solutions of one stage, sorted by f1."""

    X: np.ndarray
    F: np.ndarray
    n_evals: int
    history_best: list[tuple[float, float]] = field(default_factory=list)


def seeded_start(problem: Problem, settings: SynthesisSettings, stock: bool = False) -> Population:
    """Initial population: the best pop_size of a Latin hypercube of oversample x pop_size points.

    The stage-2 landscape has narrow basins of small, smooth mechanisms that a plain random start
    of 100 often misses; a vectorised evaluation of a few thousand candidates costs a few
    milliseconds and finds them far more reliably. Ranked by NSGA-II's own survival
    (constrained domination, then crowding). stock: pymoo's own evaluator and survival, which
    give the same population more slowly (for comparisons).
    """
    n = settings.pop_size * settings.oversample
    rng = np.random.default_rng(settings.seed)
    # Latin hypercube: one stratum per sample in every variable, strata shuffled independently.
    u = (rng.permuted(np.tile(np.arange(n), (problem.n_var, 1)), axis=1).T + rng.random((n, problem.n_var))) / n
    X = problem.xl + u * (problem.xu - problem.xl)
    if not stock:  # the same population, with individuals only for the survivors
        return seeded_survivors(problem, X, settings.pop_size, rng)
    pop = Population.new(X=X)
    Evaluator().eval(problem, pop)
    return RankAndCrowding().do(problem, pop, n_survive=settings.pop_size, random_state=rng)


def _has_feasible(pop: Population) -> bool:
    return any(ind._CV is not None and ind._CV[0] <= 0.0 for ind in pop)


def run_nsga2(problem: Problem, settings: SynthesisSettings, stage: str, progress: ProgressFn | None = None,
              until_feasible: bool = False, stock: bool = False) -> Front:
    """Run NSGA-II generation by generation (so progress can be reported) and return its front.

    until_feasible: stop after the first generation that holds a feasible candidate (for a
    screen that only asks whether there is one: NSGA-II's survival keeps feasible candidates
    before infeasible ones, so once there is one there is one at the last generation too).
    stock: pymoo's own NSGA2 throughout (the same front, more slowly: for comparisons); else
    ArrayNSGA2, run generation by generation on arrays (ArrayNSGA2.generations) where its
    configuration allows, else through its own next().
    """
    start = seeded_start(problem, settings, stock) if settings.oversample > 1 else FloatRandomSampling()
    nsga2 = NSGA2 if stock else ArrayNSGA2
    algorithm = nsga2(pop_size=settings.pop_size, sampling=start, eliminate_duplicates=True)
    algorithm.setup(problem, termination=get_termination('n_gen', settings.n_gen), seed=settings.seed, verbose=False)
    if isinstance(algorithm, ArrayNSGA2) and algorithm.runs_on_arrays(problem):
        gen = None
        for gen in algorithm.generations(problem):
            if progress is not None:
                progress(stage, gen.n_gen, settings.n_gen)
            if until_feasible and gen.feasible:
                break
        assert gen is not None
        opt = gen.optimum() if gen.feasible else np.empty(0, dtype=int)  # Algorithm.result: none if infeasible
        return _front(stage, gen.X[opt], gen.F[opt], gen.cv[opt], gen.n_eval)
    while algorithm.has_next():
        algorithm.next()
        if progress is not None:
            progress(stage, int(algorithm.n_gen - 1), settings.n_gen)
        if until_feasible and _has_feasible(algorithm.pop):
            break
    res = algorithm.result()
    opt = res.opt
    if opt is None or len(opt) == 0:
        raise SynthesisError(f'{stage}: no feasible mechanism found')
    return _front(stage, np.asarray(opt.get('X'), dtype=float), np.asarray(opt.get('F'), dtype=float),
                  np.asarray(opt.get('CV'), dtype=float).reshape(-1), int(algorithm.evaluator.n_eval))


def _front(stage: str, X: np.ndarray, F: np.ndarray, CV: np.ndarray, n_evals: int) -> Front:
    """The feasible members of an NSGA-II optimum, repeats dropped, ordered along the front."""
    if len(X) == 0:
        raise SynthesisError(f'{stage}: no feasible mechanism found')
    keep = CV <= 0
    if not keep.any():
        best = float(CV.min())
        raise SynthesisError(f'{stage}: no feasible mechanism found (smallest constraint violation {best:.3g})')
    X, F = X[keep], F[keep]
    # Drop repeated objective vectors, then order along the front.
    _, uniq = np.unique(np.round(F, 12), axis=0, return_index=True)
    X, F = X[np.sort(uniq)], F[np.sort(uniq)]
    order = np.lexsort((F[:, 1], F[:, 0]))
    return Front(X=X[order], F=F[order], n_evals=n_evals)
