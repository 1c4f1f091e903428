"""Knot timing and the relaxed fit: the smoothness cost of the step times, its exact gradient
(one adjoint solve of the moment equations), the L-BFGS timing and the relaxation of the
secondary knots within a path-error budget.

The smoothness measure is the variance of angular velocity and acceleration over the cycle, each
scaled by the paper's GRA-C figures (0.91 rad/s, 3.95 rad/s^2 at 12 s per double cycle), summed
over both cranks.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from ..linkage.kinematics import count_reversals
from .splines import (
    RIDGE_MM_PER_RAD,
    Knots,
    MomentBlocks,
    SplineLayout,
    Timeline,
    block_matrix,
    block_rhs,
    block_solve,
    direction_masks,
    fit_splines,
    knot_steps,
    moment_blocks,
    reference_scales,
    spline_layout,
)

# Weight of the reversal penalty, and the speed floor it asks for: on a step where the crank
# must not turn, its speed stays above this fraction of the step's mean speed. A bare sign
# condition is not enough: on a step of a few thousandths of a degree a dip of 1e-4 rad/s below
# zero costs nothing yet adds two reversals.
REVERSAL_PENALTY = 100.0
MIN_SPEED_FRACTION = 0.2


@dataclass(frozen=True)
class _Model:
    """What the smoothness cost of one knot layout, angle steps and cycle needs besides the step
    times: set up once for the many step times an optimisation tries."""

    blocks: MomentBlocks
    delta: np.ndarray  # (C, K)
    abs_delta: np.ndarray
    floor: np.ndarray  # (C, K) MIN_SPEED_FRACTION |delta|: the speed floor times the step time
    mean_v2: np.ndarray  # (1, C) squared mean velocity (winds / T)^2
    cycle_s: float
    acc_cap: float | None
    direction: np.ndarray  # (C, K)
    mask: np.ndarray  # (C, K, 3)


def _model(layout: SplineLayout, delta: np.ndarray, winds: np.ndarray, cycle_s: float,
           acc_cap: float | None) -> _Model:
    d, mask = direction_masks(delta)
    abs_delta = np.abs(delta)
    return _Model(blocks=moment_blocks(layout), delta=delta, abs_delta=abs_delta,
                  floor=MIN_SPEED_FRACTION * abs_delta, mean_v2=(winds[None, :] / cycle_s) ** 2, cycle_s=cycle_s,
                  acc_cap=acc_cap, direction=d, mask=mask)


@dataclass(frozen=True)
class _CostParts:
    """The smoothness cost of a batch of step times and what its gradient needs."""

    cost: np.ndarray  # (B,)
    A: np.ndarray  # (B, n_blocks, size, size) the moment equations' blocks
    m0: np.ndarray  # (B, C, K) moments at the start of each step
    m1: np.ndarray  # ... and at its end
    m_sum: np.ndarray  # 2 m0 + m1
    m_diff: np.ndarray  # m1 - m0
    abs_m0: np.ndarray
    abs_m1: np.ndarray
    b: np.ndarray  # velocity on a step: omega(u) = b + p u + q u^2, u in [0, 1]
    p: np.ndarray
    q: np.ndarray
    v2: np.ndarray  # int_0^1 omega^2 du
    a2: np.ndarray  # 3 int_0^1 alpha^2 du
    u_ext: np.ndarray  # where omega has its extremum inside the step (clipped to the step)
    u_ext2: np.ndarray  # its square
    short: np.ndarray  # (B, C, K, 3) speed below the floor, where the direction is prescribed
    over: np.ndarray  # (B, C, K) knot acceleration above the cap


def _cost_parts(model: _Model, h: np.ndarray) -> _CostParts:
    mb, delta = model.blocks, model.delta
    A = block_matrix(mb, h)
    m = block_solve(mb, A, block_rhs(mb, h, delta))
    m0, m1 = m[:, :, mb.left], m[:, :, mb.right]
    hh = h[:, None, :]
    m_sum, m_diff = 2 * m0 + m1, m1 - m0
    b = delta[None] / hh - hh * m_sum / 6
    p = m0 * hh
    q = m_diff * hh / 2
    v2 = b**2 + p**2 / 3 + q**2 / 5 + b * p + 2 * b * q / 3 + p * q / 2
    a2 = m0**2 + m0 * m1 + m1**2
    int_v2 = (hh * v2).sum(axis=2)
    int_a2 = (hh * a2 / 3).sum(axis=2)
    T = model.cycle_s
    var_v = int_v2 / T - model.mean_v2
    var_a = int_a2 / T
    vs, as_ = reference_scales(T)
    cost = (var_v / vs**2 + var_a / as_**2).sum(axis=1)
    u_ext = np.clip(np.divide(-p, 2 * q, out=np.zeros_like(q), where=q != 0), 0.0, 1.0)
    u_ext2 = u_ext**2
    v = np.stack([b, b + p + q, b + p * u_ext + q * u_ext2], axis=-1) * model.direction[None, ..., None]
    floor = model.floor[None, ..., None] / hh[..., None]
    short = np.minimum(v - floor, 0.0) * model.mask[None]
    cost += REVERSAL_PENALTY * (short**2).sum(axis=(1, 2, 3)) / vs**2
    abs_m0, abs_m1 = np.abs(m0), np.abs(m1)
    if model.acc_cap is not None:
        # A cubic's acceleration is linear on each piece: its peaks are the knot moments.
        over = np.maximum(np.maximum(abs_m0, abs_m1) - model.acc_cap, 0.0)
        cost += REVERSAL_PENALTY * (over**2).sum(axis=(1, 2)) / as_**2
    else:
        over = np.zeros_like(m0)
    return _CostParts(cost=cost, A=A, m0=m0, m1=m1, m_sum=m_sum, m_diff=m_diff, abs_m0=abs_m0, abs_m1=abs_m1,
                      b=b, p=p, q=q, v2=v2, a2=a2, u_ext=u_ext, u_ext2=u_ext2, short=short, over=over)


def timing_costs(knots: Knots, layout: SplineLayout, h: np.ndarray, delta: np.ndarray, winds: np.ndarray,
                 cycle_s: float, acc_cap: float | None = None) -> np.ndarray:
    """Smoothness cost for a batch of step times h (B, K): exact integrals per cubic piece.

    var(omega) = (1/T) int theta'^2 dt - (wind/T)^2 and var(alpha) = (1/T) int theta''^2 dt (the
    mean acceleration is zero: the velocity returns to its start), summed over the cranks, each
    scaled by the paper's figures; plus the reversal penalty (speed below a floor on steps where
    the direction is prescribed) and the penalty on knot accelerations above acc_cap.
    """
    return _cost_parts(_model(layout, delta, winds, cycle_s, acc_cap), h).cost


def timing_cost_grad(layout: SplineLayout, h: np.ndarray, delta: np.ndarray, winds: np.ndarray, cycle_s: float,
                     acc_cap: float | None = None) -> tuple[float, np.ndarray]:
    """timing_costs for one set of step times h (K,) and its exact gradient d cost / d h (K,).

    The moments depend on h through A(h) m = r(h); their part of the gradient comes from one
    adjoint solve A lambda = d cost / d m (A is symmetric), not from a solve per step.
    """
    return _cost_grad(_model(layout, delta, winds, cycle_s, acc_cap), h)


def _cost_grad(model: _Model, h: np.ndarray) -> tuple[float, np.ndarray]:
    c = _cost_parts(model, h[None])
    m0, m1, b, p, q, u, u2 = c.m0[0], c.m1[0], c.b[0], c.p[0], c.q[0], c.u_ext[0], c.u_ext2[0]
    delta, mb = model.delta, model.blocks
    T = model.cycle_s
    vs, as_ = reference_scales(T)
    wv, wa = 1.0 / (T * vs**2), 1.0 / (T * as_**2)
    wvh, wah = wv * h, wa * h
    # Upstream gradients per step (C, K): d cost / d b, p, q, and h, m0, m1 directly.
    g_b = wvh * (2 * b + p + 2 * q / 3)
    g_p = wvh * (2 * p / 3 + b + q / 2)
    g_q = wvh * (2 * q / 5 + 2 * b / 3 + p / 2)
    g_h = wv * c.v2[0] + wa * c.a2[0] / 3
    m_sum, m_sum1 = c.m_sum[0], m0 + 2 * m1
    g_m0 = wah * m_sum / 3
    g_m1 = wah * m_sum1 / 3
    # Reversal penalty. At an inner extremum d omega / d u = 0, so u_ext's own change adds nothing.
    g_v = 2 * REVERSAL_PENALTY * c.short[0] / vs**2  # (C, K, 3), d cost / d (signed) v
    g_s = g_v * model.direction[..., None]  # d cost / d v
    g_b += g_s.sum(axis=-1)
    g_p += g_s[..., 1] + g_s[..., 2] * u
    g_q += g_s[..., 1] + g_s[..., 2] * u2
    h2 = h**2
    g_h += g_v.sum(axis=-1) * MIN_SPEED_FRACTION * model.abs_delta / h2
    if model.acc_cap is not None:
        g_o = 2 * REVERSAL_PENALTY * c.over[0] / as_**2
        first = c.abs_m0[0] >= c.abs_m1[0]
        g_m0 += np.where(first, g_o * np.sign(m0), 0.0)
        g_m1 += np.where(first, 0.0, g_o * np.sign(m1))
    # b, p, q from h, m0, m1.
    g_h += g_b * (-delta / h2 - m_sum / 6) + g_p * m0 + g_q * c.m_diff[0] / 2
    g_m0 += g_b * (-h / 3) + g_p * h - g_q * h / 2
    g_m1 += g_b * (-h / 6) + g_q * h / 2
    g_m = np.zeros((1, delta.shape[0], mb.n_blocks * mb.size))
    g_m[0][:, mb.left] += g_m0  # each position holds a moment once
    g_m[0][:, mb.right] += g_m1
    lam = block_solve(mb, c.A, g_m)[0]  # (C, padded moments)
    # d cost / d h_k through m: lambda . (d r / d h_k - d A / d h_k m).
    lL, lR = lam[:, mb.left], lam[:, mb.right]
    g_h += -6 * delta / h2 * (lL - lR) - (lL * m_sum + lR * m_sum1)
    return float(c.cost[0]), g_h.sum(axis=0)


def optimise_durations(knots: Knots, y: np.ndarray, winds: tuple[float, float], motion_s: float,
                       h0: np.ndarray, maxiter: int = 300, acc_cap: float | None = None) -> np.ndarray:
    """Knot step times that minimise the smoothness cost (softmax-parametrised, sum fixed)."""
    layout = spline_layout(knots)
    w = np.asarray(winds, dtype=float)
    delta = knot_steps(y, w)
    cycle_s = motion_s + float(knots.dwell_s.sum())
    z0 = np.log(h0 / motion_s)
    model = _model(layout, delta, w, cycle_s, acc_cap)

    def durations(z: np.ndarray) -> np.ndarray:
        e = np.exp(z - z.max())
        return motion_s * e / e.sum()

    def fun(z: np.ndarray) -> tuple[float, np.ndarray]:
        h = durations(z)
        c, g = _cost_grad(model, h)
        return c, h * (g - (g @ h) / motion_s)  # through the softmax

    res = minimize(fun, z0, jac=True, method='L-BFGS-B', bounds=[(zi - 4.0, zi + 4.0) for zi in z0],
                   options={'maxiter': maxiter})
    best = res.x if res.fun <= fun(z0)[0] else z0
    return durations(best)


PathErrorFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class RelaxedFit:
    y: np.ndarray  # (2, K) knot angles after relaxation
    rmse_mm: float
    weight: float  # the path-error weight mu that met the budget (inf: no relaxation)


def relax_knots(knots: Knots, tl: Timeline, y0: np.ndarray, winds: tuple[float, float], point_error: PathErrorFn,
                jac: np.ndarray, path_xy: np.ndarray, rmse_target: float, n_samples: int) -> RelaxedFit:
    """Move the secondary knots to smooth both cranks, keeping the path RMSE within budget.

    Linear least squares in the knot offsets delta (the spline is linear in its knot values):
    minimise sum_c var(omega_c)/v^2 + var(alpha_c)/a^2 + mu * |J delta|^2 / (n e^2), with J the
    forward-kinematics Jacobian at the secondary points. mu is bisected so that the true
    (nonlinear) RMSE over all points just meets the budget.
    point_error(theta1_pts, theta5_pts) -> (n, 2) error of C at every point.
    """
    K = y0.shape[1]
    free = np.flatnonzero(~knots.key)
    nf = free.size
    n_pts = path_xy.shape[0]

    def rmse_of(y: np.ndarray) -> float:
        e = point_error(y[0][knots.knot_of_point], y[1][knots.knot_of_point])
        return float(np.sqrt((e**2).sum(axis=1).mean()))

    def reversals(y: np.ndarray) -> np.ndarray:
        closed = np.concatenate([y, y[:, :1] + np.asarray(winds)[:, None]], axis=1)
        return count_reversals(closed)

    base_rev = reversals(y0)

    def acceptable(y: np.ndarray, r: float) -> bool:
        # Relaxing must not make a crank turn where the exact angles do not.
        return r <= rmse_target and bool((reversals(y) <= base_rev).all())

    base = rmse_of(y0)
    if nf == 0 or rmse_target <= base:
        return RelaxedFit(y=y0, rmse_mm=base, weight=float('inf'))
    # Basis: samples of value/velocity/acceleration for each free knot (unit offsets), linear in y.
    t = np.arange(n_samples) * (tl.cycle_s / n_samples)
    vs, as_ = reference_scales(tl.cycle_s)
    scale_v = vs * np.sqrt(n_samples)
    scale_a = as_ * np.sqrt(n_samples)

    def center(a: np.ndarray) -> np.ndarray:
        return a - a.mean(axis=0, keepdims=True)

    # The response to a unit offset of one knot is the same for both cranks (same knot times).
    unit_y = np.zeros((nf, K))
    unit_y[np.arange(nf), free] = 1.0
    _, Bv, Ba = fit_splines(knots, tl, unit_y, np.zeros(nf)).evaluate(t)
    Bv = center(Bv.T) / scale_v
    Ba = center(Ba.T) / scale_a
    _, om0, al0 = fit_splines(knots, tl, y0, np.asarray(winds)).evaluate(t)
    r_v = [-center(om0[c]) / scale_v for c in range(2)]
    r_a = [-center(al0[c]) / scale_a for c in range(2)]
    # Unknowns: [delta_theta1 (nf), delta_theta5 (nf)].
    smooth_M = np.zeros((4 * n_samples, 2 * nf))
    smooth_M[:n_samples, :nf] = Bv
    smooth_M[n_samples:2 * n_samples, :nf] = Ba
    smooth_M[2 * n_samples:3 * n_samples, nf:] = Bv
    smooth_M[3 * n_samples:, nf:] = Ba
    smooth_r = np.concatenate([r_v[0], r_a[0], r_v[1], r_a[1]])
    H_s = smooth_M.T @ smooth_M
    g_s = smooth_M.T @ smooth_r
    # Path error of C at the free knots: e = J [d1; d5] (2x2 per point).
    Jm = np.zeros((2 * nf, 2 * nf))
    for j in range(nf):
        Jm[2 * j:2 * j + 2, j] = jac[j, :, 0]
        Jm[2 * j:2 * j + 2, nf + j] = jac[j, :, 1]
    # At the stretched and folded poses of dyad AB-BC the Jacobian loses rank: there a knot
    # offset moves C only to second order, which the linear model cannot see. A ridge term
    # (as if every rad of offset cost RIDGE_MM_PER_RAD of path error) keeps offsets in the range
    # where the linear model holds; the bisection below then checks the true error.
    H_e = (Jm.T @ Jm + RIDGE_MM_PER_RAD**2 * np.eye(2 * nf)) / (n_pts * rmse_target**2)

    def solve(mu: float) -> np.ndarray:
        d = np.linalg.solve(H_s + mu * H_e + 1e-12 * np.eye(2 * nf), g_s)
        y = y0.copy()
        y[0, free] += d[:nf]
        y[1, free] += d[nf:]
        return y

    lo, hi = -4.0, 8.0  # log10 mu
    best = (y0, base, float('inf'))
    y_hi = solve(10**hi)
    if not acceptable(y_hi, rmse_of(y_hi)):
        return RelaxedFit(y=y0, rmse_mm=base, weight=float('inf'))
    best = (y_hi, rmse_of(y_hi), 10**hi)
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        y = solve(10**mid)
        r = rmse_of(y)
        if acceptable(y, r):
            hi = mid
            best = (y, r, 10**mid)
        else:
            lo = mid
        if hi - lo < 0.01:
            break
    return RelaxedFit(y=best[0], rmse_mm=best[1], weight=best[2])
