"""Five-bar kinematics in the paper's frame (mm, rad), vectorised over a population.

Naming follows Zhang et al. 2023 (Figure 2): frame pivots A and F, crank AB (L1, theta1),
coupler BC (L2) with the ternary link BCD (L3 = BD, angle beta from BC to BD), link DE (L4),
crank FE (L5, theta5), frame AF (L6, angle alpha). C is the end effector (suction cup).

Both halves of the synthesis solve the same problem: an open 2R dyad O-K-T (crank O-K, coupler
K-T) that must carry its tip T through a closed sequence of points. That is `dyad_inverse`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

# Relative tolerance for "this point is at the farthest/nearest distance from the pivot".
EXTREME_RTOL = 1e-9
# A step smaller than this (rad) is a dwell, not a motion (the repeated P between sub-cycles).
DWELL_STEP_RAD = 1e-9


@dataclass(frozen=True)
class DyadSolution:
    """Inverse kinematics of a 2R dyad for a population of pivots (leading axis: candidate)."""

    crank: np.ndarray  # (pop,) crank length, mm
    coupler: np.ndarray  # (pop,) coupler length, mm
    theta: np.ndarray  # (pop, n) crank angle at each point, rad, unwrapped
    reach_min: np.ndarray  # (pop,) nearest pivot-to-tip distance, mm


def crank_branch_signs(dist: np.ndarray, same_as_next: np.ndarray, branch: np.ndarray,
                       extremes: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Sign of the crank's side of the pivot-tip line at each point.

    With crank = (max - min)/2 and coupler = (max + min)/2 of the pivot-tip distance, the dyad is
    fully stretched at the farthest point (angle KOT = 0) and fully folded at the nearest one
    (angle KOT = pi). A crank that turns fully round passes through those poses, so the side of
    the line O-T on which K lies, and with it the sign in theta = gamma +/- KOT, flips there.
    Elsewhere the sign must hold, or theta would jump.

    dist: (pop, n) distances; same_as_next: (n,) points that repeat (the P junction, the closing
    P), where the flip happens once, after the repeat; branch: (pop,) +/-1, the sign on the first
    segment (the two mirror-image assemblies); extremes: dist's row maxima and minima (pop,)
    where the caller has them.

    The flips around the closed cycle must be even in number for theta to return to its start. If
    they are odd, the last extreme is taken as a turning point (the crank touches the stretched or
    folded pose and comes back) instead of a pass.
    """
    dmax, dmin = extremes if extremes is not None else (dist.max(axis=1), dist.min(axis=1))
    dmax, dmin = dmax[:, None], dmin[:, None]
    tol = EXTREME_RTOL * dmax
    extreme = (dist >= dmax - tol) | (dist <= dmin + tol)
    flip = extreme & ~same_as_next[None, :]
    odd = flip.sum(axis=1) % 2 == 1
    if odd.any():
        last = flip.shape[1] - 1 - np.argmax(flip[:, ::-1], axis=1)
        flip[np.flatnonzero(odd), last[odd]] = False
    # The flip at point k applies from point k + 1 on.
    flips_before = np.cumsum(flip, axis=1) - flip
    return branch[:, None] * np.where(flips_before % 2 == 0, 1.0, -1.0)


@dataclass(frozen=True)
class DyadBranches:
    """dyad_inverse for both mirror assemblies of each candidate at once: what they share once,
    the crank angles per branch (leading axis: the branch, in the order asked for)."""

    crank: np.ndarray  # (pop,) mm
    coupler: np.ndarray  # (pop,) mm
    theta: np.ndarray  # (branches, pop, n) rad, unwrapped
    reach_min: np.ndarray  # (pop,) mm

    def solution(self, k: int) -> DyadSolution:
        return DyadSolution(crank=self.crank, coupler=self.coupler, theta=self.theta[k], reach_min=self.reach_min)


