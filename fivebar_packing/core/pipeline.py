"""The whole synthesis: stage 1, GRA-C, stage 2, GRA-C, crank profiles and verification."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace
from itertools import islice
from typing import Any

import numpy as np

from . import profile as prof
from .geometry import COLLISION_TOLERANCE_MM, CellBounds, bounds_from_path, collision_depths
from .kinematics import Mechanism, count_reversals, dyad_inverse, forward
from .motion import CycleEvent, CycleProfile, ServoLimits, finite_difference_peaks
from .points import DesiredPath
from .selection import GraCResult, gra_c
from .synthesis import (
    STAGE1_VARS,
    STAGE2_VARS,
    Front,
    ProgressFn,
    Stage1Choice,
    Stage1Problem,
    Stage2Problem,
    SynthesisError,
    SynthesisSettings,
    _same_as_next,
    evaluate_stage1,
    evaluate_stage2,
    run_nsga2,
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


def _ik(mech: Mechanism, target: np.ndarray, start: np.ndarray, iters: int = 40) -> tuple[np.ndarray, bool]:
    """Crank angles (2, m) that put C on target (m, 2), by Newton's method from start (2, m)."""
    th = start.astype(float).copy()
    for _ in range(iters):
        pose = forward(mech, th[0], th[1])
        r = pose.C - target
        if not pose.assembles.all() or not np.isfinite(r).all():
            return th, False
        if np.abs(r).max() < 1e-9:
            return th, True
        jac = _jacobian(mech, th[0], th[1])
        try:
            th = th - np.linalg.solve(jac, r[..., None])[..., 0].T
        except np.linalg.LinAlgError:
            return th, False
    pose = forward(mech, th[0], th[1])
    return th, bool(pose.assembles.all() and np.abs(pose.C - target).max() < 1e-6)


@dataclass(frozen=True)
class ChordPiece:
    """A step next to a stop on which the suction cup moves along the straight chord.

    sigma(v) is the fraction of the chord covered, v the fraction of the step's time counted
    from the stop; at rest at the stop, sigma'(1) = lam at the far end. power 2: sigma =
    (3 - lam) v^2 + (lam - 2) v^3. power 4, where the stop is a singular pose of the linkage
    (the cranks' angles grow as the square root of the distance from it, as at P when P is the
    farthest point from pivot A and dyad AB-BC is stretched there): sigma = (5 - lam) v^4 +
    (lam - 4) v^5, so that the cranks too start from rest.
    """

    step: int
    stop_first: bool
    c_stop: np.ndarray
    c_far: np.ndarray
    th_stop: np.ndarray
    th_far: np.ndarray
    lam: float
    power: int = 2


def chord_law(pc: ChordPiece, v: np.ndarray) -> np.ndarray:
    """sigma(v) of a chord piece (v in [0, 1], from the stop)."""
    lam = pc.lam
    if pc.power == 4:
        return np.asarray((5 - lam) * v**4 + (lam - 4) * v**5)
    return np.asarray((3 - lam) * v**2 + (lam - 2) * v**3)


