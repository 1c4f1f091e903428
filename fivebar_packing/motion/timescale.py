"""Time scaling of a cycle profile to the servo limits (cycle_s: auto), with toppra.

toppra keeps the geometric path of both cranks exactly and finds the fastest timing within
velocity, acceleration and (given a drive model) torque limits: the drive's torque is linear in
the path acceleration and in the square of the path speed, toppra's second-order constraint.
The path is cut at P, M and N, where the cranks must stand still for the suction cup, and each
stretch is retimed from rest to rest; the dwells go back in between.

toppra's time law s(t) has a piecewise-constant path acceleration, so the joint acceleration
steps. The jerk limit is met by smoothing, not by measuring those steps: each crank's motion q(t)
under toppra's law is replaced by its moving average over a window w,
q_w(t) = (1/w) int_{t-w}^t q(u) du, whose velocity, acceleration and jerk are exact differences,
(q(t) - q(t-w)) / w, (q'(t) - q'(t-w)) / w and (q''(t) - q''(t-w)) / w. So speeds and
accelerations are averages of toppra's and never pass its limits (an average of values within a
bound is within it), the jerk is read in closed form, every term of it, and w is the shortest
window that meets the jerk limit: the stretch lasts w (about a step of acceleration over the
jerk limit, 10-20 ms) longer. Smoothing the time law s(t) instead, as before, lifted the
acceleration where toppra balances q_s s'' against q_ss s'^2 on a curve, and the path-speed caps
that answered it cost 7-12 % of the cycle. The price here: between the stops the averaged
configuration leaves the path by at most about w^2 |q''| / 24 (under 1e-3 rad); at the stops,
at rest, it is exact.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import toppra as ta
import toppra.algorithm as talgo
import toppra.constraint as tcon
from toppra.constraint.linear_constraint import canlinear_colloc_to_interpolate

from .servo import DriveModel
from .trajectory import CycleEvent, CycleProfile, LimitError, ServoLimits

logging.getLogger('toppra').setLevel(logging.WARNING)
# toppra meets its constraints at its grid points; between them its speed can pass them by a
# fraction of a per cent. The closed-form check catches the rest.
SAFETY = 0.995
# toppra's grid per stretch, and the time step at which a retimed stretch is checked (s).
GRID_POINTS = 400
CHECK_DT = 5e-4
# First no cap from the path's own curves: the window meets the whole jerk, every term, and the
# rounds slow the path down only where the averaged jerk is still over (a cap from the spline's
# third derivative, q_sss s'^3 within a share of the jerk limit, jumps at every knot and cost
# 7-8 % on the synthesised mechanism's stretches). Should that not settle, the cap at this share,
# then the fallbacks inside the limits with it.
JERK_SHARES: tuple[float | None, ...] = (None, 0.95)
FALLBACK_SHARE = 0.95
FALLBACK_SCALES = (0.9, 0.75, 0.5)


def _stretch_bounds(profile: CycleProfile) -> list[tuple[float, float]]:
    """Original-time spans of motion between the stops (events with their dwells)."""
    events = sorted(profile.events, key=lambda e: e.t)
    if not events or events[0].t != 0.0:
        raise LimitError('time scaling needs the cycle to start with the pick at P (an event at t = 0)')
    spans = []
    for a, b in zip(events, [*events[1:], None], strict=True):
        t0 = a.t + a.dwell_s
        t1 = b.t if b is not None else profile.cycle_s
        if t1 - t0 > 1e-9:
            spans.append((t0, t1))
    return spans


def _stretch_path(profile: CycleProfile, t0: float, t1: float) -> ta.SplineInterpolator:
    m = max(int((t1 - t0) / profile.cycle_s * 400), 24)
    wp = profile.sample(np.linspace(t0, t1, m))[0].T
    # Parametrise by joint-space arc length: at the stops the original timing has zero speed, a
    # singular parametrisation for toppra.
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(wp, axis=0), axis=1))])
    keep = np.concatenate([[True], np.diff(arc) > 1e-9])
    return ta.SplineInterpolator(arc[keep], wp[keep])


TorqueParams = tuple[np.ndarray, np.ndarray, np.ndarray]


def drive_torque_params(drive: DriveModel, path: Any, gridpoints: np.ndarray) -> TorqueParams:
    """The drive torque at each grid point as a + b s'' + c in toppra's x = s'^2: a from the
    path's curvature (qd = q_s), b from its slope, c the static torque. They depend on the path,
    the grid and the drive's dynamics, not on any cap or torque limit."""
    p, ps, pss = path.eval(gridpoints).T, path.evald(gridpoints).T, path.evaldd(gridpoints).T
    zero = np.zeros_like(p)
    c = drive.drive_torques(p, zero, zero).T
    a = drive.drive_torques(p, zero, ps).T - c
    b = drive.drive_torques(p, ps, pss).T - c
    return a, b, c


