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
from itertools import pairwise

import numpy as np
from scipy.optimize import minimize

from .kinematics import count_reversals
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
    # Knot accelerations above this (rad/s^2 at this cycle time) are penalised in the timing: a
    # softer cap than the servos' 40 rad/s^2, for the shape-preserving and chord pieces to use.
    acc_cap: float | None = 30.0

    def __post_init__(self) -> None:
        if not np.isfinite(self.cycle_s) or self.cycle_s <= 0:
            raise ValueError(f'cycle time must be positive, got {self.cycle_s}')
        for name in ('dwell_p_s', 'dwell_m_s', 'dwell_n_s'):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f'{name} must be >= 0, got {v}')
        if self.total_dwell_s >= 0.8 * self.cycle_s:
            raise ValueError(f'dwells ({self.total_dwell_s:g} s) leave too little of the '
                             f'{self.cycle_s:g} s cycle for motion')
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


def snap_durations(h: np.ndarray, knots: Knots, n_samples: int) -> np.ndarray:
    """Step times moved (by at most half a sample, plus what a dwell off the grid needs) so that
    every arrival at a knot falls on the dense sampling grid of n_samples per cycle.

    The dense profile then holds the exact knot angles at the points' times: reading it back by
    interpolation costs nothing at the key points. Steps keep at least one sample; where that
    cannot fit the cycle, h is returned unchanged.
    """
    dwell = knots.dwell_s
    cycle = float(h.sum() + dwell.sum())
    dt = cycle / n_samples
    arrive = np.concatenate([[0.0], np.cumsum(dwell + h)])  # arrive[k + 1] = depart[k] + h[k]
    out = np.empty_like(h)
    t = 0.0
    for k in range(h.size):
        depart = t + dwell[k]
        nxt = round(arrive[k + 1] / dt) * dt if k < h.size - 1 else cycle
        if nxt - depart < dt:
            nxt = np.ceil((depart + dt) / dt - 1e-9) * dt
        out[k] = nxt - depart
        t = nxt
    if out[-1] < 0.5 * dt or abs(t - cycle) > 1e-9 * cycle or (out <= 0).any():
        return h
    return out


@dataclass(frozen=True)
class SplineLayout:
    """Which second-derivative unknowns ("moments") each knot step uses.

    Step k runs from knot k to knot k + 1 (the last step closes the cycle back to knot 0). In the
    periodic case the moments are shared around the cycle. With stops, each stretch between two
    stops is a clamped spline with moments of its own, so the acceleration may jump at a stop,
    where the velocity is zero.
    """

    left: np.ndarray  # (K,) moment index at the start of each step
    right: np.ndarray  # (K,) moment index at its end
    n_moments: int


def spline_layout(knots: Knots) -> SplineLayout:
    K = knots.key.size
    if knots.stop_knots.size == 0:
        left = np.arange(K)
        return SplineLayout(left=left, right=(left + 1) % K, n_moments=K)
    bounds = [*knots.stop_knots, K]
    left = np.empty(K, dtype=int)
    offset = 0
    for a, b in pairwise(bounds):
        left[a:b] = offset + np.arange(b - a)
        offset += b - a + 1
    return SplineLayout(left=left, right=left + 1, n_moments=offset)


def knot_steps(y: np.ndarray, winds: np.ndarray) -> np.ndarray:
    """Angle change over each knot step, (..., K); the closing step includes the winding."""
    y_next = np.concatenate([y[..., 1:], y[..., :1] + winds[..., None]], axis=-1)
    return y_next - y


def moment_matrix(layout: SplineLayout, h: np.ndarray) -> np.ndarray:
    """The moment equations' matrix for a batch of step times h (B, K): (B, U, U), symmetric."""
    B = h.shape[0]
    U = layout.n_moments
    L, R = layout.left, layout.right
    A = np.zeros((B, U * U))
    A[:, L * U + L] += 2 * h
    A[:, R * U + R] += 2 * h
    A[:, L * U + R] += h
    A[:, R * U + L] += h
    return A.reshape(B, U, U)


