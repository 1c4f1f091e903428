"""Crank profiles: time allocation, relaxed piecewise fit and dense cubic-spline sampling.

The profile of each crank is a cubic spline theta(t) through one knot per distinct path point.
Knots at key points carry the exact inverse-kinematics angles; knots at secondary points may move
("relaxed fit", the paper's Figures 10 and 16) to smooth the motion, within a path-error budget.

Without stop points the spline is periodic over the double cycle (the crank winds by a whole
number of turns, handled as a linear ramp). With stop points the cranks halt at P, M and N: each
stretch between stops is a clamped spline (zero end velocity) and dwells are inserted there.

Both the knot times and the relaxed knot values are optimised. The smoothness measure is the
variance of angular velocity and acceleration over the cycle, each scaled by the paper's GRA-C
figures (0.91 rad/s, 3.95 rad/s^2 at 12 s per double cycle), summed over both cranks.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.optimize import minimize

from .points import DesiredPath

# Reference scales of the smoothness objective (paper Tables 9 and 10, GRA-C, 12 s double cycle).
REF_CYCLE_S = 12.0
REF_VEL_STD = 0.91
REF_ACC_STD = 3.95
RIDGE_MM_PER_RAD = 30.0


@dataclass(frozen=True)
class ProfileSettings:
    """Timing and fitting options. cycle_s is the whole double cycle P->M->P->N->P."""

    cycle_s: float = 12.0
    samples: int = 1440  # dense samples over the double cycle (720 per pick-and-place)
    stop_points: bool = False  # zero crank velocity at P, M and N
    dwell_p_s: float = 0.0
    dwell_m_s: float = 0.0
    dwell_n_s: float = 0.0
    rmse_target_mm: float = 0.70  # budget for the path RMSE over all points (paper: 0.74)
    optimise_timing: bool = True
    relax: bool = True

    def __post_init__(self) -> None:
        if not np.isfinite(self.cycle_s) or self.cycle_s <= 0:
            raise ValueError(f'cycle time must be positive, got {self.cycle_s}')
        for name in ('dwell_p_s', 'dwell_m_s', 'dwell_n_s'):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f'{name} must be >= 0, got {v}')
        if self.total_dwell_s >= 0.8 * self.cycle_s:
            raise ValueError(f'dwells ({self.total_dwell_s:g} s) leave too little of the {self.cycle_s:g} s cycle for motion')
        if self.samples < 720:
            raise ValueError(f'at least 720 samples per cycle are needed, got {self.samples}')
        if not np.isfinite(self.rmse_target_mm) or self.rmse_target_mm < 0:
            raise ValueError(f'rmse target must be >= 0 mm, got {self.rmse_target_mm}')

    @property
    def total_dwell_s(self) -> float:
        # P is visited twice per double cycle (start and sub-cycle boundary).
        return 2 * self.dwell_p_s + self.dwell_m_s + self.dwell_n_s

    @property
    def stops(self) -> bool:
        return self.stop_points or self.total_dwell_s > 0


@dataclass(frozen=True)
class Knots:
    """The distinct points of the cycle as spline knots."""

    knot_of_point: np.ndarray  # (n,)
    point_of_knot: np.ndarray  # (K,)
    key: np.ndarray  # (K,) bool
    stop_knots: np.ndarray  # sorted knot indices where the cranks stop (always includes 0 with stops)
    dwell_s: np.ndarray  # (K,) dwell at each knot


def make_knots(path: DesiredPath, settings: ProfileSettings) -> Knots:
    kop, pok = path.knot_sequence()
    K = pok.size
    key = path.key[pok]
    dwell = np.zeros(K)
    stops = np.array([], dtype=int)
    if settings.stops:
        kp2 = int(kop[path.boundary])
        km, kn = int(kop[path.place_m]), int(kop[path.place_n])
        stops = np.array(sorted({0, kp2, km, kn}))
        dwell[0] = dwell[kp2] = settings.dwell_p_s
        dwell[km] = settings.dwell_m_s
        dwell[kn] = settings.dwell_n_s
    return Knots(knot_of_point=kop, point_of_knot=pok, key=key, stop_knots=stops, dwell_s=dwell)


def winding(theta_points: np.ndarray) -> float:
    """Net crank rotation over the double cycle: a whole number of turns (rad)."""
    turns = (theta_points[-1] - theta_points[0]) / (2 * np.pi)
    if abs(turns - round(turns)) > 1e-6:
        raise ValueError(f'crank motion does not close over the cycle ({turns:.6f} turns)')
    return float(2 * np.pi * round(turns))


@dataclass(frozen=True)
class Timeline:
    """Knot times and the pieces of the cycle: motion stretches and dwells."""

    h: np.ndarray  # (K,) motion time from knot k to knot k+1 (the last one closes the cycle)
    knot_t: np.ndarray  # (K + 1,) time of arrival at each knot; knot_t[K] = cycle_s
    depart_t: np.ndarray  # (K,) time of leaving each knot (arrival + dwell)
    cycle_s: float


def make_timeline(h: np.ndarray, knots: Knots) -> Timeline:
    K = h.size
    dwell = knots.dwell_s
    arrive = np.zeros(K + 1)
    depart = np.zeros(K)
    t = 0.0
    for k in range(K):
        arrive[k] = t
        t += dwell[k]
        depart[k] = t
        t += h[k]
    arrive[K] = t
    return Timeline(h=h, knot_t=arrive, depart_t=depart, cycle_s=float(t))


def _stretches(knots: Knots) -> list[np.ndarray]:
    """Knot index runs between stops (the last index K stands for knot 0 one cycle later)."""
    K = knots.key.size
    if knots.stop_knots.size == 0:
        return [np.arange(K + 1)]
    bounds = list(knots.stop_knots) + [K]
    return [np.arange(a, b + 1) for a, b in zip(bounds[:-1], bounds[1:])]


def _spline(t: np.ndarray, y: np.ndarray, periodic: bool) -> CubicSpline:
    return CubicSpline(t, y, bc_type='periodic' if periodic else 'clamped', axis=0)


def fit_splines(knots: Knots, tl: Timeline, y: np.ndarray, wind: float) -> list[tuple[float, float, CubicSpline]]:
    """Splines of one crank: a list of (t_start, t_end, spline over absolute time).

    y: (K,) knot angles. The value of knot K (the closing P) is y[0] + wind.
    """
    K = y.size
    yext = np.append(y, y[0] + wind)
    periodic = knots.stop_knots.size == 0
    out = []
    for run in _stretches(knots):
        ts = np.append(tl.depart_t, tl.knot_t[K])
        # Arrival times for interior knots are their departure times (no dwell inside a stretch).
        tk = ts[run].copy()
        tk[-1] = tl.knot_t[run[-1]]
        if periodic:
            vals = yext[run] - wind * tk / tl.cycle_s
            vals[-1] = vals[0]  # equal in exact arithmetic; make it so in floating point
            sp = _spline(tk, vals, periodic=True)
        else:
            sp = _spline(tk, yext[run], periodic=False)
        out.append((float(tk[0]), float(tk[-1]), sp))
    return out


def smoothness_integrals(knots: Knots, tl: Timeline, y: np.ndarray, wind: float) -> tuple[float, float]:
    """Exact velocity and acceleration variance of one crank's spline over the cycle.

    var(omega) = (1/T) int theta'^2 dt - (wind/T)^2 and var(alpha) = (1/T) int theta''^2 dt (the
    mean acceleration is 0: the velocity returns to its start). Closed form per cubic piece.
    """
    T = tl.cycle_s
    int_v2 = 0.0
    int_a2 = 0.0
    periodic = knots.stop_knots.size == 0
    for _, _, sp in fit_splines(knots, tl, y, wind):
        c3, c2, c1 = sp.c[0], sp.c[1], sp.c[2]
        h = np.diff(sp.x)
        if periodic:
            c1 = c1 + wind / T  # the ramp adds a constant velocity
        int_a2 += float(np.sum(12 * c3**2 * h**3 + 12 * c3 * c2 * h**2 + 4 * c2**2 * h))
        int_v2 += float(np.sum(1.8 * c3**2 * h**5 + 3 * c3 * c2 * h**4 + (4 / 3 * c2**2 + 2 * c3 * c1) * h**3
                               + 2 * c2 * c1 * h**2 + c1**2 * h))
    var_v = max(int_v2 / T - (wind / T) ** 2, 0.0)
    var_a = max(int_a2 / T, 0.0)
    return var_v, var_a


def reference_scales(cycle_s: float) -> tuple[float, float]:
    """Velocity and acceleration std scales at this cycle time (the paper's, rescaled)."""
    r = REF_CYCLE_S / cycle_s
    return REF_VEL_STD * r, REF_ACC_STD * r * r


@dataclass(frozen=True)
class Samples:
    """Dense uniform samples of both cranks over one double cycle."""

    t: np.ndarray
    theta: np.ndarray  # (2, N) theta1, theta5, unwrapped
    omega: np.ndarray  # (2, N) rad/s
    alpha: np.ndarray  # (2, N) rad/s^2


def sample_crank(knots: Knots, tl: Timeline, y: np.ndarray, wind: float, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """theta, omega, alpha of one crank at times t in [0, cycle)."""
    th = np.empty_like(t)
    om = np.zeros_like(t)
    al = np.zeros_like(t)
    K = y.size
    # Dwells first: constant angle at the knot.
    for k in range(K):
        if knots.dwell_s[k] > 0:
            m = (t >= tl.knot_t[k]) & (t < tl.depart_t[k])
            th[m] = y[k]
    periodic = knots.stop_knots.size == 0
    for t0, t1, sp in fit_splines(knots, tl, y, wind):
        m = (t >= t0) & (t < t1) if not periodic else np.ones_like(t, dtype=bool)
        tt = t[m]
        th[m] = sp(tt)
        om[m] = sp(tt, 1)
        al[m] = sp(tt, 2)
        if periodic:
            th[m] += wind * tt / tl.cycle_s
            om[m] += wind / tl.cycle_s
    return th, om, al


def sample_profile(knots: Knots, tl: Timeline, y: np.ndarray, winds: tuple[float, float], n: int) -> Samples:
    t = np.arange(n) * (tl.cycle_s / n)
    parts = [sample_crank(knots, tl, y[c], winds[c], t) for c in range(2)]
    return Samples(t=t, theta=np.stack([p[0] for p in parts]), omega=np.stack([p[1] for p in parts]),
                   alpha=np.stack([p[2] for p in parts]))


def initial_durations(y: np.ndarray, winds: tuple[float, float], motion_s: float) -> np.ndarray:
    """Time per knot step in proportion to the joint-space step (both cranks scaled alike)."""
    yext = np.concatenate([y, (y[:, :1] + np.array(winds)[:, None])], axis=1)
    step = np.abs(np.diff(yext, axis=1))
    d = np.sqrt((step**2).sum(axis=0)) + 1e-3
    return motion_s * d / d.sum()


def timing_cost(knots: Knots, tl: Timeline, y: np.ndarray, winds: tuple[float, float]) -> float:
    vs, as_ = reference_scales(tl.cycle_s)
    cost = 0.0
    for c in range(2):
        var_v, var_a = smoothness_integrals(knots, tl, y[c], winds[c])
        cost += var_v / vs**2 + var_a / as_**2
    return cost


def optimise_durations(knots: Knots, y: np.ndarray, winds: tuple[float, float], motion_s: float,
                       h0: np.ndarray, maxiter: int = 200) -> np.ndarray:
    """Knot step times that minimise the smoothness cost (softmax-parametrised, sum fixed)."""
    z0 = np.log(h0 / motion_s)

    def durations(z: np.ndarray) -> np.ndarray:
        e = np.exp(z - z.max())
        return motion_s * e / e.sum()

    def cost(z: np.ndarray) -> float:
        return timing_cost(knots, make_timeline(durations(z), knots), y, winds)

    res = minimize(cost, z0, method='L-BFGS-B', bounds=[(zi - 3.0, zi + 3.0) for zi in z0],
                   options={'maxiter': maxiter})
    h = durations(res.x)
    return h if cost(res.x) <= cost(z0) else h0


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
    Bv = np.empty((n_samples, nf))
    Ba = np.empty((n_samples, nf))
    for j, k in enumerate(free):
        e = np.zeros(K)
        e[k] = 1.0
        _, Bv[:, j], Ba[:, j] = sample_crank(knots, tl, e, 0.0, t)
    Bv = center(Bv) / scale_v
    Ba = center(Ba) / scale_a
    r_v, r_a = [], []
    for c in range(2):
        _, om0, al0 = sample_crank(knots, tl, y0[c], winds[c], t)
        r_v.append(-center(om0) / scale_v)
        r_a.append(-center(al0) / scale_a)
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
    if rmse_of(y_hi) > rmse_target:
        return RelaxedFit(y=y0, rmse_mm=base, weight=float('inf'))
    best = (y_hi, rmse_of(y_hi), 10**hi)
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        y = solve(10**mid)
        r = rmse_of(y)
        if r <= rmse_target:
            hi = mid
            best = (y, r, 10**mid)
        else:
            lo = mid
        if hi - lo < 0.01:
            break
    return RelaxedFit(y=best[0], rmse_mm=best[1], weight=best[2])
