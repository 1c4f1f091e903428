"""Crank angles along straight chords through the stops at P, M and N.

Near a stop the suction cup moves along the chord to the stop (vertical at P, M and N); the crank
angles there come from closed-form inverse kinematics of the two dyads (`chord_ik`), which also
holds at the singular pose at P, where Newton steps on the Jacobian stall.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..linkage.bounds import COLLISION_TOLERANCE_MM, CellBounds, collision_depths
from ..linkage.kinematics import Mechanism, forward
from ..linkage.path import DesiredPath
from . import splines


def point_error_fn(mech: Mechanism, path: DesiredPath) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    def err(th1: np.ndarray, th5: np.ndarray) -> np.ndarray:
        return forward(mech, th1, th5).C - path.xy

    return err


def crank_jacobian(mech: Mechanism, th1: np.ndarray, th5: np.ndarray, eps: float = 1e-6) -> np.ndarray:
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
        jac = crank_jacobian(mech, th[0], th[1])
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
    # Both branches of dyad AB-BC at once (m, 2), then both of FE-ED for each (m, 2, 2): the
    # candidates in the order (AB branch, FE branch) = 00, 01, 10, 11.
    B = mech.A + mech.L1 * np.stack([np.cos(th1c), np.sin(th1c)], axis=-1)  # (m, 2, 2)
    th3 = np.arctan2(T[:, None, 1] - B[..., 1], T[:, None, 0] - B[..., 0]) + mech.beta
    D = B + mech.L3 * np.stack([np.cos(th3), np.sin(th3)], axis=-1)
    th5c, ok5, _ = _two_circle_angles(mech.F, D.reshape(-1, 2), mech.L5, mech.L4)
    th5c, ok5 = th5c.reshape(-1, 2, 2), ok5.reshape(-1, 2)
    E = mech.F + mech.L5 * np.stack([np.cos(th5c), np.sin(th5c)], axis=-1)  # (m, 2, 2, 2)
    be, bd = E - B[:, :, None], (D - B)[:, :, None]
    cross = be[..., 0] * bd[..., 1] - be[..., 1] * bd[..., 0]
    side = np.where(cross >= 0, 1, -1)
    dist = np.hypot(be[..., 0], be[..., 1])
    asm = (dist > abs(mech.L3 - mech.L4)) & (dist < mech.L3 + mech.L4)
    flat = np.abs(bd[..., 0] * be[..., 1] - bd[..., 1] * be[..., 0]) < 1e-9 * np.maximum(dist, 1.0) * mech.L3
    ok = ok1[:, None, None] & ok5[..., None] & asm & ((side == mech.assembly) | flat)
    cand = np.stack([np.broadcast_to(th1c[:, :, None], th5c.shape), th5c], axis=-1).reshape(-1, 4, 2)
    valid = ok.reshape(-1, 4)
    out = _continue_branches(cand, valid, th_far)
    if out is None:
        return np.zeros((2, s_req.size)), False
    if np.abs(out[0] - th_far).max() > 1e-6 or np.abs(out[-1] - th_stop).max() > 1e-5:
        return np.zeros((2, s_req.size)), False
    idx = grid.size - 1 - np.searchsorted(grid[::-1], s_req)
    return out[idx].T.copy(), True


def _continue_branches(cand: np.ndarray, valid: np.ndarray, start: np.ndarray) -> np.ndarray | None:
    """Along the grid, the candidate (cand (m, 4, 2), valid (m, 4)) nearest the previous angles,
    each shifted by whole turns to the previous ones, from start; None where none is valid or
    the nearest jumps by more than 0.25 rad.

    Sequential by nature, but the branch seldom changes: each run of rows is predicted along the
    branch last taken, then every row of it is checked against the rule (_step_rows) in one
    vectorised step, which takes the rows up to the first that the prediction gets wrong; that
    row is stepped on its own (_step_row: its predecessor is right), and a new run starts after
    it. The checks are the rule's IEEE operations, so the angles are those of a row-by-row loop
    to the bit.
    """
    m = cand.shape[0]
    out = np.empty((m, 2))
    prev = np.array(start, dtype=float)
    i, run = 0, 64
    while i < m:
        k = _step_row(cand[i], valid[i], prev)
        if k is None:
            return None
        prev = out[i] = cand[i, k] + _TWO_PI * _turns(prev - cand[i, k])
        i += 1
        if i == m:
            break
        # The run predicted along branch k: whole turns from row to row as the branch wraps.
        j = min(m, i + run)
        r = cand[i:j, k]
        n = _turns(prev - r[0]) + np.concatenate([np.zeros((1, 2)), np.cumsum(_turns(r[:-1] - r[1:]), axis=0)])
        pred = r + _TWO_PI * n
        prevs = np.concatenate([prev[None], pred[:-1]])
        got, best = _step_rows(cand[i:j], valid[i:j], prevs)
        right = (best <= 0.25) & (got == pred).all(axis=1)
        f = int(np.argmin(right)) if not right.all() else right.size
        out[i:i + f] = pred[:f]
        i += f
        if f:
            prev = out[i - 1]
        # Row i (where the prediction failed) is stepped on its own next: the branch changes
        # there. Runs grow while predictions hold and restart short where they do not.
        run = 2 * run if f == right.size else 16
    return out


_TWO_PI = 2 * np.pi


def _turns(x: np.ndarray) -> np.ndarray:
    """round(x / 2 pi), ties to even as Python's round, as +0.0 where Python's int would be 0."""
    return np.round(x / _TWO_PI) + 0.0


def _step_row(cand: np.ndarray, valid: np.ndarray, prev: np.ndarray) -> int | None:
    """Which of one row's candidates (4, 2) is nearest prev (2,) after whole turns, or None."""
    shifted = cand + _TWO_PI * _turns(prev - cand)
    jump = np.where(valid, np.abs(shifted - prev).max(axis=1), np.inf)
    k = int(np.argmin(jump))  # the first of equals
    if np.isnan(jump[k]):
        raise ValueError('crank angle candidate is not a number')
    return None if jump[k] > 0.25 else k