def moment_rhs(layout: SplineLayout, h: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """The moment equations' right-hand sides, (B, U, C), for step times h (B, K) and angle steps
    delta (C, K) of C curves."""
    L, R = layout.left, layout.right
    slope = delta[None, :, :] / h[:, None, :]  # (B, C, K)
    rhs = np.zeros((h.shape[0], delta.shape[0], layout.n_moments))
    rhs[:, :, L] += 6 * slope
    rhs[:, :, R] -= 6 * slope
    return rhs.transpose(0, 2, 1)


def solve_moments_full(layout: SplineLayout, h: np.ndarray, delta: np.ndarray,
                       A: np.ndarray | None = None) -> np.ndarray:
    """Every moment, (B, C, U), for step times h (B, K) and angle steps delta (C, K).

    Each step contributes its part of the classic tridiagonal moment equations
    h_(k-1) m_(k-1) + 2 (h_(k-1) + h_k) m_k + h_k m_(k+1) = 6 (d_k / h_k - d_(k-1) / h_(k-1)),
    with zero end slopes at stops. A: moment_matrix(layout, h), when the caller has it already.
    """
    A = moment_matrix(layout, h) if A is None else A
    return np.linalg.solve(A, moment_rhs(layout, h, delta)).transpose(0, 2, 1)


def solve_moments(layout: SplineLayout, h: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Second derivatives at both ends of every step, m0 and m1 of shape (B, C, K)."""
    m = solve_moments_full(layout, h, delta)
    return m[:, :, layout.left], m[:, :, layout.right]


@dataclass(frozen=True)
class CrankSplines:
    """Cubic splines of C crank curves over one timeline (piecewise, one piece per knot step)."""

    timeline: Timeline
    y: np.ndarray  # (C, K) knot angles
    delta: np.ndarray  # (C, K) angle steps
    m0: np.ndarray  # (C, K) second derivative at the start of each step
    m1: np.ndarray  # (C, K) ... and at its end

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """theta, omega, alpha at times t in [0, cycle): each (C, len(t))."""
        tl = self.timeline
        h = tl.h
        k = np.clip(np.searchsorted(tl.depart_t, t, side='right') - 1, 0, h.size - 1)
        u = np.clip((t - tl.depart_t[k]) / h[k], 0.0, None)
        moving = u < 1.0  # otherwise t lies in the dwell at knot k + 1... or at knot 0 in a dwell
        hk = h[k]
        m0, m1, y0, dl = self.m0[:, k], self.m1[:, k], self.y[:, k], self.delta[:, k]
        b = dl / hk - hk * (2 * m0 + m1) / 6
        theta = y0 + b * hk * u + m0 * hk**2 * u**2 / 2 + (m1 - m0) * hk**2 * u**3 / 6
        omega = b + m0 * hk * u + (m1 - m0) * hk * u**2 / 2
        alpha = m0 + (m1 - m0) * u
        # Dwells: t before the departure from its knot (only knots with a dwell).
        in_dwell = t < tl.depart_t[k]
        theta = np.where(in_dwell, self.y[:, k], theta)
        stop = ~moving & ~in_dwell
        theta = np.where(stop, y0 + dl, theta)
        omega = np.where(in_dwell | stop, 0.0, omega)
        alpha = np.where(in_dwell | stop, 0.0, alpha)
        return theta, omega, alpha


def fit_splines(knots: Knots, tl: Timeline, y: np.ndarray, winds: np.ndarray) -> CrankSplines:
    """Splines through knot angles y (C, K) with net windings winds (C,)."""
    layout = spline_layout(knots)
    delta = knot_steps(y, np.asarray(winds, dtype=float))
    m0, m1 = solve_moments(layout, tl.h[None, :], delta)
    return CrankSplines(timeline=tl, y=y, delta=delta, m0=m0[0], m1=m1[0])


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


def sample_profile(knots: Knots, tl: Timeline, y: np.ndarray, winds: tuple[float, float], n: int,
                   shape_preserving: bool = True, locked: np.ndarray | None = None) -> Samples:
    t = np.arange(n) * (tl.cycle_s / n)
    spl = fit_splines(knots, tl, y, np.asarray(winds))
    if shape_preserving:
        spl = preserve_shape(spl, knots.stop_knots, locked)
    th, om, al = spl.evaluate(t)
    return Samples(t=t, theta=th, omega=om, alpha=al)


def _bad_steps(delta: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Steps whose cubic changes direction where the knot values do not, (C, K) bool.

    a, b: start and end velocity of each step times its duration (angle units, like delta).
    The rules are those of direction_masks: the sign is prescribed at a step's start unless the
    crank turns at its start knot, at its end likewise, and inside unless it turns at either.
    """
    s, mask = direction_masks(delta)
    # d theta / du = a + p u + q u^2 on u in [0, 1] for the cubic Hermite piece.
    p = 6 * delta - 4 * a - 2 * b
    q = 3 * (a + b) - 6 * delta
    with np.errstate(divide='ignore', invalid='ignore'):
        u_ext = np.clip(np.where(q != 0, -p / (2 * q), 0.0), 0.0, 1.0)
    ext = a + p * u_ext + q * u_ext**2
    v = np.stack([a, b, ext], axis=-1) * s[..., None]
    wrong = (mask & (v < 0)).any(axis=-1)
    # Inside the piece the velocity may change sign only as often as its ends call for: once for
    # each end where it has the other direction (a turn at that knot that happens inside the
    # piece). A piece that starts and ends in its own direction but dips between adds two turns.
    inside = (u_ext > 0.0) & (u_ext < 1.0)
    sa, sb, se = np.sign(a * s), np.sign(b * s), np.sign(ext * s)
    changes = np.where(inside, ((sa * se) < 0).astype(int) + ((se * sb) < 0), ((sa * sb) < 0).astype(int))
    allowed = (sa < 0).astype(int) + (sb < 0)
    return wrong | (changes > allowed) | ((s == 0) & ((a != 0) | (b != 0)))


def monotone_velocity(delta: np.ndarray, h: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Knot velocities limited as in Fritsch and Carlson's monotone interpolation.

    Zero at a knot where the crank turns (or stands still on a neighbouring step), otherwise the
    sign of the steps on both sides and at most three times the slower of their mean speeds.
    """
    sec = delta / h
    prev = np.roll(sec, 1, axis=-1)
    turn = np.sign(sec) != np.sign(prev)
    lim = 3 * np.minimum(np.abs(sec), np.abs(prev))
    same = np.sign(w) == np.sign(sec)
    return np.where(turn, 0.0, np.sign(sec) * np.minimum(np.abs(w) * same, lim))


def straight_velocity(delta: np.ndarray, h: np.ndarray, w: np.ndarray, stops: np.ndarray) -> tuple[np.ndarray,
                                                                                                       np.ndarray]:
    """Knot velocities that make the pieces next to each stop knot straight in joint space.

    With the cranks at rest at a stop and the far knot's velocity lambda * delta / h (lambda in
    0..3, fitted to the spline's), the piece is theta_stop + delta * s(u) with s monotone: both
    cranks move in step and the suction cup leaves P (or arrives at P, M, N) along the forward
    image of that line, close to the chord to the next point, instead of sweeping below it as a
    cubic per crank may. Returns the velocities and the mask of knots so set.
    """
    C, K = delta.shape
    w = w.copy()
    set_ = np.zeros((C, K), dtype=bool)
    stop = set(int(k) for k in stops)
    for k in sorted(stop):
        for step, far in ((k, (k + 1) % K), ((k - 1) % K, (k - 1) % K)):
            if far in stop:
                continue
            dk = delta[:, step]
            nn = float(dk @ dk)
            if nn == 0.0:
                continue
            lam = float(np.clip(h[step] * float(w[:, far] @ dk) / nn, 0.0, 3.0))
            w[:, far] = lam * dk / h[step]
            set_[:, far] = True
    return w, set_


def preserve_shape(spl: CrankSplines, stops: np.ndarray | None = None,
                   locked: np.ndarray | None = None) -> CrankSplines:
    """The splines with shape-preserving pieces where they would add reversals between knots.

    locked (C, K), NaN where free: knot velocities that must stay (the ends of pieces that the
    caller replaces). Otherwise the pieces next to stop knots are first made straight in joint
    space (straight_velocity). Then the knot velocities at both ends of every piece that turns
    where its knot values do not are replaced by their monotone limits (monotone_velocity), again
    until no piece offends; a piece whose two knots carry such velocities never does, so this
    ends within K rounds. Other pieces keep the C2 spline's; the edited ones are C1 (the
    acceleration jumps at their knots). The dense motion then reverses only where the knot
    values do.
    """
    h = spl.timeline.h
    delta = spl.delta
    d = delta / h
    w = d - h * (2 * spl.m0 + spl.m1) / 6  # velocity at each knot (start of its step); the spline is C1
    limited = monotone_velocity(delta, h, w)
    fixed = np.zeros(delta.shape, dtype=bool)
    keep = np.zeros(delta.shape, dtype=bool)
    if locked is not None:
        keep = np.isfinite(locked)
        w = np.where(keep, locked, w)
        fixed = keep.copy()
    elif stops is not None and stops.size:
        w, fixed = straight_velocity(delta, h, w, stops)
    changed = fixed.copy()
    mono = keep.copy()  # knots that carry their monotone limit, or may not change
    for _ in range(2 * h.size + 2):
        bad = _bad_steps(delta, w * h, np.roll(w, -1, axis=-1) * h)
        if not bad.any():
            break
        ends = bad | np.roll(bad, 1, axis=-1)  # the start knot and the end knot of each bad step
        # Knots not yet edited first; when a bad piece has none left, its straight knots too.
        todo = ends & ~fixed if (ends & ~fixed).any() else ends & ~mono
        if not todo.any():
            break
        w = np.where(todo, limited, w)
        fixed |= todo
        mono |= todo
        changed |= todo
    if not changed.any():
        return spl
    w1 = np.roll(w, -1, axis=-1)
    m0 = 2 * (3 * d - 2 * w - w1) / h
    m1 = 2 * (2 * w1 + w - 3 * d) / h
    return CrankSplines(timeline=spl.timeline, y=spl.y, delta=delta, m0=m0, m1=m1)


def initial_durations(y: np.ndarray, winds: tuple[float, float], motion_s: float) -> np.ndarray:
    """Time per knot step in proportion to the joint-space step (both cranks alike)."""
    step = knot_steps(y, np.asarray(winds, dtype=float))
    d = np.sqrt((step**2).sum(axis=0)) + 1e-3
    return motion_s * d / d.sum()


def direction_masks(delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the velocity sign is prescribed on each step, for the reversal penalty.

    Returns (direction (C, K), mask (C, K, 3)) for the start, the end and the velocity extremum
    inside each step: the velocity must have the step's own direction at its start unless the
    crank turns at its start knot, at its end unless it turns at its end knot, and inside unless
    it turns at either. The turns themselves stay free, so only reversals that the points do not
    have are penalised.
    """
    s = np.sign(delta)
    start_ok = s == np.roll(s, 1, axis=-1)
    end_ok = s == np.roll(s, -1, axis=-1)
    mask = np.stack([start_ok, end_ok, start_ok & end_ok], axis=-1)
    return s, mask


# Weight of the reversal penalty, and the speed floor it asks for: on a step where the crank
# must not turn, its speed stays above this fraction of the step's mean speed. A bare sign
# condition is not enough: on a step of a few thousandths of a degree a dip of 1e-4 rad/s below
# zero costs nothing yet adds two reversals.
REVERSAL_PENALTY = 100.0
MIN_SPEED_FRACTION = 0.2


@dataclass(frozen=True)
class _CostParts:
    """The smoothness cost of a batch of step times and what its gradient needs."""

    cost: np.ndarray  # (B,)
    A: np.ndarray  # (B, U, U) the moment equations' matrix
    m: np.ndarray  # (B, C, U) moments
    m0: np.ndarray  # (B, C, K)
    m1: np.ndarray
    b: np.ndarray  # velocity on a step: omega(u) = b + p u + q u^2, u in [0, 1]
    p: np.ndarray
    q: np.ndarray
    u_ext: np.ndarray  # where omega has its extremum inside the step (clipped to the step)
    short: np.ndarray  # (B, C, K, 3) speed below the floor, where the direction is prescribed
    direction: np.ndarray  # (C, K)
    over: np.ndarray  # (B, C, K) knot acceleration above the cap


def _cost_parts(layout: SplineLayout, h: np.ndarray, delta: np.ndarray, winds: np.ndarray, cycle_s: float,
                acc_cap: float | None) -> _CostParts:
    A = moment_matrix(layout, h)
    m = solve_moments_full(layout, h, delta, A)
    m0, m1 = m[:, :, layout.left], m[:, :, layout.right]
    hh = h[:, None, :]
    b = delta[None] / hh - hh * (2 * m0 + m1) / 6
    p = m0 * hh
    q = (m1 - m0) * hh / 2
    int_v2 = (hh * (b**2 + p**2 / 3 + q**2 / 5 + b * p + 2 * b * q / 3 + p * q / 2)).sum(axis=2)
    int_a2 = (hh * (m0**2 + m0 * m1 + m1**2) / 3).sum(axis=2)
    T = cycle_s
    var_v = int_v2 / T - (winds[None, :] / T) ** 2
    var_a = int_a2 / T
    vs, as_ = reference_scales(T)
    cost = (var_v / vs**2 + var_a / as_**2).sum(axis=1)
    d, mask = direction_masks(delta)
    with np.errstate(divide='ignore', invalid='ignore'):
        u_ext = np.clip(np.where(q != 0, -p / (2 * q), 0.0), 0.0, 1.0)
    v = np.stack([b, b + p + q, b + p * u_ext + q * u_ext**2], axis=-1) * d[None, ..., None]
    floor = MIN_SPEED_FRACTION * np.abs(delta)[None, ..., None] / hh[..., None]
    short = np.minimum(v - floor, 0.0) * mask[None]
    cost += REVERSAL_PENALTY * (short**2).sum(axis=(1, 2, 3)) / vs**2
    over = np.zeros_like(m0)
    if acc_cap is not None:
        # A cubic's acceleration is linear on each piece: its peaks are the knot moments.
        over = np.maximum(np.maximum(np.abs(m0), np.abs(m1)) - acc_cap, 0.0)
        cost += REVERSAL_PENALTY * (over**2).sum(axis=(1, 2)) / as_**2
    return _CostParts(cost=cost, A=A, m=m, m0=m0, m1=m1, b=b, p=p, q=q, u_ext=u_ext, short=short, direction=d,
                      over=over)


def timing_costs(knots: Knots, layout: SplineLayout, h: np.ndarray, delta: np.ndarray, winds: np.ndarray,
                 cycle_s: float, acc_cap: float | None = None) -> np.ndarray:
    """Smoothness cost for a batch of step times h (B, K): exact integrals per cubic piece.

    var(omega) = (1/T) int theta'^2 dt - (wind/T)^2 and var(alpha) = (1/T) int theta''^2 dt (the
    mean acceleration is zero: the velocity returns to its start), summed over the cranks, each
    scaled by the paper's figures; plus the reversal penalty (speed below a floor on steps where
    the direction is prescribed) and the penalty on knot accelerations above acc_cap.
    """
    return _cost_parts(layout, h, delta, winds, cycle_s, acc_cap).cost


def timing_cost_grad(layout: SplineLayout, h: np.ndarray, delta: np.ndarray, winds: np.ndarray, cycle_s: float,
                     acc_cap: float | None = None) -> tuple[float, np.ndarray]:
    """timing_costs for one set of step times h (K,) and its exact gradient d cost / d h (K,).

    The moments depend on h through A(h) m = r(h); their part of the gradient comes from one
    adjoint solve A lambda = d cost / d m (A is symmetric), not from a solve per step.
    """
    c = _cost_parts(layout, h[None], delta, winds, cycle_s, acc_cap)
    m, m0, m1, b, p, q, u = c.m[0], c.m0[0], c.m1[0], c.b[0], c.p[0], c.q[0], c.u_ext[0]
    T = cycle_s
    vs, as_ = reference_scales(T)
    wv, wa = 1.0 / (T * vs**2), 1.0 / (T * as_**2)
    # Upstream gradients per step (C, K): d cost / d b, p, q, and h, m0, m1 directly.
    g_b = wv * h * (2 * b + p + 2 * q / 3)
    g_p = wv * h * (2 * p / 3 + b + q / 2)
    g_q = wv * h * (2 * q / 5 + 2 * b / 3 + p / 2)
    g_h = wv * (b**2 + p**2 / 3 + q**2 / 5 + b * p + 2 * b * q / 3 + p * q / 2) + wa * (m0**2 + m0 * m1 + m1**2) / 3
    g_m0 = wa * h * (2 * m0 + m1) / 3
    g_m1 = wa * h * (m0 + 2 * m1) / 3
    # Reversal penalty. At an inner extremum d omega / d u = 0, so u_ext's own change adds nothing.
    g_s = 2 * REVERSAL_PENALTY * c.short[0] / vs**2 * c.direction[..., None]  # (C, K, 3), d cost / d v
    g_b += g_s.sum(axis=-1)
    g_p += g_s[..., 1] + g_s[..., 2] * u
    g_q += g_s[..., 1] + g_s[..., 2] * u**2
    g_h += (2 * REVERSAL_PENALTY * c.short[0] / vs**2).sum(axis=-1) * MIN_SPEED_FRACTION * np.abs(delta) / h**2
    if acc_cap is not None:
        g_o = 2 * REVERSAL_PENALTY * c.over[0] / as_**2
        first = np.abs(m0) >= np.abs(m1)
        g_m0 += np.where(first, g_o * np.sign(m0), 0.0)
        g_m1 += np.where(first, 0.0, g_o * np.sign(m1))
    # b, p, q from h, m0, m1.
    g_h += g_b * (-delta / h**2 - (2 * m0 + m1) / 6) + g_p * m0 + g_q * (m1 - m0) / 2
    g_m0 += g_b * (-h / 3) + g_p * h - g_q * h / 2
    g_m1 += g_b * (-h / 6) + g_q * h / 2
    L, R = layout.left, layout.right
    g_m = np.zeros_like(m)
    g_m[:, L] += g_m0  # each of L and R holds a moment once
    g_m[:, R] += g_m1
    lam = np.linalg.solve(c.A[0], g_m.T).T  # (C, U)
    # d cost / d h_k through m: lambda . (d r / d h_k - d A / d h_k m).
    lL, lR, mL, mR = lam[:, L], lam[:, R], m[:, L], m[:, R]
    g_h += -6 * delta / h**2 * (lL - lR) - (lL * (2 * mL + mR) + lR * (2 * mR + mL))
    return float(c.cost[0]), g_h.sum(axis=0)


def optimise_durations(knots: Knots, y: np.ndarray, winds: tuple[float, float], motion_s: float,
                       h0: np.ndarray, maxiter: int = 300, acc_cap: float | None = None) -> np.ndarray:
    """Knot step times that minimise the smoothness cost (softmax-parametrised, sum fixed)."""
    layout = spline_layout(knots)
    w = np.asarray(winds, dtype=float)
    delta = knot_steps(y, w)
    cycle_s = motion_s + float(knots.dwell_s.sum())
    z0 = np.log(h0 / motion_s)

    def durations(z: np.ndarray) -> np.ndarray:
        e = np.exp(z - z.max())
        return motion_s * e / e.sum()

    def fun(z: np.ndarray) -> tuple[float, np.ndarray]:
        h = durations(z)
        c, g = timing_cost_grad(layout, h, delta, w, cycle_s, acc_cap)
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
