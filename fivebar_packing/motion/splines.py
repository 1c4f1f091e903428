"""Crank splines: knots, timelines, the moment equations and dense cubic-spline sampling.

The profile of each crank is a cubic spline theta(t) through one knot per distinct path point.
Knots at key points carry the exact inverse-kinematics angles; knots at secondary points may move
("relaxed fit", the paper's Figures 10 and 16, see timing.py) to smooth the motion.

Without stop points the spline is periodic over the double cycle (the crank winds by a whole
number of turns, handled as a linear ramp). With stop points the cranks halt at P, M and N: each
stretch between stops is a clamped spline (zero end velocity) and dwells are inserted there.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import numpy as np

from ..linkage.path import DesiredPath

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


@dataclass(frozen=True)
class MomentBlocks:
    """The moment equations as independent blocks for one stacked solve: the stretches between
    stops (one block, the whole system, in the periodic case), each padded to the largest with
    identity rows. Positions are flat indices into the padded moments (n_blocks * size).

    LAPACK's LU of the block-diagonal matrix does on each block what it does on that block alone:
    the other blocks add exact zeros to its updates and never win a pivot search. So the stacked
    solve gives the dense one's moments to the bit, at a fraction of its cost.
    """

    n_blocks: int
    size: int
    at: np.ndarray  # (U,) position of each moment
    left: np.ndarray  # (K,) position of each step's start moment
    right: np.ndarray  # (K,) ... and of its end moment
    diag_left: np.ndarray  # (K,) flat indices into the (n_blocks, size, size) matrices
    diag_right: np.ndarray
    upper: np.ndarray  # (left, right) entries
    lower: np.ndarray  # (right, left) entries
    padding: np.ndarray  # the padded rows' diagonal entries


def moment_blocks(layout: SplineLayout) -> MomentBlocks:
    U = layout.n_moments
    linked = np.zeros(U, dtype=bool)  # moment u is coupled to moment u - 1 by a step
    steps = set(zip(layout.left.tolist(), layout.right.tolist(), strict=True))
    linked[1:] = [(u - 1, u) in steps for u in range(1, U)]
    block = np.cumsum(~linked) - 1
    first = np.flatnonzero(~linked)
    local = np.arange(U) - first[block]
    n, size = int(block[-1]) + 1, int(local.max()) + 1
    at = block * size + local
    used = np.zeros(n * size, dtype=bool)
    used[at] = True
    pad = np.flatnonzero(~used)
    L, R = layout.left, layout.right

    def entry(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        return block[i] * size * size + local[i] * size + local[j]

    return MomentBlocks(n_blocks=n, size=size, at=at, left=at[L], right=at[R], diag_left=entry(L, L),
                        diag_right=entry(R, R), upper=entry(L, R), lower=entry(R, L),
                        padding=(pad // size) * size * size + (pad % size) * (size + 1))


def block_matrix(mb: MomentBlocks, h: np.ndarray) -> np.ndarray:
    """moment_matrix's blocks for step times h (B, K): (B, n_blocks, size, size), the same values."""
    A = np.zeros((h.shape[0], mb.n_blocks * mb.size * mb.size))
    h2 = 2 * h
    A[:, mb.diag_left] = h2  # each entry once, and none of the others: 0 + x is x
    A[:, mb.diag_right] += h2  # where a step ends, the next one starts: the sum of both
    A[:, mb.upper] = h
    A[:, mb.lower] = h
    A[:, mb.padding] = 1.0
    return A.reshape(h.shape[0], mb.n_blocks, mb.size, mb.size)


def block_rhs(mb: MomentBlocks, h: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """moment_rhs in the padded positions, (B, C, n_blocks * size), the same values."""
    slope = delta[None, :, :] / h[:, None, :]
    rhs = np.zeros((h.shape[0], delta.shape[0], mb.n_blocks * mb.size))
    rhs[:, :, mb.left] += 6 * slope
    rhs[:, :, mb.right] -= 6 * slope
    return rhs


def block_solve(mb: MomentBlocks, A: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solution (B, C, n_blocks * size) of the blocks A (B, n_blocks, size, size) for right-hand
    sides rhs (B, C, n_blocks * size) in the padded positions (zero in the padding)."""
    B, C = rhs.shape[:2]
    x = np.linalg.solve(A, rhs.reshape(B, C, mb.n_blocks, mb.size).transpose(0, 2, 3, 1))
    return x.transpose(0, 3, 1, 2).reshape(B, C, mb.n_blocks * mb.size)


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