def _step_rows(cand: np.ndarray, valid: np.ndarray, prevs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """_step_row for many rows (n, 4, 2) at once, each from its own previous angles (n, 2): the
    angles taken (n, 2) and their jumps (n,) (inf: none valid)."""
    shifted = cand + _TWO_PI * _turns(prevs[:, None, :] - cand)
    jump = np.where(valid, np.abs(shifted - prevs[:, None, :]).max(axis=2), np.inf)
    k = np.argmin(jump, axis=1)
    rows = np.arange(cand.shape[0])
    return shifted[rows, k], jump[rows, k]


SINGULAR_PROBE = np.array([1e-3, 4e-3])  # sigma values where the growth from a stop is measured


def _chord_angles(mech: Mechanism, pc: ChordPiece, sigma: np.ndarray) -> tuple[np.ndarray, bool]:
    return chord_ik(mech, pc.c_stop, pc.c_far, pc.th_stop, pc.th_far, sigma)


def chord_pieces(mech: Mechanism, knots: splines.Knots, tl: splines.Timeline, y: np.ndarray,
                  winds: tuple[float, float]) -> tuple[list[ChordPiece], np.ndarray]:
    """Chord pieces at the stops (P, M, N) and the knot velocities they fix (NaN elsewhere).

    A joint-space cubic between a stop and its neighbour may sweep the cup several mm below P or
    the crate's rim; on the chord it cannot. A piece is used only where inverse kinematics holds
    all along the chord and both cranks move monotonically on it (no reversal added).
    """
    K = knots.key.size
    stops = {int(k) for k in knots.stop_knots}
    delta = splines.knot_steps(y, np.asarray(winds, dtype=float))
    spl = splines.fit_splines(knots, tl, y, np.asarray(winds))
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
                g = np.linalg.solve(crank_jacobian(mech, th_far[:1], th_far[1:])[0], pc.c_far - pc.c_stop)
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


def clear_far_velocities(mech: Mechanism, knots: splines.Knots, tl: splines.Timeline, y: np.ndarray,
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
    delta = splines.knot_steps(y, w_all)
    spl = splines.fit_splines(knots, tl, y, w_all)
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
                if splines._bad_steps(delta, wa, wb)[:, [step, nxt]].any():
                    continue
                th = (y[:, step, None] + dl[:, None] * (3 * u**2 - 2 * u**3) + a[:, None] * (u - 2 * u**2 + u**3)
                      + b[:, None] * (u**3 - u**2))
                pose = forward(mech, th[0], th[1])
                if pose.assembles.all() and max(collision_depths(pose.C, cell).values()) <= COLLISION_TOLERANCE_MM:
                    out[:, far] = vf / h
                    out[:, k] = 0.0
                    break
    return out


def sample_chords(mech: Mechanism, tl: splines.Timeline, pieces: list[ChordPiece],
                  samples: splines.Samples) -> splines.Samples:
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
    return splines.Samples(t=samples.t, theta=th, omega=om, alpha=al)
