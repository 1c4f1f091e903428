"""The whole synthesis: stage 1, GRA-C, stage 2, GRA-C, crank profiles and verification."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from . import profile as prof
from .kinematics import Mechanism, count_reversals, dyad_inverse, forward
from .points import DesiredPath
from .selection import GraCResult, gra_c
from .synthesis import (
    STAGE1_VARS, STAGE2_VARS, Front, ProgressFn, Stage1Choice, Stage1Problem, Stage2Problem, SynthesisError,
    SynthesisSettings, _same_as_next, evaluate_stage1, evaluate_stage2, run_nsga2,
)


@dataclass(frozen=True)
class CrankProfile:
    """A fitted crank profile: knot structure, timing, knot angles and dense samples."""

    knots: prof.Knots
    timeline: prof.Timeline
    y: np.ndarray  # (2, K) knot angles of theta1, theta5
    winds: tuple[float, float]
    samples: prof.Samples
    point_t: np.ndarray  # (n,) time at which the profile passes each desired point
    theta_points: np.ndarray  # (2, n) crank angles at the desired points
    rmse_budget_mm: float


@dataclass(frozen=True)
class StageResult:
    front: Front
    gra: GraCResult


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
    profile_settings: prof.ProfileSettings


def _point_error(mech: Mechanism, path: DesiredPath) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    def err(th1: np.ndarray, th5: np.ndarray) -> np.ndarray:
        return forward(mech, th1, th5).C - path.xy

    return err


def _jacobian(mech: Mechanism, th1: np.ndarray, th5: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """dC/d(theta1, theta5) at each configuration: (n, 2, 2), mm/rad (central differences)."""
    c1p = forward(mech, th1 + eps, th5).C
    c1m = forward(mech, th1 - eps, th5).C
    c5p = forward(mech, th1, th5 + eps).C
    c5m = forward(mech, th1, th5 - eps).C
    return np.stack([(c1p - c1m) / (2 * eps), (c5p - c5m) / (2 * eps)], axis=-1)


def fit_profile(path: DesiredPath, mech: Mechanism, theta1: np.ndarray, theta5: np.ndarray,
                settings: prof.ProfileSettings) -> CrankProfile:
    """Time allocation, relaxed fit at the secondary points and dense sampling of both cranks."""
    knots = prof.make_knots(path, settings)
    winds = (prof.winding(theta1), prof.winding(theta5))
    pok = knots.point_of_knot
    y = np.stack([theta1[pok], theta5[pok]])
    motion_s = settings.cycle_s - settings.total_dwell_s
    h = prof.initial_durations(y, winds, motion_s)
    if settings.optimise_timing:
        h = prof.optimise_durations(knots, y, winds, motion_s, h)
    tl = prof.make_timeline(h, knots)
    if settings.relax:
        free = np.flatnonzero(~knots.key)
        jac = _jacobian(mech, y[0, free], y[1, free])
        fit = prof.relax_knots(knots, tl, y, winds, _point_error(mech, path), jac, path.xy,
                               settings.rmse_target_mm, n_samples=720)
        y = fit.y
        if settings.optimise_timing:
            # Re-time for the relaxed knots, then relax once more on the new timing.
            h = prof.optimise_durations(knots, y, winds, motion_s, tl.h)
            tl = prof.make_timeline(h, knots)
            y0 = np.stack([theta1[pok], theta5[pok]])
            fit = prof.relax_knots(knots, tl, y0, winds, _point_error(mech, path), jac, path.xy,
                                   settings.rmse_target_mm, n_samples=720)
            y = fit.y
    samples = prof.sample_profile(knots, tl, y, winds, settings.samples)
    kop = knots.knot_of_point
    point_t = tl.knot_t[kop].copy()
    point_t[-1] = tl.knot_t[-1]  # the closing P is passed at the end of the cycle
    # The repeated P that starts sub-cycle 2 is left after the dwell at P.
    point_t[path.boundary + 1] = tl.depart_t[kop[path.boundary + 1]]
    theta_pts = np.stack([y[0][kop], y[1][kop]])
    theta_pts[:, -1] += np.array(winds)
    return CrankProfile(knots=knots, timeline=tl, y=y, winds=winds, samples=samples, point_t=point_t,
                        theta_points=theta_pts, rmse_budget_mm=settings.rmse_target_mm)


def verify(path: DesiredPath, mech: Mechanism, cp: CrankProfile) -> dict[str, Any]:
    """Rebuild the path by forward kinematics and measure accuracy and smoothness."""
    err = forward(mech, cp.theta_points[0], cp.theta_points[1]).C - path.xy
    e = np.hypot(err[:, 0], err[:, 1])
    dense = forward(mech, cp.samples.theta[0], cp.samples.theta[1])
    be = dense.E - dense.B
    dist = np.hypot(be[:, 0], be[:, 1])
    margin = float(np.min(np.minimum(dist - abs(mech.L3 - mech.L4), mech.L3 + mech.L4 - dist)))
    T = cp.timeline.cycle_s
    s = prof.REF_CYCLE_S / T  # velocity scale to the paper's timing

    def crank_stats(c: int) -> dict[str, float]:
        om, al = cp.samples.omega[c], cp.samples.alpha[c]
        return dict(
            vel_min=float(om.min()), vel_max=float(om.max()), vel_std=float(om.std()),
            acc_min=float(al.min()), acc_max=float(al.max()), acc_std=float(al.std()),
        )

    def at_paper_timing(st: dict[str, float]) -> dict[str, float]:
        out = {}
        for k, v in st.items():
            out[k] = v * (s if k.startswith('vel') else s * s)
        return out

    stats = {'theta1': crank_stats(0), 'theta5': crank_stats(1)}
    dense_theta = cp.samples.theta
    closed = np.concatenate([dense_theta, dense_theta[:, :1] + np.array(cp.winds)[:, None]], axis=1)
    return dict(
        rmse_mm=float(np.sqrt((e**2).mean())),
        key_max_error_mm=float(e[path.key].max()),
        secondary_max_error_mm=float(e[~path.key].max()) if (~path.key).any() else 0.0,
        point_error_mm=e.tolist(),
        assembles=bool(dense.assembles.all()),
        be_margin_mm=margin,
        reversals={'theta1': int(count_reversals(closed[:1])[0]), 'theta5': int(count_reversals(closed[1:])[0])},
        cycle_s=T,
        crank=stats,
        crank_at_paper_timing={k: at_paper_timing(v) for k, v in stats.items()},
        total_length_mm=mech.total_length,
    )


def _stage(front: Front, stage: str) -> StageResult:
    if front.F.shape[0] == 0:
        raise SynthesisError(f'{stage}: empty Pareto front')
    return StageResult(front=front, gra=gra_c(front.X, front.F))


def synthesize(path: DesiredPath, synth: SynthesisSettings, profile_settings: prof.ProfileSettings,
               progress: ProgressFn | None = None) -> SynthesisResult:
    """Run both NSGA-II stages, pick each with GRA-C, fit the crank profiles and verify."""
    front1 = run_nsga2(Stage1Problem(path, synth), synth, 'stage1', progress)
    st1 = _stage(front1, 'stage1')
    ev1 = evaluate_stage1(path, front1.X, synth)
    s1 = Stage1Choice.from_eval(ev1, st1.gra.best)
    front2 = run_nsga2(Stage2Problem(path, s1, synth), synth, 'stage2', progress)
    st2 = _stage(front2, 'stage2')
    ev2 = evaluate_stage2(path, s1, front2.X[st2.gra.best:st2.gra.best + 1], synth)
    L3, L6, alpha, beta = (float(v) for v in front2.X[st2.gra.best])
    mech = Mechanism(xA=s1.xA, yA=s1.yA, L1=s1.L1, L2=s1.L2, L3=L3, L4=float(ev2.L4[0]), L5=float(ev2.L5[0]),
                     L6=L6, alpha=alpha, beta=beta, assembly=int(ev2.assembly[0]))
    if progress is not None:
        progress('profile', 0, 1)
    cp = fit_profile(path, mech, s1.theta1, ev2.theta5[0], profile_settings)
    metrics = verify(path, mech, cp)
    if progress is not None:
        progress('profile', 1, 1)
    return SynthesisResult(path=path, mechanism=mech, branch_ab=s1.branch, branch_fe=int(ev2.branch[0]),
                           stage1=st1, stage2=st2, profile=cp, metrics=metrics, synthesis=synth,
                           profile_settings=profile_settings)


def mechanism_angles(path: DesiredPath, mech: Mechanism, branch_ab: int, branch_fe: int) -> tuple[np.ndarray, np.ndarray]:
    """Crank angles theta1, theta5 at the desired points for a given (e.g. rounded) mechanism."""
    sames = _same_as_next(path)
    s1 = dyad_inverse(mech.A[None], path.xy, sames, np.array([float(branch_ab)]), lengths=(mech.L1, mech.L2))
    theta1 = s1.theta[0]
    B = mech.A + mech.L1 * np.column_stack([np.cos(theta1), np.sin(theta1)])
    theta2 = np.arctan2(path.xy[:, 1] - B[:, 1], path.xy[:, 0] - B[:, 0])
    D = B + mech.L3 * np.column_stack([np.cos(theta2 + mech.beta), np.sin(theta2 + mech.beta)])
    s5 = dyad_inverse(mech.F[None], D, sames, np.array([float(branch_fe)]), lengths=(mech.L5, mech.L4))
    return theta1, s5.theta[0]


def to_json(res: SynthesisResult) -> dict[str, Any]:
    """result.json: the mechanism, both stages' fronts and picks, the profile, the points and metrics."""
    m = res.mechanism
    cp = res.profile

    def stage(st: StageResult | None, names: tuple[str, ...]) -> dict[str, Any] | None:
        if st is None:
            return None
        return dict(
            variables=list(names),
            pareto=[{'x': x.tolist(), 'f': f.tolist()} for x, f in zip(st.front.X, st.front.F)],
            selected=st.gra.best,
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
        settings=dict(
            synthesis=asdict(res.synthesis) if res.synthesis else None,
            profile=asdict(res.profile_settings),
        ),
    )
