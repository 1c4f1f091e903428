"""The whole synthesis: stage 1, GRA-C, stage 2, GRA-C, crank profiles, verification, result.json."""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import signal
from collections.abc import Callable, Hashable, Iterator
from dataclasses import asdict, dataclass, field, replace
from itertools import islice
from typing import Any

import numpy as np

from ..linkage.dynamics import SingularPoseError
from ..linkage.kinematics import Mechanism
from ..linkage.path import DesiredPath
from ..motion import splines
from ..motion.fit import CrankProfile, fit_profile, mechanism_angles, one_blas_thread
from ..motion.trajectory import LimitError
from .problems import (
    STAGE1_VARS,
    STAGE2_VARS,
    Front,
    ProgressFn,
    Stage1Choice,
    Stage1Problem,
    Stage2Problem,
    SynthesisError,
    SynthesisSettings,
    evaluate_stage1,
    evaluate_stage2,
    run_nsga2,
)
from .requirements import Requirements, requirement_checks, requirement_failures, verify
from .selection import SELECTIONS, GraCResult, gra_c

# A mechanism's time-optimal double cycle (s, dwells included) from its branches (crank AB,
# crank FE): given by the caller, which knows the cell's caps, dwells and servo (cell/state.py
# CycleTimer). It raises LimitError or SingularPoseError where no timing within the limits exists.
CycleTimeFn = Callable[[Mechanism, int, int], float]
TIMING_ERRORS = (LimitError, SingularPoseError, ValueError, ArithmeticError, np.linalg.LinAlgError)


@dataclass(frozen=True)
class StageResult:
    front: Front
    gra: GraCResult
    selected: int = -1  # index into the front; GRA-C's pick unless the requirements moved it

    @property
    def pick(self) -> int:
        return self.selected if self.selected >= 0 else self.gra.best


@dataclass(frozen=True)
class SynthesisResult:
    path: DesiredPath
    mechanism: Mechanism
    branch_ab: int
    branch_fe: int
    stage1: StageResult | None
    stage2: StageResult | None
    profile: CrankProfile
    metrics: dict[str, Any]
    synthesis: SynthesisSettings | None
    profile_settings: splines.ProfileSettings


def _stage(front: Front, stage: str) -> StageResult:
    if front.F.shape[0] == 0:
        raise SynthesisError(f'{stage}: empty Pareto front')
    return StageResult(front=front, gra=gra_c(front.X, front.F))


class InfeasibleLayoutError(SynthesisError):
    """Stage 1 found pivots for the path, but no mechanism built on them meets the synthesis
    constraints: the layout is valid input that this linkage cannot serve (exit 3, not 2)."""


def _mechanism(s1: Stage1Choice, x2: np.ndarray, ev2: Any, j: int) -> Mechanism:
    L3, L6, alpha, beta = (float(v) for v in x2)
    return Mechanism(xA=s1.xA, yA=s1.yA, L1=s1.L1, L2=s1.L2, L3=L3, L4=float(ev2.L4[j]), L5=float(ev2.L5[j]),
                     L6=L6, alpha=alpha, beta=beta, assembly=int(ev2.assembly[j]))


def _screen_job(path: DesiredPath, s1: Stage1Choice, synth: SynthesisSettings, req: Requirements) -> bool:
    """Whether a short stage 2 on top of s1 finds any feasible mechanism (the smoothness limit
    included). It stops at the first feasible generation: the answer is the same."""
    short = replace(synth, pop_size=req.screen_pop, n_gen=req.screen_gens)
    try:
        run_nsga2(Stage2Problem(path, s1, short), short, 'screen', until_feasible=True)
    except SynthesisError:
        return False
    return True


def _stage2_job(path: DesiredPath, s1: Stage1Choice, synth: SynthesisSettings) -> Front | str:
    """The full stage 2 on top of s1: its front, or why there is none."""
    try:
        return run_nsga2(Stage2Problem(path, s1, synth), synth, 'stage2')
    except SynthesisError as exc:
        return str(exc)