def dyad_branches(px: np.ndarray, py: np.ndarray, tx: np.ndarray, ty: np.ndarray, same_as_next: np.ndarray,
                  branches: np.ndarray, lengths: tuple[np.ndarray | float, np.ndarray | float] | None = None
                  ) -> DyadBranches:
    """dyad_inverse on coordinates given apart, for every branch sign in branches: (b,) or
    (b, pop) of +/-1. px, py: (pop,) pivots; tx, ty: (n,) or (pop, n) tips. The lengths, the
    distances and the angles are the same for every branch (only the side of the crank differs),
    so they are computed once."""
    dx = tx - px[:, None]
    dy = ty - py[:, None]
    dist = np.hypot(dx, dy)
    dmax = dist.max(axis=1)
    dmin = dist.min(axis=1)
    if lengths is None:
        crank = 0.5 * (dmax - dmin)
        coupler = 0.5 * (dmax + dmin)
    else:
        crank, coupler = (np.broadcast_to(np.asarray(v, dtype=float), dmax.shape) for v in lengths)
    with np.errstate(divide='ignore', invalid='ignore'):
        cos_kot = (crank[:, None] ** 2 + dist**2 - coupler[:, None] ** 2) / (2.0 * crank[:, None] * dist)
    kot = np.arccos(np.clip(cos_kot, -1.0, 1.0))
    gamma = np.arctan2(dy, dx)
    pop = dist.shape[0]
    signs = np.broadcast_to(np.asarray(branches, dtype=float).reshape(len(branches), -1), (len(branches), pop))
    base = crank_branch_signs(dist, same_as_next, np.ones(pop), extremes=(dmax, dmin))
    theta = unwrap(gamma + (signs[:, :, None] * base) * kot)
    return DyadBranches(crank=crank, coupler=coupler, theta=theta, reach_min=dmin)


def unwrap(p: np.ndarray) -> np.ndarray:
    """np.unwrap(p, axis=-1) (period 2 pi), the same values: its correction is zero wherever a
    step is below pi, so it is computed only at the steps that wrap (a few of each row's)."""
    dd = np.diff(p, axis=-1)
    wraps = ~(np.abs(dd) < np.pi)  # NaN steps too, as np.unwrap: they spread to the rest of the row
    correction = np.zeros_like(dd)
    if wraps.any():
        d = dd[wraps]
        dmod = np.mod(d + np.pi, 2 * np.pi) - np.pi
        dmod[(dmod == -np.pi) & (d > 0)] = np.pi
        correction[wraps] = dmod - d
    up = p.copy()
    up[..., 1:] = p[..., 1:] + correction.cumsum(axis=-1)
    return up


def dyad_inverse(pivot: np.ndarray, tip: np.ndarray, same_as_next: np.ndarray, branch: np.ndarray,
                 lengths: tuple[np.ndarray | float, np.ndarray | float] | None = None) -> DyadSolution:
    """Dyad lengths (Eqs. 1-3 / 10-12) and crank angles (Eqs. 4-5) for each candidate pivot.

    pivot: (pop, 2); tip: (n, 2) or (pop, n, 2) points the tip must pass, in cycle order;
    branch: (pop,) +/-1.
    lengths: given (crank, coupler) instead of the synthesised ones, for an existing mechanism;
    points it cannot reach get the nearest reachable angle.
    """
    sol = dyad_branches(pivot[:, 0], pivot[:, 1], tip[..., 0], tip[..., 1], same_as_next,
                        np.asarray(branch, dtype=float)[None], lengths)
    return sol.solution(0)


def count_reversals(theta: np.ndarray, cyclic: bool = True) -> np.ndarray:
    """Number of direction changes (peaks plus troughs) of each row of theta (pop, n).

    Zero steps are dwells, not reversals: the direction is compared across them. With cyclic,
    the motion repeats, so the change between the last and the first moving step counts too.
    """
    step = np.diff(theta, axis=1)
    direction = np.where(np.abs(step) > DWELL_STEP_RAD, np.sign(step), 0.0)
    moving = direction != 0
    # Dwells are compared across, so steps where every row dwells (a repeated point of the
    # path) drop out; where the rest moves in every row, each step is compared with the last.
    cols = moving.any(axis=0)
    if not cols.all():
        direction, moving = direction[:, cols], moving[:, cols]
    if moving.all():
        changes = (direction[:, 1:] != direction[:, :-1]).sum(axis=1)
        if cyclic and direction.shape[1]:
            changes = changes + (direction[:, 0] != direction[:, -1])
        return changes.astype(int)
    pop, m = direction.shape
    # Carry the last moving direction forward over dwells.
    last_idx = np.where(moving, np.arange(m)[None, :], -1)
    last_idx = np.maximum.accumulate(last_idx, axis=1)
    carried = np.where(last_idx >= 0, np.take_along_axis(direction, np.maximum(last_idx, 0), axis=1), 0.0)
    prev = np.concatenate([np.zeros((pop, 1)), carried[:, :-1]], axis=1)
    changes = (moving & (prev != 0) & (direction != prev)).sum(axis=1)
    if cyclic:
        first = np.take_along_axis(direction, np.argmax(moving, axis=1)[:, None], axis=1)[:, 0]
        last = carried[:, -1]
        changes = changes + ((first != 0) & (last != 0) & (first != last))
    return changes.astype(int)