class DriveTorqueConstraint(tcon.JointTorqueConstraint):
    """toppra's joint torque constraint with the drive model's torques, vectorised over the grid
    (toppra's own calls inv_dyn once per grid point, three times). known: a grid and the path's
    drive_torque_params on it, used where toppra asks for that grid."""

    def __init__(self, drive: DriveModel, torque_limit: float,
                 known: tuple[np.ndarray, TorqueParams] | None = None) -> None:
        super().__init__(None, np.array([[-1.0, 1.0]] * 2) * torque_limit, np.zeros(2),
                         discretization_scheme=tcon.DiscretizationType.Interpolation)
        self.drive = drive
        self.known = known

    def compute_constraint_params(self, path: Any, gridpoints: np.ndarray) -> Any:
        if self.known is not None and np.array_equal(self.known[0], gridpoints):
            a, b, c = self.known[1]
        else:
            a, b, c = drive_torque_params(self.drive, path, gridpoints)
        F = np.vstack([np.eye(2), -np.eye(2)])
        g = np.concatenate([self.tau_lim[:, 1], -self.tau_lim[:, 0]])
        return canlinear_colloc_to_interpolate(a, b, c, F, g, None, None, gridpoints, identical=True)


class PathSpeedConstraint(tcon.linear_constraint.LinearConstraint):
    """A cap on the path speed s' at each grid point (toppra bounds x = s'^2)."""

    def __init__(self, sd_max: np.ndarray) -> None:
        super().__init__()
        self.dof = 2
        self.sd_max = sd_max

    def compute_constraint_params(self, path: Any, gridpoints: np.ndarray) -> Any:
        xbound = np.column_stack([np.zeros(gridpoints.size), self.sd_max**2])
        return None, None, None, None, None, None, xbound


def jerk_speed_cap(path: ta.SplineInterpolator, grid: np.ndarray, max_jerk: float, share: float) -> np.ndarray:
    """Path speed at each grid point at which the path's own third derivative alone makes
    share * max_jerk of jerk (q_sss s'^3), over the neighbouring grid points too: the speed the
    curves of the path allow whatever the time law's smoothing does."""
    psss = np.abs(path.cspl(grid, 3)).max(axis=1)
    near = np.maximum.reduce([np.roll(psss, k) for k in range(-3, 4)])
    return np.cbrt(share * max_jerk / np.maximum(near, 1e-12))