def _time_job(timing: tuple[CycleTimeFn, int, int], mech: Mechanism) -> float | str:
    """The time-optimal double cycle of one mechanism (s), or why it has none."""
    cycle_time, branch_ab, branch_fe = timing
    try:
        return float(cycle_time(mech, branch_ab, branch_fe))
    except TIMING_ERRORS as exc:
        return f'no timing within the limits ({type(exc).__name__}: {exc})'


def _fit_job(path: DesiredPath, mech: Mechanism, theta1: np.ndarray, theta5: np.ndarray,
             profile_settings: splines.ProfileSettings, req: Requirements,
             timing: tuple[CycleTimeFn, int, int] | None = None) -> tuple[Any, Any, list[str], float | str | None]:
    """The crank profile of one candidate, verified: (profile, metrics, unmet requirements, cycle);
    (None, None, [why], None) for a degenerate candidate. cycle: with timing, the time-optimal
    double cycle (s) of a candidate that meets the requirements, or why it has none; else None."""
    try:
        cp = fit_profile(path, mech, theta1, theta5, profile_settings)
    except (np.linalg.LinAlgError, ValueError) as exc:
        return None, None, [f'no crank profile could be fitted ({exc})'], None
    metrics = verify(path, mech, cp)
    fails = requirement_failures(metrics, req)
    return cp, metrics, fails, _time_job(timing, mech) if timing is not None and not fails else None


def default_workers() -> int:
    """Processes for the independent parts of a synthesis: FIVEBAR_SYNTH_WORKERS, else up to two
    (1: all in this process)."""
    env = os.environ.get('FIVEBAR_SYNTH_WORKERS', '').strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(f'FIVEBAR_SYNTH_WORKERS must be an integer, got {env!r}') from None
        if n < 1:
            raise ValueError(f'FIVEBAR_SYNTH_WORKERS must be at least 1, got {n}')
        return n
    return max(1, min(2, len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count() or 1))