def _two_circle_angles(pivot: np.ndarray, T: np.ndarray, r_o: float,
                       r_t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Angles at the pivot O of both points K with |OK| = r_o and |KT| = r_t, for tips T (m, 2):
    gamma +/- kot (m, 2), and whether T is within reach (the singular poses, kot = 0, included)."""
    d = T - pivot
    dist = np.hypot(d[:, 0], d[:, 1])
    with np.errstate(divide='ignore', invalid='ignore'):
        cos_k = (r_o**2 + dist**2 - r_t**2) / (2.0 * r_o * dist)
    ok = np.isfinite(cos_k) & (np.abs(cos_k) <= 1.0 + 1e-9)
    kot = np.arccos(np.clip(cos_k, -1.0, 1.0))
    gamma = np.arctan2(d[:, 1], d[:, 0])
    return np.stack([gamma + kot, gamma - kot], axis=1), ok, dist


def chord_ik(mech: Mechanism, c_stop: np.ndarray, c_far: np.ndarray, th_stop: np.ndarray, th_far: np.ndarray,
             sigma: np.ndarray) -> tuple[np.ndarray, bool]:
    """Crank angles (2, m) that put C at c_stop + sigma (c_far - c_stop), sigma in [0, 1].

    Closed-form inverse kinematics (both dyads, every branch), followed by continuation from the
    far end (th_far) to the stop: at each step the branch nearest the previous angles, which
    also carries the motion through a singular pose at the stop, where Newton's method cannot.
    ok is False where a point is out of reach, the linkage would jump, or the continuation does
    not end on th_stop.
    """
    s_req = np.clip(np.asarray(sigma, dtype=float), 0.0, 1.0)
    grid = np.unique(np.concatenate([np.linspace(0.0, 1.0, 401), s_req]))[::-1]  # 1 -> 0
    T = c_stop[None] + grid[:, None] * (c_far - c_stop)[None]
    th1c, ok1, _ = _two_circle_angles(mech.A, T, mech.L1, mech.L2)
    cands = []
    oks = []
    for b in range(2):
        th1 = th1c[:, b]
        B = mech.A + mech.L1 * np.column_stack([np.cos(th1), np.sin(th1)])
        th3 = np.arctan2(T[:, 1] - B[:, 1], T[:, 0] - B[:, 0]) + mech.beta
        D = B + mech.L3 * np.column_stack([np.cos(th3), np.sin(th3)])
        th5c, ok5, _ = _two_circle_angles(mech.F, D, mech.L5, mech.L4)
        for e in range(2):
            th5 = th5c[:, e]
            E = mech.F + mech.L5 * np.column_stack([np.cos(th5), np.sin(th5)])
            be, bd = E - B, D - B
            side = np.where(be[:, 0] * bd[:, 1] - be[:, 1] * bd[:, 0] >= 0, 1, -1)
            dist = np.hypot(be[:, 0], be[:, 1])
            asm = (dist > abs(mech.L3 - mech.L4)) & (dist < mech.L3 + mech.L4)
            cands.append(np.stack([th1, th5], axis=1))
            oks.append(ok1 & ok5 & asm & ((side == mech.assembly) | (np.abs(bd[:, 0] * be[:, 1] - bd[:, 1] * be[:, 0])
                                                                   < 1e-9 * np.maximum(dist, 1.0) * mech.L3)))
    cand = np.stack(cands, axis=1)  # (m, 4, 2)
    valid = np.stack(oks, axis=1)  # (m, 4)
    out = np.empty((grid.size, 2))
    prev = th_far.astype(float).copy()
    two_pi = 2 * np.pi
    for i in range(grid.size):
        if not valid[i].any():
            return np.zeros((2, s_req.size)), False
        c = cand[i] + two_pi * np.round((prev[None] - cand[i]) / two_pi)
        jump = np.where(valid[i], np.abs(c - prev[None]).max(axis=1), np.inf)
        j = int(np.argmin(jump))
        if jump[j] > 0.25:
            return np.zeros((2, s_req.size)), False
        prev = c[j]
        out[i] = prev
    if np.abs(out[0] - th_far).max() > 1e-6 or np.abs(out[-1] - th_stop).max() > 1e-5:
        return np.zeros((2, s_req.size)), False
    idx = grid.size - 1 - np.searchsorted(grid[::-1], s_req)
    return out[idx].T.copy(), True


SINGULAR_PROBE = np.array([1e-3, 4e-3])  # sigma values where the growth from a stop is measured


def _chord_angles(mech: Mechanism, pc: ChordPiece, sigma: np.ndarray) -> tuple[np.ndarray, bool]:
    return chord_ik(mech, pc.c_stop, pc.c_far, pc.th_stop, pc.th_far, sigma)


def _chord_pieces(mech: Mechanism, knots: prof.Knots, tl: prof.Timeline, y: np.ndarray,
                  winds: tuple[float, float]) -> tuple[list[ChordPiece], np.ndarray]:
    """Chord pieces at the stops (P, M, N) and the knot velocities they fix (NaN elsewhere).

    A joint-space cubic between a stop and its neighbour may sweep the cup several mm below P or
    the crate's rim; on the chord it cannot. A piece is used only where inverse kinematics holds
    all along the chord and both cranks move monotonically on it (no reversal added).
    """
    K = knots.key.size
    stops = {int(k) for k in knots.stop_knots}
    delta = prof.knot_steps(y, np.asarray(winds, dtype=float))
    spl = prof.fit_splines(knots, tl, y, np.asarray(winds))
    w = delta / tl.h - tl.h * (2 * spl.m0 + spl.m1) / 6
    locked = np.full((2, K), np.nan)
    pieces: list[ChordPiece] = []
    grid = np.linspace(0.0, 1.0, 65)
    for k in sorted(stops):
        for step, far, stop_first in ((k, (k + 1) % K, True), ((k - 1) % K, (k - 1) % K, False)):
            if far in stops or any(p.step == step for p in pieces):
                continue
            th0, th1 = y[:, step], y[:, step] + delta[:, step]
            th_stop, th_far = (th0, th1) if stop_first else (th1, th0)
            ends = forward(mech, np.array([th_stop[0], th_far[0]]), np.array([th_stop[1], th_far[1]])).C
            pc = ChordPiece(step=step, stop_first=stop_first, c_stop=ends[0], c_far=ends[1], th_stop=th_stop,
                            th_far=th_far, lam=0.0)
            th, ok = _chord_angles(mech, pc, np.concatenate([grid, SINGULAR_PROBE]))
            steps = np.diff(th[:, :grid.size], axis=1)
            if not ok or not ((steps >= -1e-12).all(axis=1) | (steps <= 1e-12).all(axis=1)).all():
                continue
            # How the angles grow from the stop: linearly in sigma at a regular pose, as its
            # square root at a singular one (exponent 1/2), where a v^2 start would leave the
            # cranks moving at the stop.
            d_small = np.abs(th[:, -2:] - th_stop[:, None]).max(axis=0)
            growth = float(np.log(max(d_small[1], 1e-300) / max(d_small[0], 1e-300)) / np.log(4.0))
            power = 4 if growth < 0.8 else 2
            try:  # d theta / d sigma at the far end
                g = np.linalg.solve(_jacobian(mech, th_far[:1], th_far[1:])[0], pc.c_far - pc.c_stop)
            except np.linalg.LinAlgError:
                continue
            sgn = 1.0 if stop_first else -1.0
            gg = float(g @ g)
            lam = float(np.clip(sgn * tl.h[step] * float(w[:, far] @ g) / gg, 0.0, 3.0)) if gg > 0 else 0.0
            # The far knot's velocities (sgn g lam / h) are kept by preserve_shape: the other step
            # at that knot must still admit a monotone piece (Fritsch-Carlson: the step's own
            # direction, at most three times its mean speed), or it would add reversals there.
            nxt = far if stop_first else (far - 1) % K
            dn, hn = delta[:, nxt], float(tl.h[nxt])
            v_dir = sgn * g
            if np.any((dn == 0) | (np.sign(v_dir) * np.sign(dn) < 0)):
                lam = 0.0
            else:
                with np.errstate(divide='ignore'):
                    cap = np.where(v_dir != 0, 3 * np.abs(dn) * tl.h[step] / (np.abs(v_dir) * hn), np.inf)
                lam = float(min(lam, cap.min()))
            pieces.append(ChordPiece(step=step, stop_first=stop_first, c_stop=pc.c_stop, c_far=pc.c_far,
                                     th_stop=th_stop, th_far=th_far, lam=lam, power=power))
            locked[:, far] = sgn * g * lam / tl.h[step]
            locked[:, k] = 0.0
    return pieces, locked


def _clear_far_velocities(mech: Mechanism, knots: prof.Knots, tl: prof.Timeline, y: np.ndarray,
                          winds: tuple[float, float], cell: CellBounds, locked: np.ndarray,
                          chord_steps: set[int]) -> np.ndarray:
    """Far-knot velocities of the other pieces next to a stop that keep the cup clear of the cell.

    Leaving (or reaching) a stop, the cup's path on the cubic depends on the crank velocities at
    the far knot. Near a stretched or folded pose of dyad AB-BC (P often is one) the spline's
    own velocities can sweep it below the conveyor plane. Each crank's far velocity, as a ratio
    r to its step's mean speed (0..3 keeps the piece monotone), is tried on a 0.5 grid nearest
    the spline's first, until the piece is clear, and it and the next piece are monotone; where
    none is, the spline's stays and verify reports the collision.
    """
    K = knots.key.size
    stops = {int(k) for k in knots.stop_knots}
    w_all = np.asarray(winds, dtype=float)
    delta = prof.knot_steps(y, w_all)
    spl = prof.fit_splines(knots, tl, y, w_all)
    w = delta / tl.h - tl.h * (2 * spl.m0 + spl.m1) / 6
    u = np.linspace(0.0, 1.0, 241)
    out = locked.copy()
    for k in sorted(stops):
        for step, far, stop_first in ((k, (k + 1) % K, True), ((k - 1) % K, (k - 1) % K, False)):
            if far in stops or step in chord_steps or np.isfinite(out[:, far]).any():
                continue
            h = float(tl.h[step])
            dl = delta[:, step]
            nxt = far if stop_first else (far - 1) % K  # the other step at the far knot
            with np.errstate(divide='ignore', invalid='ignore'):
                r0 = np.clip(np.where(dl != 0, w[:, far] * h / dl, 0.0), 0.0, 3.0)
            grid = np.array([(r1, r5) for r1 in np.arange(0.0, 3.01, 0.5) for r5 in np.arange(0.0, 3.01, 0.5)])
            order = np.argsort(np.hypot(*(grid - r0).T), kind='stable')
            for r in np.vstack([r0, grid[order]]):
                vf = r * dl  # far-knot velocity times h: monotone on this piece for r in 0..3
                wa, wb = w * tl.h, np.roll(w, -1, axis=-1) * tl.h
                if stop_first:
                    a, b = np.zeros(2), vf
                    wa[:, step], wb[:, step], wa[:, nxt] = a, b, vf / h * tl.h[nxt]
                else:
                    a, b = vf, np.zeros(2)
                    wa[:, step], wb[:, step], wb[:, nxt] = a, b, vf / h * tl.h[nxt]
                if prof._bad_steps(delta, wa, wb)[:, [step, nxt]].any():
                    continue
                th = (y[:, step, None] + dl[:, None] * (3 * u**2 - 2 * u**3) + a[:, None] * (u - 2 * u**2 + u**3)
                      + b[:, None] * (u**3 - u**2))
                pose = forward(mech, th[0], th[1])
                if pose.assembles.all() and max(collision_depths(pose.C, cell).values()) <= COLLISION_TOLERANCE_MM:
                    out[:, far] = vf / h
                    out[:, k] = 0.0
                    break
    return out


def _sample_chords(mech: Mechanism, tl: prof.Timeline, pieces: list[ChordPiece], samples: prof.Samples) -> prof.Samples:
    """The dense samples with the chord pieces' motion in place of the cubic's.

    Velocity and acceleration are differences in time of the closed-form angles (a derivative
    in sigma would not exist at a singular stop).
    """
    th, om, al = samples.theta.copy(), samples.omega.copy(), samples.alpha.copy()
    dv = 1e-4
    for pc in pieces:
        h = float(tl.h[pc.step])
        t0 = float(tl.depart_t[pc.step])
        idx = np.flatnonzero((samples.t >= t0) & (samples.t < t0 + h))
        if idx.size == 0:
            continue
        u = (samples.t[idx] - t0) / h
        v = u if pc.stop_first else 1.0 - u
        v_lo, v_hi = np.clip(v - dv, 0.0, 1.0), np.clip(v + dv, 0.0, 1.0)
        sig = chord_law(pc, np.concatenate([v, v_lo, v_hi]))
        ang, ok = _chord_angles(mech, pc, sig)
        if not ok:
            continue
        m = v.size
        a, lo, hi = ang[:, :m], ang[:, m:2 * m], ang[:, 2 * m:]
        dl, dh = v - v_lo, v_hi - v
        d1 = (hi - lo) / (dl + dh)
        d2 = 2 * ((hi - a) / np.maximum(dh, 1e-300) - (a - lo) / np.maximum(dl, 1e-300)) / (dl + dh)
        d2 = np.where((dl > 0) & (dh > 0), d2, np.nan)
        if np.isnan(d2).any():  # at the ends of the piece: the neighbour's
            good = np.flatnonzero(~np.isnan(d2[0]))
            d2 = np.stack([np.interp(np.arange(m), good, d2[c, good]) for c in range(2)])
        sgn = 1.0 if pc.stop_first else -1.0
        th[:, idx] = a
        om[:, idx] = sgn * d1 / h
        al[:, idx] = d2 / h**2
    return prof.Samples(t=samples.t, theta=th, omega=om, alpha=al)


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
        h = prof.optimise_durations(knots, y, winds, motion_s, h, acc_cap=settings.acc_cap)
    tl = prof.make_timeline(h, knots)
    if settings.relax:
        # The path error at the points depends on the knot angles only, not on their times, so
        # relax on the first timing, then re-time for the relaxed knots.
        free = np.flatnonzero(~knots.key)
        jac = _jacobian(mech, y[0, free], y[1, free])
        fit = prof.relax_knots(knots, tl, y, winds, _point_error(mech, path), jac, path.xy,
                               settings.rmse_target_mm, n_samples=720)
        y = fit.y
        if settings.optimise_timing:
            tl = prof.make_timeline(prof.optimise_durations(knots, y, winds, motion_s, tl.h, acc_cap=settings.acc_cap),
                                       knots)
    tl = prof.make_timeline(prof.snap_durations(tl.h, knots, settings.samples), knots)
    pieces: list[ChordPiece] = []
    locked = None
    if knots.stop_knots.size:
        pieces, locked = _chord_pieces(mech, knots, tl, y, winds)
        locked = _clear_far_velocities(mech, knots, tl, y, winds, path.cell or bounds_from_path(path), locked,
                                       {p.step for p in pieces})
    samples = prof.sample_profile(knots, tl, y, winds, settings.samples, locked=locked)
    if pieces:
        samples = _sample_chords(mech, tl, pieces, samples)
    kop = knots.knot_of_point
    point_t = tl.knot_t[kop].copy()
    point_t[-1] = tl.knot_t[-1]  # the closing P is passed at the end of the cycle
    # The repeated P that starts sub-cycle 2 is left after the dwell at P.
    point_t[path.boundary + 1] = tl.depart_t[kop[path.boundary + 1]]
    theta_pts = np.stack([y[0][kop], y[1][kop]])
    theta_pts[:, -1] += np.array(winds)
    return CrankProfile(knots=knots, timeline=tl, y=y, winds=winds, samples=samples, point_t=point_t,
                        theta_points=theta_pts, rmse_budget_mm=settings.rmse_target_mm)


def polyline_distance(q: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Distance (mm) of each point q (m, 2) from the closed polyline through pts (n, 2)."""
    a, b = pts[:-1], pts[1:]
    ab = b - a
    L2 = np.maximum((ab**2).sum(axis=1), 1e-12)
    t = np.clip(((q[:, None, :] - a[None]) * ab[None]).sum(axis=2) / L2[None], 0.0, 1.0)
    nearest = a[None] + t[..., None] * ab[None]
    return np.sqrt(((q[:, None, :] - nearest) ** 2).sum(axis=2)).min(axis=1)


def near_pick(c: np.ndarray, p: np.ndarray, radius_mm: float = 30.0) -> np.ndarray:
    """Mask of path samples within radius_mm of P horizontally (where the cup meets the package)."""
    mask = np.abs(c[:, 0] - p[0]) < radius_mm
    return mask if mask.any() else np.ones(c.shape[0], dtype=bool)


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
    deviation = polyline_distance(dense.C, path.xy)
    cell = path.cell or bounds_from_path(path)
    cyc = cycle_profile(path, cp)
    peaks = finite_difference_peaks(cyc.t, cyc.pos)
    peak_acc_samples = np.abs(cyc.acc).max(axis=1)
    jerk = np.abs(np.diff(cyc.acc, axis=1) / np.diff(cyc.t)).max(axis=1)
    dense_theta = cp.samples.theta
    closed = np.concatenate([dense_theta, dense_theta[:, :1] + np.array(cp.winds)[:, None]], axis=1)
    return dict(
        rmse_mm=float(np.sqrt((e**2).mean())),
        key_max_error_mm=float(e[path.key].max()),
        secondary_max_error_mm=float(e[~path.key].max()) if (~path.key).any() else 0.0,
        point_error_mm=e.tolist(),
        assembles=bool(dense.assembles.all()),
        be_margin_mm=margin,
        # Between the points the suction cup follows the joint-space splines, not the polyline.
        path_max_deviation_mm=float(deviation.max()),
        path_below_pick_mm=float(max(0.0, path.xy[0, 1] - dense.C[near_pick(dense.C, path.xy[0]), 1].min())),
        reversals={'theta1': int(count_reversals(closed[:1])[0]), 'theta5': int(count_reversals(closed[1:])[0])},
        collision_mm=collision_depths(dense.C, cell),
        cell=dict(crate_x0_mm=cell.crate_x0, crate_x1_mm=cell.crate_x1, rim_y_mm=cell.rim_y, source=cell.source),
        crank_clearance_mm=float(mech.yA - mech.L1),
        servo_peaks={'velocity': np.abs(cyc.vel).max(axis=1).tolist(),
                     'acceleration': np.maximum(peak_acc_samples, peaks[1]).tolist(), 'jerk': jerk.tolist()},
        cycle_s=T,
        crank=stats,
        crank_at_paper_timing={k: at_paper_timing(v) for k, v in stats.items()},
        total_length_mm=mech.total_length,
    )


def _stage(front: Front, stage: str) -> StageResult:
    if front.F.shape[0] == 0:
        raise SynthesisError(f'{stage}: empty Pareto front')
    return StageResult(front=front, gra=gra_c(front.X, front.F))


DEFAULT_LIMITS = ServoLimits()


@dataclass(frozen=True)
class Requirements:
    """What the selected mechanism must meet, besides the synthesis constraints.

    Smoothness limits are angular velocity and acceleration standard deviations at 12 s per
    double cycle (rescaled to other cycle times); the defaults are the paper's GRA-C figures
    (Tables 9 and 10), so a selection is only accepted when it is no worse than the paper.
    None switches a limit off.
    """

    rmse_mm: float = 0.74
    key_error_mm: float = 0.05
    crank_clearance_mm: float = 60.0  # Eq. 16: yA - L1 > clearance
    collision_mm: float = COLLISION_TOLERANCE_MM  # below the conveyor plane at P, or the crate's rim
    limits: ServoLimits | None = DEFAULT_LIMITS  # the servos' limits on the dense profile
    vel_std: float | None = prof.REF_VEL_STD
    acc_std: float | None = prof.REF_ACC_STD
    max_reversals: int = 4
    screen_candidates: int = 8  # stage-1 candidates screened by a short stage 2
    screen_pop: int = 40
    screen_gens: int = 40
    stage2_tries: int = 10  # stage-2 candidates fitted, in G-C order, before giving up
    stage1_tries: int = 3  # full stage-2 runs on screened stage-1 candidates


def requirement_checks(metrics: dict[str, Any], req: Requirements) -> list[dict[str, Any]]:
    """Every requirement with its figure, its limit and whether it is met (dense profile)."""
    out: list[dict[str, Any]] = []

    def add(name: str, value: float, limit: float, unit: str, met: bool, text: str) -> None:
        out.append(dict(name=name, value=value, limit=limit, unit=unit, met=bool(met), text=text))

    add('assembles', float(metrics['assembles']), 1.0, '', metrics['assembles'],
        'linkage does not assemble over the whole cycle')
    add('rmse', metrics['rmse_mm'], req.rmse_mm, 'mm', metrics['rmse_mm'] <= req.rmse_mm,
        f"path RMSE {metrics['rmse_mm']:.3f} mm > {req.rmse_mm} mm")
    add('key_points', metrics['key_max_error_mm'], req.key_error_mm, 'mm',
        metrics['key_max_error_mm'] <= req.key_error_mm,
        f"key point error {metrics['key_max_error_mm']:.3f} mm > {req.key_error_mm} mm")
    for crank, n in metrics['reversals'].items():
        add(f'reversals_{crank}', n, req.max_reversals, '', n <= req.max_reversals,
            f'{crank} reverses {n} times > {req.max_reversals}')
    if 'crank_clearance_mm' in metrics:
        c = metrics['crank_clearance_mm']
        add('crank_clearance', c, req.crank_clearance_mm, 'mm', c > req.crank_clearance_mm,
            f'clearance yA - L1 = {c:.2f} mm, not above {req.crank_clearance_mm} mm')
    for where, depth in metrics.get('collision_mm', {}).items():
        what = 'the conveyor plane at P' if where == 'conveyor' else "the crate's rim"
        add(f'collision_{where}', depth, req.collision_mm, 'mm', depth <= req.collision_mm,
            f'the suction cup passes {depth:.2f} mm below {what} (limit {req.collision_mm} mm)')
    if req.limits is not None and 'servo_peaks' in metrics:
        lim = {'velocity': (req.limits.max_velocity, 'rad/s'), 'acceleration': (req.limits.max_acceleration, 'rad/s^2'),
               'jerk': (req.limits.max_jerk, 'rad/s^3')}
        for what, peaks in metrics['servo_peaks'].items():
            top, unit = lim[what]
            for crank, v in zip(('theta1', 'theta5'), peaks, strict=True):
                add(f'servo_{what}_{crank}', v, top, unit, v <= top * (1 + 1e-9),
                    f'{crank} {what} {v:.3f} {unit} > servo limit {top:g} {unit}')
    for crank, st in metrics['crank_at_paper_timing'].items():
        if req.vel_std is not None:
            add(f'vel_std_{crank}', st['vel_std'], req.vel_std, 'rad/s', st['vel_std'] <= req.vel_std,
                f"{crank} velocity std {st['vel_std']:.3f} rad/s > {req.vel_std}")
        if req.acc_std is not None:
            add(f'acc_std_{crank}', st['acc_std'], req.acc_std, 'rad/s^2', st['acc_std'] <= req.acc_std,
                f"{crank} acceleration std {st['acc_std']:.3f} rad/s^2 > {req.acc_std}")
    return out


def requirement_failures(metrics: dict[str, Any], req: Requirements) -> list[str]:
    """Names of the requirements a verified mechanism misses, with their figures (empty: all met)."""
    return [c['text'] for c in requirement_checks(metrics, req) if not c['met']]


class InfeasibleLayoutError(SynthesisError):
    """Stage 1 found pivots for the path, but no mechanism built on them meets the synthesis
    constraints: the layout is valid input that this linkage cannot serve (exit 3, not 2)."""


def _mechanism(s1: Stage1Choice, x2: np.ndarray, ev2: Any, j: int) -> Mechanism:
    L3, L6, alpha, beta = (float(v) for v in x2)
    return Mechanism(xA=s1.xA, yA=s1.yA, L1=s1.L1, L2=s1.L2, L3=L3, L4=float(ev2.L4[j]), L5=float(ev2.L5[j]),
                     L6=L6, alpha=alpha, beta=beta, assembly=int(ev2.assembly[j]))


def _screen_stage1(path: DesiredPath, ev1: Any, i: int, synth: SynthesisSettings, req: Requirements) -> bool:
    """Whether a short stage 2 on top of stage-1 candidate i finds any feasible mechanism (the
    smoothness limit included)."""
    short = replace(synth, pop_size=req.screen_pop, n_gen=req.screen_gens)
    try:
        run_nsga2(Stage2Problem(path, Stage1Choice.from_eval(ev1, i), short), short, 'screen')
    except SynthesisError:
        return False
    return True


def _stage2_pick(path: DesiredPath, s1: Stage1Choice, synth: SynthesisSettings, profile_settings: prof.ProfileSettings,
                 req: Requirements, progress: ProgressFn | None) -> dict[str, Any]:
    """Stage 2 on top of s1, then the best G-C candidate whose fitted profile meets the requirements."""
    front2 = run_nsga2(Stage2Problem(path, s1, synth), synth, 'stage2', progress)
    st2 = _stage(front2, 'stage2')
    ev2 = evaluate_stage2(path, s1, front2.X, synth)
    tried: list[dict[str, Any]] = []
    best: dict[str, Any] | None = None
    for j in (int(j) for j in st2.gra.ranking[:max(1, req.stage2_tries)]):
        mech = _mechanism(s1, front2.X[j], ev2, j)
        try:
            cp = fit_profile(path, mech, s1.theta1, ev2.theta5[j], profile_settings)
        except (np.linalg.LinAlgError, ValueError) as exc:  # a degenerate candidate: the next one
            tried.append(dict(index=j, gc_index=float(st2.gra.gc_index[j]),
                              failures=[f'no crank profile could be fitted ({exc})']))
            continue
        metrics = verify(path, mech, cp)
        fails = requirement_failures(metrics, req)
        tried.append(dict(index=j, gc_index=float(st2.gra.gc_index[j]), failures=fails))
        if progress is not None:
            progress('profile', len(tried), req.stage2_tries)
        if best is None or (not fails and best['failures']):
            best = dict(stage=st2, index=j, mech=mech, profile=cp, metrics=metrics, failures=fails,
                        branch=int(ev2.branch[j]))
        if not fails:
            break
    if best is None:
        raise SynthesisError('profile: ' + '; '.join(f"#{t['index']}: {t['failures'][0]}" for t in tried))
    best['tried'] = tried
    return best


def synthesize(path: DesiredPath, synth: SynthesisSettings, profile_settings: prof.ProfileSettings,
               progress: ProgressFn | None = None, requirements: Requirements | None = None) -> SynthesisResult:
    """Both NSGA-II stages with GRA-C picks, profiles fitted and verified against the requirements.

    The paper picks stage 1 by GRA-C alone. But whether crank FE can turn evenly depends on the
    stage-1 pivot, which stage 1's objectives cannot see; with the smoothness limit of stage 2
    (SynthesisSettings.vel_std_limit) the GRA-C pivot may leave stage 2 nothing feasible. Then
    stage-1 candidates spread along the front are screened with a short stage 2, and the one with
    the highest G-C index among those that admit a feasible stage 2 is taken. The same screened
    candidates are tried next when no stage-2 candidate on the first pivot meets the requirements
    (crank AB's motion is fixed by stage 1, and it may turn between the points). When no stage 2
    is feasible on any of them: without the smoothness limit again where the requirements do not
    include it, else InfeasibleLayoutError.
    """
    # The paper's smoothness figures are for a profile that never stops; with the stops that
    # vertical grasp and release need they are reported, not required.
    stops = profile_settings.stops
    req = requirements or Requirements(max_reversals=synth.max_reversals,
                                       vel_std=None if stops else synth.vel_std_limit,
                                       acc_std=None if stops else prof.REF_ACC_STD)
    front1 = run_nsga2(Stage1Problem(path, synth), synth, 'stage1', progress)
    st1 = _stage(front1, 'stage1')
    ev1 = evaluate_stage1(path, front1.X, synth)
    first = st1.gra.best
    n = front1.X.shape[0]
    screen: list[dict[str, Any]] = []

    def stage1_order() -> Iterator[int]:
        """The GRA-C pick (when a short stage 2 finds it feasible), then, only when needed,
        stage-1 candidates spread along the front that a short stage 2 finds feasible, in G-C order."""
        first_ok = req.screen_candidates <= 0 or _screen_stage1(path, ev1, first, synth, req)
        if first_ok:
            yield first
        else:
            screen.append(dict(index=first, gc_index=float(st1.gra.gc_index[first]), feasible=False))
        if req.screen_candidates <= 0:
            return
        picks = [int(i) for i in np.linspace(0, n - 1, req.screen_candidates).round()]
        others = list(dict.fromkeys(i for i in picks if i != first))
        for k, i in enumerate(others):
            screen.append(dict(index=i, gc_index=float(st1.gra.gc_index[i]),
                               feasible=_screen_stage1(path, ev1, i, synth, req)))
            if progress is not None:
                progress('screen', k + 1, len(others))
        feasible = [r['index'] for r in sorted(screen, key=lambda r: -r['gc_index'])
                    if r['feasible'] and r['index'] != first]
        yield from feasible
        if not first_ok and not feasible:
            yield first

    attempts: list[dict[str, Any]] = []
    result: dict[str, Any] | None = None
    i1 = first
    for i in islice(stage1_order(), max(1, req.stage1_tries)):
        try:
            cand = _stage2_pick(path, Stage1Choice.from_eval(ev1, i), synth, profile_settings, req, progress)
        except SynthesisError as exc:
            attempts.append(dict(index=i, gc_index=float(st1.gra.gc_index[i]), failures=[str(exc)]))
            continue
        attempts.append(dict(index=i, gc_index=float(st1.gra.gc_index[i]), failures=cand['failures']))
        if result is None or len(cand['failures']) < len(result['failures']):
            result, i1 = cand, i
        if not cand['failures']:
            break
    if result is None:
        why = ('stage2: no feasible mechanism on any stage-1 candidate tried: '
               + '; '.join(f"#{a['index']}: {a['failures'][0]}" for a in attempts))
        if synth.vel_std_limit is not None and req.vel_std is None:
            # The limit is the paper's smoothness figure on its own path (Table 9): a preference
            # where the cell's requirements do not include it (a profile with stops). On another
            # path it may admit nothing; then the synthesis runs again without it, and says so.
            res = synthesize(path, replace(synth, vel_std_limit=None), profile_settings, progress, req)
            sel = dict(res.metrics['selection'], vel_std_limit_lifted=dict(limit=synth.vel_std_limit, reason=why))
            return replace(res, metrics=dict(res.metrics, selection=sel))
        raise InfeasibleLayoutError(why)
    s1 = Stage1Choice.from_eval(ev1, i1)
    fails = result['failures']
    metrics = dict(result['metrics'], requirements_met=not fails, requirement_failures=fails,
                   requirement_checks=requirement_checks(result['metrics'], req),
                   selection=dict(stage1=i1, stage1_gra_c=first, stage1_screen=screen, stage1_tried=attempts,
                                  stage2=result['index'], stage2_gra_c=result['stage'].gra.best,
                                  stage2_tried=result['tried']))
    st1 = StageResult(front=st1.front, gra=st1.gra, selected=i1)
    st2 = StageResult(front=result['stage'].front, gra=result['stage'].gra, selected=result['index'])
    return SynthesisResult(path=path, mechanism=result['mech'], branch_ab=s1.branch, branch_fe=result['branch'],
                           stage1=st1, stage2=st2, profile=result['profile'], metrics=metrics, synthesis=synth,
                           profile_settings=profile_settings)


def mechanism_angles(path: DesiredPath, mech: Mechanism, branch_ab: int,
                     branch_fe: int) -> tuple[np.ndarray, np.ndarray]:
    """Crank angles theta1, theta5 at the desired points for a given (e.g. rounded) mechanism."""
    sames = _same_as_next(path)
    s1 = dyad_inverse(mech.A[None], path.xy, sames, np.array([float(branch_ab)]), lengths=(mech.L1, mech.L2))
    theta1 = s1.theta[0]
    B = mech.A + mech.L1 * np.column_stack([np.cos(theta1), np.sin(theta1)])
    theta2 = np.arctan2(path.xy[:, 1] - B[:, 1], path.xy[:, 0] - B[:, 0])
    D = B + mech.L3 * np.column_stack([np.cos(theta2 + mech.beta), np.sin(theta2 + mech.beta)])
    s5 = dyad_inverse(mech.F[None], D, sames, np.array([float(branch_fe)]), lengths=(mech.L5, mech.L4))
    return theta1, s5.theta[0]


def cycle_profile(path: DesiredPath, cp: CrankProfile) -> CycleProfile:
    """The fitted profile as a streamable cycle: samples closed at the cycle end, P/M/N events."""
    tl = cp.timeline
    kop = cp.knots.knot_of_point
    s = cp.samples
    winds = np.array(cp.winds)
    t = np.append(s.t, tl.cycle_s)
    pos = np.concatenate([s.theta, s.theta[:, :1] + winds[:, None]], axis=1)
    vel = np.concatenate([s.omega, s.omega[:, :1]], axis=1)
    acc = np.concatenate([s.alpha, s.alpha[:, :1]], axis=1)
    events = []
    for name, point in (('pick:P', 0), ('place:M', path.place_m), ('pick:P', path.boundary), ('place:N', path.place_n)):
        k = int(kop[point])
        events.append(CycleEvent(t=float(tl.knot_t[k]), name=name, dwell_s=float(tl.depart_t[k] - tl.knot_t[k])))
    events.sort(key=lambda e: e.t)
    return CycleProfile(t=t, pos=pos, vel=vel, acc=acc, events=tuple(events))


def profile_for_mechanism(path: DesiredPath, mech: Mechanism, branch_ab: int, branch_fe: int,
                          settings: prof.ProfileSettings) -> tuple[CrankProfile, dict[str, Any]]:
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