@dataclass(frozen=True)
class TimeLaw:
    """toppra's rest-to-rest time law s(t) (piecewise-constant s''), smoothed over a window w."""

    knots_t: np.ndarray  # (K,) times of the grid points
    s: np.ndarray  # (K,) path position, speed at them and the path acceleration after each
    sd: np.ndarray
    u: np.ndarray  # (K - 1,)
    integral: np.ndarray  # (K,) int_0^t s
    window: float = 0.0

    @classmethod
    def from_toppra(cls, grid: np.ndarray, sd: np.ndarray) -> TimeLaw:
        ds = np.diff(grid)
        u = (sd[1:] ** 2 - sd[:-1] ** 2) / (2 * ds)
        dt = 2 * ds / (sd[1:] + sd[:-1])
        t = np.concatenate([[0.0], np.cumsum(dt)])
        integ = np.concatenate([[0.0], np.cumsum(grid[:-1] * dt + 0.5 * sd[:-1] * dt**2 + u * dt**3 / 6)])
        return cls(knots_t=t, s=grid, sd=sd, u=u, integral=integ)

    @property
    def raw_duration(self) -> float:
        return float(self.knots_t[-1])

    @property
    def duration(self) -> float:
        return self.raw_duration + self.window

    def _at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The grid interval of each time t (clipped to the law), the time into it and its s''."""
        tc = np.clip(t, 0.0, self.raw_duration)
        i = np.clip(np.searchsorted(self.knots_t, tc, side='right') - 1, 0, self.u.size - 1)
        return i, tc - self.knots_t[i], self.u[i]

    def position(self, t: np.ndarray) -> np.ndarray:
        """s at times t: raw(t)[0] alone."""
        i, h, u = self._at(t)
        return self.s[i] + self.sd[i] * h + 0.5 * u * h**2

    def raw(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        """s, s', s'', int s at times t (any real: at rest before 0 and after the end)."""
        T = self.raw_duration
        i, h, u = self._at(t)
        s = self.s[i] + self.sd[i] * h + 0.5 * u * h**2
        sd = self.sd[i] + u * h
        integ = self.integral[i] + self.s[i] * h + 0.5 * self.sd[i] * h**2 + u * h**3 / 6
        inside = (t >= 0.0) & (t < T)
        integ = integ + np.where(t > T, (t - T) * self.s[-1], 0.0)
        return s, np.where(inside, sd, 0.0), np.where(inside, u, 0.0), np.where(t > 0, integ, 0.0)

    def check_times(self) -> np.ndarray:
        """A grid fine enough to see every peak: a uniform step plus either side of every point
        where s'' (hence the smoothed jerk) changes."""
        T = self.duration
        kinks = np.concatenate([self.knots_t, self.knots_t + self.window])
        eps = 1e-9
        extra = np.concatenate([kinks - eps, kinks + eps])
        return np.unique(np.clip(np.concatenate([np.linspace(0.0, T, int(T / CHECK_DT) + 2), extra]), 0.0, T))


# Gauss-Legendre nodes on [0, 1] for the window's position average (q is C1 with a piecewise
# smooth q'': 16 nodes leave well under 1e-6 rad).
_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)
_GL_X, _GL_W = (_GL_X + 1) / 2, _GL_W / 2