def max_step(theta: np.ndarray) -> np.ndarray:
    """Largest crank step |dtheta| between adjacent points, per row (objective f1)."""
    return np.abs(np.diff(theta, axis=1)).max(axis=1)


def unit(angle: np.ndarray) -> np.ndarray:
    """Unit vectors (..., 2) of angles (...)."""
    return np.stack([np.cos(angle), np.sin(angle)], axis=-1)


@dataclass(frozen=True)
class Mechanism:
    """A complete five-bar: pivots, link lengths (mm), angles (rad) and assembly modes."""

    xA: float
    yA: float
    L1: float
    L2: float
    L3: float
    L4: float
    L5: float
    L6: float
    alpha: float
    beta: float
    # +1/-1: side of C-B on which D lies relative to B-E; fixed by the synthesis.
    assembly: int = 1

    @property
    def A(self) -> np.ndarray:
        return np.array([self.xA, self.yA])

    @property
    def F(self) -> np.ndarray:
        return self.A + self.L6 * np.array([np.cos(self.alpha), np.sin(self.alpha)])

    @property
    def total_length(self) -> float:
        return self.L1 + self.L2 + self.L3 + self.L4 + self.L5 + self.L6


MECH_KEYS = ('xA', 'yA', 'L1', 'L2', 'L3', 'L4', 'L5', 'L6', 'alpha', 'beta')


def mechanism_from_dict(m: dict[str, Any]) -> Mechanism:
    """A Mechanism from its JSON/YAML form (MECH_KEYS, optional assembly); KeyError/ValueError
    name what is missing or not a number."""
    return Mechanism(**{k: float(m[k]) for k in MECH_KEYS}, assembly=int(m.get('assembly', 1)))


@dataclass(frozen=True)
class Pose:
    """Forward kinematics result for arrays of crank angles."""

    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    E: np.ndarray
    assembles: np.ndarray  # bool: the loop B-D-E closes (|BE| strictly inside (|L3-L4|, L3+L4))


def forward(mech: Mechanism, theta1: np.ndarray, theta5: np.ndarray) -> Pose:
    """End-effector C and joints B, D, E from the two crank angles (any matching shapes)."""
    th1 = np.asarray(theta1, dtype=float)
    th5 = np.asarray(theta5, dtype=float)
    B = mech.A + mech.L1 * unit(th1)
    E = mech.F + mech.L5 * unit(th5)
    be = E - B
    dist = np.hypot(be[..., 0], be[..., 1])
    lo, hi = abs(mech.L3 - mech.L4), mech.L3 + mech.L4
    assembles = (dist > lo) & (dist < hi)
    # D is where the circles (B, L3) and (E, L4) meet; `assembly` picks the side of B-E.
    with np.errstate(invalid='ignore', divide='ignore'):
        a = (mech.L3**2 - mech.L4**2 + dist**2) / (2.0 * dist)
        h = np.sqrt(np.clip(mech.L3**2 - a**2, 0.0, None))
        ex = be / dist[..., None]
    ey = np.stack([-ex[..., 1], ex[..., 0]], axis=-1)
    D = B + a[..., None] * ex + mech.assembly * h[..., None] * ey
    bd = D - B
    theta3 = np.arctan2(bd[..., 1], bd[..., 0])
    C = B + mech.L2 * unit(theta3 - mech.beta)
    return Pose(B=B, C=C, D=D, E=E, assembles=assembles)


def assembly_mode(B: np.ndarray, D: np.ndarray, E: np.ndarray) -> int:
    """Side (+1/-1) of D relative to the directed line B->E, from one configuration."""
    be = E - B
    bd = D - B
    return 1 if be[0] * bd[1] - be[1] * bd[0] >= 0 else -1
