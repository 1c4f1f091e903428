"""Crank-profile fitting: from the crank angles at the desired points to a dense, timed profile.

`fit_profile` allocates time, relaxes the secondary knots within the path-error budget, lays
chords through the stops and samples both cranks; `cycle_profile` turns the result into the
streamable cycle with its P/M/N events.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache

import numpy as np
from threadpoolctl import ThreadpoolController

from ..linkage.kinematics import Mechanism, dyad_inverse
from ..linkage.path import DesiredPath, bounds_from_path, same_as_next
from . import splines, timing
from .chords import ChordPiece, chord_pieces, clear_far_velocities, crank_jacobian, point_error_fn, sample_chords
from .trajectory import CycleEvent, CycleProfile


@dataclass(frozen=True)
class CrankProfile:
    """A fitted crank profile: knot structure, timing, knot angles and dense samples."""

    knots: splines.Knots
    timeline: splines.Timeline
    y: np.ndarray  # (2, K) knot angles of theta1, theta5
    winds: tuple[float, float]
    samples: splines.Samples
    point_t: np.ndarray  # (n,) time at which the profile passes each desired point
    theta_points: np.ndarray  # (2, n) crank angles at the desired points
    rmse_budget_mm: float


@cache
def _blas() -> ThreadpoolController:
    return ThreadpoolController()  # scans the loaded libraries: once


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """OpenBLAS on one thread meanwhile, in this process and those it forks.

    The synthesis's linear algebra is small (at most a few hundred unknowns): OpenBLAS threads
    the ~100x100 solves of the relaxation and L-BFGS-B's BLAS calls, and their start-up and
    hand-offs cost several times the work, more so on a loaded machine or beside the synthesis's
    own worker processes; on one thread the same kernels give the same results to the bit
    (bench/fit_bench.py compares them)."""
    with _blas().limit(limits=1, user_api='blas'):
        yield


def fit_profile(path: DesiredPath, mech: Mechanism, theta1: np.ndarray, theta5: np.ndarray,
                settings: splines.ProfileSettings) -> CrankProfile:
    """Time allocation, relaxed fit at the secondary points and dense sampling of both cranks."""
    with one_blas_thread():
        return _fit_profile(path, mech, theta1, theta5, settings)


def _fit_profile(path: DesiredPath, mech: Mechanism, theta1: np.ndarray, theta5: np.ndarray,
                 settings: splines.ProfileSettings) -> CrankProfile:
    knots = splines.make_knots(path, settings)
    winds = (splines.winding(theta1), splines.winding(theta5))
    pok = knots.point_of_knot
    y = np.stack([theta1[pok], theta5[pok]])
    motion_s = settings.cycle_s - settings.total_dwell_s
    h = splines.initial_durations(y, winds, motion_s)
    if settings.optimise_timing:
        h = timing.optimise_durations(knots, y, winds, motion_s, h, acc_cap=settings.acc_cap)
    tl = splines.make_timeline(h, knots)
    if settings.relax:
        # The path error at the points depends on the knot angles only, not on their times, so
        # relax on the first timing, then re-time for the relaxed knots.
        free = np.flatnonzero(~knots.key)
        jac = crank_jacobian(mech, y[0, free], y[1, free])
        fit = timing.relax_knots(knots, tl, y, winds, point_error_fn(mech, path), jac, path.xy,
                               settings.rmse_target_mm, n_samples=720)
        y = fit.y
        if settings.optimise_timing:
            h = timing.optimise_durations(knots, y, winds, motion_s, tl.h, acc_cap=settings.acc_cap)
            tl = splines.make_timeline(h, knots)
    tl = splines.make_timeline(splines.snap_durations(tl.h, knots, settings.samples), knots)
    pieces: list[ChordPiece] = []
    locked = None
    if knots.stop_knots.size:
        pieces, locked = chord_pieces(mech, knots, tl, y, winds)
        locked = clear_far_velocities(mech, knots, tl, y, winds, path.cell or bounds_from_path(path), locked,
                                       {p.step for p in pieces})
    samples = splines.sample_profile(knots, tl, y, winds, settings.samples, locked=locked)
    if pieces:
        samples = sample_chords(mech, tl, pieces, samples)
    kop = knots.knot_of_point
    point_t = tl.knot_t[kop].copy()
    point_t[-1] = tl.knot_t[-1]  # the closing P is passed at the end of the cycle
    # The repeated P that starts sub-cycle 2 is left after the dwell at P.
    point_t[path.boundary + 1] = tl.depart_t[kop[path.boundary + 1]]
    theta_pts = np.stack([y[0][kop], y[1][kop]])
    theta_pts[:, -1] += np.array(winds)
    return CrankProfile(knots=knots, timeline=tl, y=y, winds=winds, samples=samples, point_t=point_t,
                        theta_points=theta_pts, rmse_budget_mm=settings.rmse_target_mm)


def mechanism_angles(path: DesiredPath, mech: Mechanism, branch_ab: int,
                     branch_fe: int) -> tuple[np.ndarray, np.ndarray]:
    """Crank angles theta1, theta5 at the desired points for a given (e.g. rounded) mechanism."""
    sames = same_as_next(path)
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