def raw_motion(path: ta.SplineInterpolator, law: TimeLaw, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """Position, velocity, acceleration (2, n) under toppra's law itself (no window) at times t
    (at rest before 0 and after its end)."""
    s, sd, sdd, _ = law.raw(np.asarray(t, dtype=float))
    s = np.clip(s, path.ss_waypoints[0], path.ss_waypoints[-1])
    cs = path.cspl
    ps = cs(s, 1).T
    return cs(s).T, ps * sd, ps * sdd + cs(s, 2).T * sd**2


def joint_motion(path: ta.SplineInterpolator, law: TimeLaw, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """Position, velocity, acceleration, jerk (2, n) of both cranks at stretch times t: the motion
    under toppra's law averaged over the law's window (none: toppra's own, zero jerk between steps)."""
    t = np.asarray(t, dtype=float)
    w = law.window
    q, qd, qdd = raw_motion(path, law, t)
    if w == 0.0:
        return q, qd, qdd, np.zeros_like(qd)
    q0, qd0, qdd0 = raw_motion(path, law, t - w)
    nodes = (t[None, :] - w * (1 - _GL_X[:, None])).ravel()
    # positions only at the nodes (raw_motion's first output, without its rates)
    sn = np.clip(law.position(nodes), path.ss_waypoints[0], path.ss_waypoints[-1])
    qn = path.cspl(sn).T.reshape(2, _GL_X.size, t.size)
    pos = (qn * _GL_W[None, :, None]).sum(axis=1)
    return pos, (q - q0) / w, (qd - qd0) / w, (qdd - qdd0) / w


@dataclass(frozen=True)
class _Caps:
    velocity: float
    acceleration: float
    torque: float | None


def _retime_stretch(path: ta.SplineInterpolator, caps: _Caps, drive: DriveModel | None, grid: np.ndarray,
                    sd_cap: np.ndarray | None = None, torque_params: TorqueParams | None = None) -> TimeLaw:
    """toppra's time-optimal law on the grid within the caps (and a path-speed cap per grid point);
    torque_params: drive_torque_params(drive, path, grid), where known."""
    vlim = np.array([[-1.0, 1.0]] * 2) * caps.velocity
    alim = np.array([[-1.0, 1.0]] * 2) * caps.acceleration
    cons: list[Any] = [tcon.JointVelocityConstraint(vlim), tcon.JointAccelerationConstraint(
        alim, discretization_scheme=tcon.DiscretizationType.Interpolation)]
    if drive is not None and caps.torque is not None:
        cons.append(DriveTorqueConstraint(drive, caps.torque, (grid, torque_params) if torque_params else None))
    if sd_cap is not None:
        cons.append(PathSpeedConstraint(sd_cap))
    inst = talgo.TOPPRA(cons, path, gridpoints=grid, parametrizer='ParametrizeConstAccel')
    inst.compute_parameterization(0.0, 0.0)
    data = inst.problem_data
    if data.sd_vec is None or not np.isfinite(data.sd_vec).all():
        raise LimitError('time scaling failed: toppra found no feasible timing for the limits (the drive '
                         'cannot hold the linkage on the path, or the limits are too tight)')
    return TimeLaw.from_toppra(np.asarray(data.gridpoints), np.maximum(np.asarray(data.sd_vec), 0.0))


def _jerk_window(path: ta.SplineInterpolator, law: TimeLaw, jerk: float) -> TimeLaw:
    """The law smoothed over the shortest window (to 2 %) whose joint jerk, every term of it, is
    within `jerk`; where the path's curves alone ask for more, the rounds of _fastest_stretch slow
    the path down there."""
    t = law.check_times()
    qdd = raw_motion(path, law, t)[2]

    def peak(w: float) -> float:
        return float(np.abs(qdd - raw_motion(path, law, t - w)[2]).max()) / w

    hi = max(float(np.ptp(qdd, axis=1).max()) / jerk, 1e-4)
    while peak(hi) > jerk and hi < law.raw_duration:
        hi *= 2
    lo = hi / 2
    while hi - lo > 0.02 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if peak(mid) <= jerk else (mid, hi)
    return replace(law, window=hi)


Piece = tuple[ta.SplineInterpolator, TimeLaw]


def _overshoot(path: ta.SplineInterpolator, law: TimeLaw, full: _Caps, max_jerk: float,
               drive: DriveModel | None) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """At each check time of a retimed stretch (closed form, every kink of the time law seen): the
    factor r by which the path speed is too high for the worst limit there (velocity ~ s',
    acceleration and torque ~ s'^2, jerk ~ s'^3; r <= 1 is within), the times, and the peaks."""
    t = law.check_times()
    q, qd, qdd, qddd = joint_motion(path, law, t)
    v = np.abs(qd).max(axis=0) / full.velocity
    a = np.abs(qdd).max(axis=0) / full.acceleration
    j = np.abs(qddd).max(axis=0) / max_jerk
    r = np.maximum.reduce([v, np.sqrt(a), np.cbrt(j)])
    use = np.zeros_like(r)
    if drive is not None:
        avail = drive.servo.peak_at(qd) * (1 - drive.servo.torque_margin)
        use = (np.abs(drive.drive_torques(q, qd, qdd)) / avail).max(axis=0)
        r = np.maximum(r, np.sqrt(use))
    peaks = dict(velocity=float(np.abs(qd).max()), acceleration=float(np.abs(qdd).max()),
                 jerk=float(np.abs(qddd).max()), torque_use=float(use.max()))
    return r, t, peaks


@dataclass(frozen=True)
class _Stretch:
    """A stretch's path, its toppra grid and, with a drive, the drive's torque parameters on that
    grid: none of them depends on a cap, so every round and every timing of one profile under one
    drive's dynamics (time_optimal_thermal's) shares them."""

    path: ta.SplineInterpolator
    grid: np.ndarray
    torque_params: TorqueParams | None


def _stretches(profile: CycleProfile, drive: DriveModel | None, gridpoints: int) -> list[_Stretch]:
    out = []
    for t0, t1 in _stretch_bounds(profile):
        path = _stretch_path(profile, t0, t1)
        grid = np.linspace(0.0, float(path.ss_waypoints[-1]), gridpoints + 1)
        out.append(_Stretch(path, grid, drive_torque_params(drive, path, grid) if drive is not None else None))
    return out


def _fastest_stretch(stretch: _Stretch, full: _Caps, max_jerk: float, drive: DriveModel | None,
                     max_rounds: int) -> Piece:
    """The shortest timing of one stretch within every limit.

    The window is the shortest that meets the whole jerk. Where the smoothed motion still breaks a
    limit (the jerk of a curve taken fast over the whole window, or a torque, which is not linear
    in the averaged motion), the path speed is capped there, below toppra's by the overshoot, and
    the stretch retimed. Should that not settle in max_rounds, the next entry of JERK_SHARES, then
    the whole stretch planned further inside the limits (FALLBACK_SCALES).
    """
    path, grid = stretch.path, stretch.grid
    ds = grid[1] - grid[0]
    best: Piece | None = None
    peaks: dict[str, float] = {}
    for scale, share in [(1.0, sh) for sh in JERK_SHARES] + [(f, FALLBACK_SHARE) for f in FALLBACK_SCALES]:
        if best is not None:  # the first that settles: the later entries plan more slowly
            break
        caps = _Caps(scale * SAFETY * full.velocity, scale * SAFETY * full.acceleration,
                     scale * SAFETY * full.torque if full.torque is not None else None)
        cap = (jerk_speed_cap(path, grid, max_jerk, share) if share is not None else  # else the velocity's own
               caps.velocity / np.maximum(np.abs(path.cspl(grid, 1)).max(axis=1), 1e-12))
        for _ in range(max_rounds):
            raw = _retime_stretch(path, caps, drive, grid, cap, stretch.torque_params)
            law = _jerk_window(path, raw, max_jerk)
            r, t, peaks = _overshoot(path, law, full, max_jerk, drive)
            if r.max() <= 1.0:
                if best is None or law.duration < best[1].duration:
                    best = (path, law)
                break
            # The stretch of path the window averages at each violating time, in the raw law.
            bad = r > 1.0
            s_hi = raw.raw(t[bad])[0]
            s_lo = raw.raw(t[bad] - law.window)[0]
            sd_raw = np.interp(grid, raw.s, raw.sd)
            for lo_, hi_, rr in zip(s_lo, s_hi, r[bad], strict=True):
                near = (grid >= lo_ - 2 * ds) & (grid <= hi_ + 2 * ds)
                cap[near] = np.minimum(cap[near], SAFETY * sd_raw[near] / rr)
    if best is not None:
        return best
    raise LimitError(f'time scaling: no timing within the limits after {max_rounds} rounds (last peaks: '
                     f'{peaks["velocity"]:.3g} rad/s, {peaks["acceleration"]:.3g} rad/s^2, {peaks["jerk"]:.3g} '
                     f'rad/s^3, {100 * peaks["torque_use"]:.0f} % of the usable torque)')


def _caps(limits: ServoLimits, drive: DriveModel | None) -> _Caps:
    vel = limits.max_velocity
    if drive is not None:
        vel = min(vel, drive.servo.max_crank_speed)
    return _Caps(vel, limits.max_acceleration, drive.servo.usable_torque(vel) if drive is not None else None)


def time_optimal(profile: CycleProfile, limits: ServoLimits, samples: int = 1440, max_rounds: int = 8,
                 drive: DriveModel | None = None, gridpoints: int = GRID_POINTS,
                 stretches: list[_Stretch] | None = None) -> CycleProfile:
    """The same path, retimed as fast as the limits allow (dwells kept): velocity, acceleration and
    jerk caps, and with a drive model the torque curve with its margin. Raises LimitError.
    stretches: _stretches(profile, a drive with the same dynamics, gridpoints), where known."""
    full = _caps(limits, drive)
    stretches = stretches if stretches is not None else _stretches(profile, drive, gridpoints)
    pieces = [_fastest_stretch(st, full, limits.max_jerk, drive, max_rounds) for st in stretches]
    return _assemble(profile, pieces, samples)


THERMAL_TOL = 0.01  # a holding timing within 1 % of the rating ends the search: the cycle to about 1 %
THERMAL_TRIES = 6  # timings per knob, the first guess included
# The least scale tried per knob: below a twentieth of the usable torque the linkage is not
# held; at a tenth of the clock the motion takes ten times its fastest, and slower timings take
# ever longer to plan for a cell nobody wants.
THERMAL_LEAST = dict(torque=0.05, clock=0.1)


def _next_scale(floor: float, fails: list[tuple[float, float]], held: tuple[float, float] | None) -> float:
    """Where to time next: the RMS use, nearly linear in either scale, interpolated (or, before
    any scale held, extrapolated from the two smallest that did not) to just under the rating,
    kept inside the bracket; halving where that line says nothing."""
    target = 1.0 - THERMAL_TOL / 2
    hi, r_hi = min(fails)
    if held is not None:
        lo, r_lo = held
        s = lo + (target - r_lo) * (hi - lo) / (r_hi - r_lo)
        return float(np.clip(s, lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo)))
    if len(fails) >= 2:
        s1, r1 = sorted(fails)[1]
        slope = (r1 - r_hi) / (s1 - hi)
        if slope > 0:
            s = hi - (r_hi - target) / slope
            if floor < s < hi:
                return max(s, 0.5 * (floor + hi))
    return 0.5 * (floor + hi)


def _largest_holding(timed: Callable[[float], tuple[CycleProfile, float]], over: float, first: float,
                     least: float) -> tuple[CycleProfile, float] | None:
    """The largest scale s in [least, 1) whose timing holds (timed(s)'s RMS use <= 1; at s = 1
    it is `over` > 1): from the guess `first`, a safeguarded secant on the RMS use (_next_scale)
    until a holding timing is within THERMAL_TOL of the rating or the bracket within 1 % of the
    scale. Scales too small to time at all (LimitError) raise the floor. None when none tried
    holds."""
    floor = 0.0
    fails: list[tuple[float, float]] = [(1.0, over)]
    held: tuple[float, float] | None = None
    found: tuple[CycleProfile, float] | None = None
    s = min(max(first, least), 0.98)
    for _ in range(THERMAL_TRIES):
        try:
            prof, use = timed(s)
        except LimitError:
            floor = s
        else:
            if use <= 1.0:
                held, found = (s, use), (prof, s)
            else:
                fails.append((s, use))
        hi = min(fails)[0]
        if held is not None and (held[1] >= 1.0 - THERMAL_TOL or hi - held[0] <= 0.01 * hi):
            break
        if held is None and max(floor, hi) <= least:  # the least scale tried and nothing held
            break
        s = max(_next_scale(floor, fails, held), least)
    return found


def time_optimal_thermal(profile: CycleProfile, limits: ServoLimits, drive: DriveModel,
                         samples: int = 1440) -> tuple[CycleProfile, dict[str, Any]]:
    """time_optimal, and where its RMS torque passes the continuous rating (the motor's heat: an
    integral over the cycle, which toppra's pointwise constraints cannot take) the fastest
    retiming that holds it (to about 1 %, _largest_holding): on the usable peak torque first (the accelerations
    lowered where the torque is spent, the speeds kept), else, where the linkage needs nearly all
    of its peak just to be held, on the caps as a slower clock would scale them (velocity s,
    acceleration s^2, jerk s^3). Returns the profile and {} or {'knob': 'torque' | 'clock',
    'scale': s}. LimitError where neither holds (gravity and the dwells alone heat the motor)."""

    def rms_use(prof: CycleProfile) -> float:
        return float(max(drive.torque_check(prof.t, prof.pos, prof.vel, prof.acc)['rms_use']))

    # The paths, grids and torque parameters of the stretches, once for every timing: the knobs
    # change caps and the torque margin, never the drive's dynamics.
    stretches = _stretches(profile, drive, GRID_POINTS)

    def by_torque(scale: float) -> tuple[CycleProfile, float]:
        m = drive.servo.torque_margin
        d = replace(drive, servo=replace(drive.servo, torque_margin=1.0 - scale * (1.0 - m)))
        prof = time_optimal(profile, limits, samples=samples, drive=d, stretches=stretches)
        return prof, rms_use(prof)

    def by_clock(scale: float) -> tuple[CycleProfile, float]:
        caps = ServoLimits(limits.max_velocity * scale, limits.max_acceleration * scale**2,
                           limits.max_jerk * scale**3)
        prof = time_optimal(profile, caps, samples=samples, drive=drive, stretches=stretches)
        return prof, rms_use(prof)

    fast = time_optimal(profile, limits, samples=samples, drive=drive, stretches=stretches)
    over = rms_use(fast)
    if over <= 1.0:
        return fast, {}
    # first guesses: the RMS use as if it went with the square root of the usable torque (nearly
    # so where the torque binds), or with the clock
    for knob, timed, first in (('torque', by_torque, (0.995 / over) ** 2), ('clock', by_clock, 0.995 / over)):
        found = _largest_holding(timed, over, first, THERMAL_LEAST[knob])
        if found is not None:
            return found[0], dict(knob=knob, scale=found[1])
    raise LimitError(f'the RMS torque passes the continuous rating of {drive.servo.name} at every speed tried '
                     f'({over:.2f} of it at the fastest, still over at {THERMAL_LEAST["clock"]:g} of its clock): '
                     'gravity and the dwells alone all but heat the motor; a larger servo or a lighter load')


def time_optimal_bound(profile: CycleProfile, limits: ServoLimits, drive: DriveModel | None = None,
                       gridpoints: int = 4000) -> float:
    """The shortest double cycle (s, dwells included) under the velocity, acceleration and torque
    limits with no jerk limit and no safety factor, on a fine grid: the bound the cell's profile is
    measured against."""
    full = _caps(limits, drive)
    moving = 0.0
    for t0, t1 in _stretch_bounds(profile):
        path = _stretch_path(profile, t0, t1)
        moving += _retime_stretch(path, full, drive, np.linspace(0.0, float(path.ss_waypoints[-1]),
                                                                 gridpoints + 1)).duration
    return moving + sum(e.dwell_s for e in profile.events)


def _assemble(profile: CycleProfile, pieces: list[Piece],
              samples: int) -> CycleProfile:
    events = sorted(profile.events, key=lambda e: e.t)
    cycle = sum(law.duration for _, law in pieces) + sum(e.dwell_s for e in events)
    t = np.linspace(0.0, cycle, samples + 1)
    pos = np.empty((2, t.size))
    vel = np.zeros((2, t.size))
    acc = np.zeros((2, t.size))
    new_events = []
    clock = 0.0
    fill = np.zeros(t.size, dtype=bool)
    for ev, piece in zip(events, [*pieces, None][:len(events)], strict=True):
        new_events.append(CycleEvent(t=clock, name=ev.name, dwell_s=ev.dwell_s))
        stop_pos = profile.sample(ev.t)[0][:, 0]
        in_dwell = (t >= clock) & (t < clock + ev.dwell_s)
        pos[:, in_dwell] = stop_pos[:, None]
        fill |= in_dwell
        clock += ev.dwell_s
        if piece is None:
            continue
        path, law = piece
        d = law.duration
        moving_now = (t >= clock) & (t <= clock + d) & ~fill
        q, qd, qdd, _ = joint_motion(path, law, np.clip(t[moving_now] - clock, 0.0, d))
        pos[:, moving_now], vel[:, moving_now], acc[:, moving_now] = q, qd, qdd
        fill |= moving_now
        clock += d
    # The closing sample is the start one cycle on.
    pos[:, -1] = pos[:, 0] + profile.winding
    vel[:, -1] = vel[:, 0]
    acc[:, -1] = acc[:, 0]
    return CycleProfile(t=t, pos=pos, vel=vel, acc=acc, events=tuple(new_events))


def packages_per_minute(profile: CycleProfile) -> float:
    """Two packages (M and N) per double cycle."""
    return 120.0 / profile.cycle_s


BINDING_USE = 0.9  # a limit binds where the motion uses this share of it or more


def _stretch_names(profile: CycleProfile) -> list[tuple[str, float, float]]:
    """(name, start, end) of each stretch of motion between the stops: 'P->M' and so on."""
    events = sorted(profile.events, key=lambda e: e.t)
    out = []
    for a, b in zip(events, [*events[1:], events[0]], strict=True):
        t0, t1 = a.t + a.dwell_s, b.t if b is not events[0] else profile.cycle_s
        if t1 > t0:
            out.append((f"{a.name.split(':')[-1]}->{b.name.split(':')[-1]}", t0, t1))
    return out


def throughput_report(profile: CycleProfile, limits: ServoLimits, drive: DriveModel) -> dict[str, Any]:
    """What a cycle gives and what binds where: cycle time, packages a minute, the torque check
    against the servo's curve (DriveModel.torque_check), and for each limit (velocity,
    acceleration, jerk from the samples, torque against the curve less its margin) the share of
    the moving time at which it is used to BINDING_USE or more, in all and per stretch."""
    moving = np.abs(profile.vel).max(axis=0) > 1e-6
    tau = drive.drive_torques(profile.pos, profile.vel, profile.acc)
    jerk = np.abs(np.diff(profile.acc, axis=1) / np.diff(profile.t)).max(axis=0) / limits.max_jerk
    use = {
        'velocity': np.abs(profile.vel).max(axis=0) / limits.max_velocity,
        'acceleration': np.abs(profile.acc).max(axis=0) / limits.max_acceleration,
        'jerk': np.concatenate([jerk, jerk[-1:]]),
        'torque': (np.abs(tau) / (drive.servo.peak_at(profile.vel) * (1 - drive.servo.torque_margin))).max(axis=0),
    }
    binds = {k: v >= BINDING_USE for k, v in use.items()}
    where: dict[str, dict[str, float]] = {}
    for name, t0, t1 in _stretch_names(profile):
        span = moving & (profile.t >= t0) & (profile.t <= t1)
        if span.any():
            shares = {k: float(b[span].mean()) for k, b in binds.items()}
            where[name] = {k: v for k, v in shares.items() if v > 0}
    torques = drive.torque_check(profile.t, profile.pos, profile.vel, profile.acc)
    return dict(cycle_s=profile.cycle_s, packages_per_minute=packages_per_minute(profile), servo=drive.servo.name,
                limits=dict(max_velocity=limits.max_velocity, max_acceleration=limits.max_acceleration,
                            max_jerk=limits.max_jerk, torque_margin=drive.servo.torque_margin),
                torques=torques,
                # the heat: an RMS over the whole cycle, so it binds the cycle or not
                thermal=dict(binds=bool(max(torques['rms_use']) >= BINDING_USE)),
                binding={k: float(b[moving].mean()) if moving.any() else 0.0 for k, b in binds.items()},
                binding_where=where)