def _pool_worker_signals() -> None:
    """A pool worker ends quietly when the pool ends it (SIGTERM; a forked worker would inherit
    a cancel handler of its parent's) and leaves Ctrl-C to its parent, which ends the pool."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class _Jobs:
    """Results of pure functions by key: computed ahead in worker processes where there is a
    pool, else here when asked. Every result is a function of its arguments alone, so a run with
    workers gives what a run without gives, to the bit; the pool only computes some of them
    before they are needed, in the order asked for (and some that are never needed).

    A multiprocessing pool rather than concurrent.futures: once the result is known, the
    workers still busy with speculative work are terminated instead of waited for (which
    concurrent.futures offers only from Python 3.14).
    """

    def __init__(self, workers: int):
        """Keys name the job with every setting it depends on (a second synthesis without the
        smoothness limit reuses the pool)."""
        self.pool: Any = None
        if workers > 1 and 'fork' in mp.get_all_start_methods():
            # fork: nothing to import again. The jobs touch no lock another thread of this
            # process may hold (no output, no logging); a fork server or spawn would import
            # the package again in every worker (a second of CPU each) and re-run __main__.
            self.pool = mp.get_context('fork').Pool(workers, initializer=_pool_worker_signals)
        self.pending: dict[Hashable, Any] = {}

    def ahead(self, key: Hashable, fn: Callable[..., Any], *args: Any) -> None:
        if self.pool is not None and key not in self.pending:
            self.pending[key] = self.pool.apply_async(fn, args)

    def result(self, key: Hashable, fn: Callable[..., Any], *args: Any, idle: Callable[[], None] | None = None) -> Any:
        """fn(*args), from the pool where it was asked for ahead; idle() is called while waiting."""
        job = self.pending.pop(key, None)
        if job is None:
            return fn(*args)
        while not job.ready():  # in steps, so that a signal (a cancel) is handled at once
            if idle is not None:
                idle()
            job.wait(0.05)
        return job.get()

    def ready(self, key: Hashable) -> Any:
        """The result asked for ahead, if it is there already (it stays there), else None."""
        job = self.pending.get(key)
        return job.get() if job is not None and job.ready() else None

    def drop(self, key: Hashable) -> None:
        """Forget a result that is not needed (a queued job still runs, unless the pool ends first)."""
        self.pending.pop(key, None)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.terminate()
            self.pool.join()
            self.pool = None


@dataclass(frozen=True)
class _Stage2Plan:
    """A stage-2 front and the candidates whose profiles are fitted, in G-C order."""

    stage: StageResult
    ev2: Any
    order: list[int]
    mechs: dict[int, Mechanism]


def _plan(path: DesiredPath, s1: Stage1Choice, front2: Front, synth: SynthesisSettings,
          req: Requirements) -> _Stage2Plan:
    st2 = _stage(front2, 'stage2')
    ev2 = evaluate_stage2(path, s1, front2.X, synth)
    order = [int(j) for j in st2.gra.ranking[:max(1, req.stage2_tries)]]
    return _Stage2Plan(stage=st2, ev2=ev2, order=order, mechs={j: _mechanism(s1, front2.X[j], ev2, j) for j in order})


@dataclass(frozen=True)
class _Timer:
    """How the candidates that meet the requirements are timed ('fastest'): fn, in the fit jobs
    (on the pool, where fn can be pickled) or here after them."""

    fn: CycleTimeFn
    in_jobs: bool

    @classmethod
    def make(cls, fn: CycleTimeFn | None, jobs: _Jobs) -> _Timer | None:
        if fn is None:
            return None
        try:
            pickle.dumps(fn)
        except (pickle.PicklingError, TypeError, AttributeError):  # a closure or lambda: timed here
            return cls(fn, in_jobs=jobs.pool is None)
        return cls(fn, in_jobs=True)


def _timing(s1: Stage1Choice, plan: _Stage2Plan, j: int, timer: _Timer) -> tuple[CycleTimeFn, int, int]:
    return timer.fn, s1.branch, int(plan.ev2.branch[j])


def _fit_args(path: DesiredPath, s1: Stage1Choice, plan: _Stage2Plan, j: int,
              profile_settings: splines.ProfileSettings, req: Requirements,
              timer: _Timer | None = None) -> tuple[Any, ...]:
    timing = _timing(s1, plan, j, timer) if timer is not None and timer.in_jobs else None
    return (path, plan.mechs[j], s1.theta1, plan.ev2.theta5[j], profile_settings, req, timing)


@dataclass
class _Pivot:
    """A stage-1 pivot being tried: its stage-2 plan and the candidates fitted so far."""

    index: int
    s1: Stage1Choice
    plan: _Stage2Plan
    tried: list[dict[str, Any]]
    best: dict[str, Any] | None = None
    fitted: dict[int, dict[str, Any]] = field(default_factory=dict)  # every fitted candidate, as best

    @property
    def met(self) -> bool:
        return self.best is not None and not self.best['failures']


def _start_pivot(path: DesiredPath, s1: Stage1Choice, i: int, synth: SynthesisSettings,
                 profile_settings: splines.ProfileSettings, req: Requirements,
                 progress: ProgressFn | None, jobs: _Jobs, timer: _Timer | None) -> _Pivot:
    """Stage 2 on top of s1 (SynthesisError where it finds nothing feasible); its first fits ahead."""
    front2 = jobs.result(('stage2', i, synth), _stage2_job, path, s1, synth)
    if isinstance(front2, str):
        raise SynthesisError(front2)
    if progress is not None:
        progress('stage2', synth.n_gen, synth.n_gen)
    plan = _plan(path, s1, front2, synth, req)
    for j in plan.order[:max(1, req.stage2_first_tries)]:  # in the order they are needed
        jobs.ahead(('fit', i, j, synth), _fit_job, *_fit_args(path, s1, plan, j, profile_settings, req, timer))
    return _Pivot(index=i, s1=s1, plan=plan, tried=[])


def _fit_candidates(pv: _Pivot, lo: int, hi: int, path: DesiredPath, synth: SynthesisSettings,
                    profile_settings: splines.ProfileSettings, req: Requirements, progress: ProgressFn | None,
                    jobs: _Jobs, idle: Callable[[], None] | None = None, timer: _Timer | None = None,
                    until_met: bool = True) -> bool:
    """Fit the profiles of the pivot's stage-2 candidates lo..hi-1 (G-C order) until one meets
    the requirements (all of them unless until_met); whether one did. With a timer, each one that
    meets them is timed: cycle_s and packages_per_minute in its entry of pv.tried."""
    cands = pv.plan.order[lo:hi]
    for j in cands:
        args = _fit_args(path, pv.s1, pv.plan, j, profile_settings, req, timer)
        jobs.ahead(('fit', pv.index, j, synth), _fit_job, *args)
    for j in cands:
        args = _fit_args(path, pv.s1, pv.plan, j, profile_settings, req, timer)
        cp, metrics, fails, cycle = jobs.result(('fit', pv.index, j, synth), _fit_job, *args, idle=idle)
        entry: dict[str, Any] = dict(index=j, gc_index=float(pv.plan.stage.gra.gc_index[j]), failures=fails)
        pv.tried.append(entry)
        if cp is None:  # a degenerate candidate: the next one
            continue
        if timer is not None and not fails:
            if cycle is None:  # a timer the pool cannot take
                cycle = _time_job(_timing(pv.s1, pv.plan, j, timer), pv.plan.mechs[j])
            if isinstance(cycle, float):  # two packages (M and N) per double cycle
                entry.update(cycle_s=cycle, packages_per_minute=120.0 / cycle)
            else:
                entry.update(cycle_s=None, packages_per_minute=None, timing_error=cycle)
        elif timer is not None:
            entry.update(cycle_s=None, packages_per_minute=None)  # not timed: it misses a requirement
        if progress is not None:
            progress('profile', len(pv.tried), req.stage2_tries)
        fit = dict(stage=pv.plan.stage, index=j, mech=pv.plan.mechs[j], profile=cp, metrics=metrics,
                   failures=fails, branch=int(pv.plan.ev2.branch[j]))
        pv.fitted[j] = fit
        if pv.best is None or (not fails and pv.best['failures']):
            pv.best = fit
        if not fails and until_met:
            break
    for j in cands if timer is None else []:  # fits not needed any more ('fastest' fits them all next)
        jobs.drop(('fit', pv.index, j, synth))
    return pv.met


OBJECTIVES2 = ('f1_largest_fe_step_rad', 'f2_L3_to_L6_mm')  # stage 2's minimised objectives (problems.py)


def _pick_fastest(pv: _Pivot) -> dict[str, Any]:
    """Among the pivot's fitted candidates that meet the requirements and could be timed, the one
    with the shortest double cycle (ties: G-C order) becomes pv.best; returns what the selection
    records: GRA-C over them with the cycle as a further minimised objective column (its CRITIC
    weight included), or why there was nothing to choose from."""
    timed = [t for t in pv.tried if not t['failures'] and t.get('cycle_s') is not None]
    if not timed:
        return dict(fastest_fallback='no candidate that meets the requirements could be timed: the first '
                                     'in G-C order is kept')
    fastest = min(timed, key=lambda t: t['cycle_s'])  # min keeps the first of equals: G-C order
    pv.best = pv.fitted[fastest['index']]
    idx = [t['index'] for t in timed]
    front = pv.plan.stage.front
    F = np.column_stack([front.F[idx], [t['cycle_s'] for t in timed]])
    g = gra_c(front.X[idx], F)
    return dict(gra_c_with_cycle=dict(
        objectives=[*OBJECTIVES2, 'cycle_s'], weights=g.weights.tolist(),
        candidates=[dict(index=j, gc_index=float(e), cycle_s=t['cycle_s'])
                    for j, e, t in zip(idx, g.gc_index, timed, strict=True)],
        best=idx[g.best]))


def synthesize(path: DesiredPath, synth: SynthesisSettings, profile_settings: splines.ProfileSettings,
               progress: ProgressFn | None = None, requirements: Requirements | None = None,
               workers: int | None = None, selection: str = 'gra-c',
               cycle_time: CycleTimeFn | None = None) -> SynthesisResult:
    """Both NSGA-II stages with GRA-C picks, profiles fitted and verified against the requirements.

    The paper picks stage 1 by GRA-C alone. But whether crank FE can turn evenly depends on the
    stage-1 pivot, which stage 1's objectives cannot see; with the smoothness limit of stage 2
    (SynthesisSettings.vel_std_limit) the GRA-C pivot may leave stage 2 nothing feasible. So the
    GRA-C pivot is screened with a short stage 2 first; where it admits no feasible mechanism,
    or none of its stage-2 candidates meets the requirements, stage-1 candidates spread along the
    front are screened the same way in G-C order and tried in that order (crank AB's motion is
    fixed by stage 1, and it may turn between the points). When no stage 2 is feasible on any of
    them: without the smoothness limit again where the requirements do not include it, else
    InfeasibleLayoutError.

    selection: 'gra-c' takes the first stage-2 candidate in G-C order that meets every
    requirement; 'fastest' fits every one of that pivot's candidates up to
    Requirements.stage2_tries, times those that meet the requirements with cycle_time (a
    mechanism's time-optimal double cycle, s) and takes the fastest (ties: G-C order).

    workers: processes for the screens, stage 2s and profile fits (default_workers()); the
    result is the same for any number.
    """
    if selection not in SELECTIONS:
        raise ValueError(f"selection must be one of {', '.join(SELECTIONS)}, got {selection!r}")
    if selection == 'fastest' and cycle_time is None:
        raise ValueError("selection 'fastest' needs cycle_time: the function that times a mechanism's cycle")
    # one BLAS thread here and in the pool forked meanwhile: its threads would only contend with
    # the pool's processes for the same cores
    with one_blas_thread():
        jobs = _Jobs(default_workers() if workers is None else workers)
        try:
            timer = _Timer.make(cycle_time, jobs) if selection == 'fastest' else None
            return _synthesize(path, synth, profile_settings, progress, requirements, jobs, timer)
        finally:
            jobs.close()


def _synthesize(path: DesiredPath, synth: SynthesisSettings, profile_settings: splines.ProfileSettings,
                progress: ProgressFn | None, requirements: Requirements | None, jobs: _Jobs,
                timer: _Timer | None = None) -> SynthesisResult:
    # The paper's smoothness figures are for a profile that never stops; with the stops that
    # vertical grasp and release need they are reported, not required.
    stops = profile_settings.stops
    req = requirements or Requirements(max_reversals=synth.max_reversals,
                                       vel_std=None if stops else synth.vel_std_limit,
                                       acc_std=None if stops else splines.REF_ACC_STD)
    front1 = run_nsga2(Stage1Problem(path, synth), synth, 'stage1', progress)
    st1 = _stage(front1, 'stage1')
    ev1 = evaluate_stage1(path, front1.X, synth)
    first = st1.gra.best
    n = front1.X.shape[0]
    screen: list[dict[str, Any]] = []
    gc = st1.gra.gc_index
    s1_of = {i: Stage1Choice.from_eval(ev1, i) for i in range(n)}
    picks = [int(i) for i in np.linspace(0, n - 1, max(req.screen_candidates, 0)).round()]
    # The spread candidates in the order they are tried: by G-C index (ties: along the front).
    others = sorted(dict.fromkeys(i for i in picks if i != first), key=lambda i: -gc[i])
    # Ahead, on a pool: the screens and stage 2s of the GRA-C pivot and of the next one in G-C
    # order (the one tried next where the first fails), and each pivot's profile fits.
    ahead = [first, *others[:1]] if req.screen_candidates > 0 else [first]
    for i in ahead:
        if req.screen_candidates > 0:
            jobs.ahead(('screen', i, synth), _screen_job, path, s1_of[i], synth, req)
    for i in ahead:
        jobs.ahead(('stage2', i, synth), _stage2_job, path, s1_of[i], synth)

    def screened(i: int) -> bool:
        ok = bool(jobs.result(('screen', i, synth), _screen_job, path, s1_of[i], synth, req))
        screen.append(dict(index=i, gc_index=float(gc[i]), feasible=ok))
        return ok

    def stage1_order() -> Iterator[int]:
        """The GRA-C pick (when a short stage 2 finds it feasible), then, only when needed,
        stage-1 candidates spread along the front that a short stage 2 finds feasible, in G-C
        order, screened as they are needed (the next one's screen and stage 2 run ahead)."""
        first_ok = req.screen_candidates <= 0 or screened(first)
        if first_ok:
            yield first
        if req.screen_candidates <= 0:
            return
        any_ok = False
        for k, i in enumerate(others):
            if k + 1 < len(others):
                jobs.ahead(('screen', others[k + 1], synth), _screen_job, path, s1_of[others[k + 1]], synth, req)
            ok = screened(i)
            if progress is not None:
                progress('screen', k + 1, len(others))
            if ok:
                any_ok = True
                yield i
        if not first_ok and not any_ok:
            yield first

    planned: set[int] = set()

    def fits_ahead() -> None:
        """While the first pivot's fits run: the next pivot's fits, once its stage 2 is done."""
        for i in ahead[1:]:
            front2 = jobs.ready(('stage2', i, synth))
            if i in planned or front2 is None:
                continue
            planned.add(i)
            if isinstance(front2, Front) and front2.F.shape[0] > 0:
                plan = _plan(path, s1_of[i], front2, synth, req)
                for j in plan.order[:max(1, req.stage2_first_tries)]:
                    args = _fit_args(path, s1_of[i], plan, j, profile_settings, req, timer)
                    jobs.ahead(('fit', i, j, synth), _fit_job, *args)

    # The first few stage-2 candidates (G-C order) of each pivot in turn, until one meets the
    # requirements; then the rest of each pivot's, in the same order.
    attempts: list[dict[str, Any]] = []
    pivots: list[_Pivot] = []
    n_first = max(1, min(req.stage2_first_tries, req.stage2_tries))
    n_all = max(1, req.stage2_tries)
    met = False
    for i in islice(stage1_order(), max(1, req.stage1_tries)):
        try:
            pv = _start_pivot(path, s1_of[i], i, synth, profile_settings, req, progress, jobs, timer)
        except SynthesisError as exc:
            attempts.append(dict(index=i, gc_index=float(gc[i]), failures=[str(exc)]))
            continue
        pivots.append(pv)
        attempts.append(dict(index=i, gc_index=float(gc[i]), failures=[]))
        met = _fit_candidates(pv, 0, n_first, path, synth, profile_settings, req, progress, jobs, idle=fits_ahead,
                              timer=timer)
        if met:
            break
    for pv in pivots if not met else []:
        if _fit_candidates(pv, n_first, n_all, path, synth, profile_settings, req, progress, jobs, timer=timer):
            break
    fastest: dict[str, Any] = {}
    met_pv = next((pv for pv in pivots if pv.met), None)
    if timer is not None and met_pv is not None:
        # 'fastest': the rest of the pivot's candidates too, each timed where it meets them all.
        _fit_candidates(met_pv, len(met_pv.tried), n_all, path, synth, profile_settings, req, progress, jobs,
                        timer=timer, until_met=False)
        fastest = _pick_fastest(met_pv)
    result: dict[str, Any] | None = None
    i1 = first
    for pv in pivots:
        att = next(a for a in attempts if a['index'] == pv.index)
        if pv.best is None:
            att['failures'] = ['profile: ' + '; '.join(f"#{t['index']}: {t['failures'][0]}" for t in pv.tried)]
            continue
        att['failures'] = pv.best['failures']
        if result is None or len(pv.best['failures']) < len(result['failures']):
            result, i1 = dict(pv.best, tried=pv.tried), pv.index
        if pv.met:
            break
    if result is None:
        why = ('stage2: no feasible mechanism on any stage-1 candidate tried: '
               + '; '.join(f"#{a['index']}: {a['failures'][0]}" for a in attempts))
        if synth.vel_std_limit is not None and req.vel_std is None:
            # The limit is the paper's smoothness figure on its own path (Table 9): a preference
            # where the cell's requirements do not include it (a profile with stops). On another
            # path it may admit nothing; then the synthesis runs again without it, and says so.
            res = _synthesize(path, replace(synth, vel_std_limit=None), profile_settings, progress, req, jobs, timer)
            sel = dict(res.metrics['selection'], vel_std_limit_lifted=dict(limit=synth.vel_std_limit, reason=why))
            return replace(res, metrics=dict(res.metrics, selection=sel))
        raise InfeasibleLayoutError(why)
    s1 = s1_of[i1]
    fails = result['failures']
    metrics = dict(result['metrics'], requirements_met=not fails, requirement_failures=fails,
                   requirement_checks=requirement_checks(result['metrics'], req),
                   selection=dict(stage1=i1, stage1_gra_c=first, stage1_screen=screen, stage1_tried=attempts,
                                  stage2=result['index'], stage2_gra_c=result['stage'].gra.best,
                                  stage2_tried=result['tried'],
                                  criterion='gra-c' if timer is None else 'fastest', **fastest))
    st1 = StageResult(front=st1.front, gra=st1.gra, selected=i1)
    st2 = StageResult(front=result['stage'].front, gra=result['stage'].gra, selected=result['index'])
    return SynthesisResult(path=path, mechanism=result['mech'], branch_ab=s1.branch, branch_fe=result['branch'],
                           stage1=st1, stage2=st2, profile=result['profile'], metrics=metrics, synthesis=synth,
                           profile_settings=profile_settings)


def profile_for_mechanism(path: DesiredPath, mech: Mechanism, branch_ab: int, branch_fe: int,
                          settings: splines.ProfileSettings) -> tuple[CrankProfile, dict[str, Any]]:
    """Crank profile and verification of a given mechanism (e.g. the paper's Table 11)."""
    th1, th5 = mechanism_angles(path, mech, branch_ab, branch_fe)
    cp = fit_profile(path, mech, th1, th5, settings)
    return cp, verify(path, mech, cp)


def to_json(res: SynthesisResult) -> dict[str, Any]:
    """result.json: the mechanism, both stages' fronts and picks, the profile, the points and metrics."""
    m = res.mechanism
    cp = res.profile

    def stage(st: StageResult | None, names: tuple[str, ...]) -> dict[str, Any] | None:
        if st is None:
            return None
        return dict(
            variables=list(names),
            pareto=[{'x': x.tolist(), 'f': f.tolist()} for x, f in zip(st.front.X, st.front.F, strict=True)],
            selected=st.pick,
            gra_c_best=st.gra.best,
            gc_index=st.gra.gc_index.tolist(),
            weights=st.gra.weights.tolist(),
            n_evals=st.front.n_evals,
        )

    return dict(
        frame='paper XOY frame: origin at the crate top-left corner, x right, y up; lengths mm, angles rad',
        mechanism=dict(xA=m.xA, yA=m.yA, L1=m.L1, L2=m.L2, L3=m.L3, L4=m.L4, L5=m.L5, L6=m.L6,
                       alpha=m.alpha, beta=m.beta, assembly=m.assembly, branch_ab=res.branch_ab,
                       branch_fe=res.branch_fe, total_length=m.total_length),
        stage1=stage(res.stage1, STAGE1_VARS),
        stage2=stage(res.stage2, STAGE2_VARS),
        profile=dict(
            t=cp.samples.t.tolist(), theta1=cp.samples.theta[0].tolist(), theta5=cp.samples.theta[1].tolist(),
            omega1=cp.samples.omega[0].tolist(), omega5=cp.samples.omega[1].tolist(),
            alpha1=cp.samples.alpha[0].tolist(), alpha5=cp.samples.alpha[1].tolist(),
            cycle_s=cp.timeline.cycle_s, winding=list(cp.winds),
        ),
        points=dict(
            x=res.path.xy[:, 0].tolist(), y=res.path.xy[:, 1].tolist(), key=res.path.key.tolist(),
            t=cp.point_t.tolist(), theta1=cp.theta_points[0].tolist(), theta5=cp.theta_points[1].tolist(),
            place_m=res.path.place_m, place_n=res.path.place_n, boundary=res.path.boundary,
        ),
        metrics=res.metrics,
        requirements=dict(met=bool(res.metrics.get('requirements_met', True)),
                          unmet=list(res.metrics.get('requirement_failures', [])),
                          checks=res.metrics.get('requirement_checks', [])),
        settings=dict(
            synthesis=asdict(res.synthesis) if res.synthesis else None,
            profile=asdict(res.profile_settings),
        ),
    )
