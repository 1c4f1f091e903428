"""Rigid-body dynamics of the five-bar in its vertical plane, ROS-free and vectorised.

SI throughout: the kinematics (kinematics.py) are in the paper's frame in mm; every length is
divided by 1000 here, so positions are m, torques N m, energies J. The paper's y axis points up,
so gravity is -y.

Four moving bodies, each with its own frame: crank AB (origin A, angle theta1), the ternary link
BCD (origin B, angle theta3 of BD; C lies at L2 along theta3 - beta), link DE (origin E, angle
theta4 of ED) and crank FE (origin F, angle theta5). The suction head and the package are a
point mass at C, each revolute joint's pin and bearings a point mass at B, D and E.

Inverse dynamics of the closed chain by virtual work (Kane's method): with the partial
velocities v_i^k = d p_i / d q_k and w_i^k = d theta_i / d q_k of each body's centre of mass, the
crank torques are tau_k = sum_i m_i v_i^k . (a_i + g y) + I_i w_i^k alpha_i. The loop's velocity
and acceleration equations (D reached from B and from E) give theta3, theta4 and their rates in
closed form; no constraint forces are needed, the joints do no work.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .kinematics import Mechanism, forward

MM = 1e-3
GRAVITY = 9.80665
N_BODIES = 4
BODY_NAMES = ('crank_ab', 'ternary_bcd', 'link_de', 'crank_fe')


@dataclass(frozen=True)
class Tube:
    """A square aluminium tube by default: side and wall in mm, density in kg/m^3."""

    side_mm: float = 30.0
    wall_mm: float = 2.0
    density_kg_m3: float = 2700.0

    def __post_init__(self) -> None:
        if not (self.side_mm > 0 and 0 < self.wall_mm <= self.side_mm / 2 and self.density_kg_m3 > 0):
            raise ValueError(f'tube: need side > 0, 0 < wall <= side/2, density > 0 (got {self})')

    @property
    def kg_per_m(self) -> float:
        inner = self.side_mm - 2 * self.wall_mm
        return (self.side_mm**2 - inner**2) * MM**2 * self.density_kg_m3


@dataclass(frozen=True)
class LoadModel:
    """What moves besides the tubes: the head and package at C, a pin and bearings at B, D, E."""

    tube: Tube = Tube()
    head_kg: float = 0.5
    package_kg: float = 0.3
    joint_kg: float = 0.08
    gravity_m_s2: float = GRAVITY

    def __post_init__(self) -> None:
        for k in ('head_kg', 'package_kg', 'joint_kg', 'gravity_m_s2'):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f'load model: {k} must be >= 0 and finite, got {v}')


def load_model_from_doc(doc: dict[str, Any]) -> LoadModel:
    """A LoadModel from the `load` section of config/servo.yaml; missing keys keep their default."""
    tube = Tube(**{k: float(v) for k, v in (doc.get('tube') or {}).items()})
    rest = {k: float(v) for k, v in doc.items() if k != 'tube'}
    try:
        return LoadModel(tube=tube, **rest)
    except TypeError as exc:
        raise ValueError(f'load model: unknown key ({exc})') from None


@dataclass(frozen=True)
class Inertia:
    """Mass (kg), centre of mass in the body's frame (m) and inertia about it (kg m^2), per body."""

    mass: np.ndarray  # (4,)
    com: np.ndarray  # (4, 2)
    inertia: np.ndarray  # (4,)
    gravity_m_s2: float = GRAVITY


def _lump(parts: list[tuple[float, tuple[float, float], float]]) -> tuple[float, np.ndarray, float]:
    """One body from parts (mass, centre, own inertia): total mass, centre, inertia about it."""
    m = np.array([p[0] for p in parts])
    c = np.array([p[1] for p in parts], dtype=float)
    own = np.array([p[2] for p in parts])
    M = float(m.sum())
    com = (m[:, None] * c).sum(axis=0) / M if M > 0 else np.zeros(2)
    inertia = float((own + m * ((c - com) ** 2).sum(axis=1)).sum())
    return M, com, inertia


def _rod(kg_per_m: float, length_m: float, end: tuple[float, float]) -> tuple[float, tuple[float, float], float]:
    m = kg_per_m * length_m
    return m, (end[0] / 2, end[1] / 2), m * length_m**2 / 12


def inertia_of(mech: Mechanism, load: LoadModel) -> Inertia:
    """The bodies' inertia from the link lengths and the load model (ternary link: tubes BC and BD)."""
    lam = load.tube.kg_per_m
    L1, L2, L3, L4, L5 = (v * MM for v in (mech.L1, mech.L2, mech.L3, mech.L4, mech.L5))
    C = (L2 * np.cos(-mech.beta), L2 * np.sin(-mech.beta))
    bodies = [
        [_rod(lam, L1, (L1, 0.0)), (load.joint_kg, (L1, 0.0), 0.0)],  # pin B
        [_rod(lam, L2, C), _rod(lam, L3, (L3, 0.0)), (load.head_kg + load.package_kg, C, 0.0)],
        [_rod(lam, L4, (L4, 0.0)), (load.joint_kg, (L4, 0.0), 0.0)],  # pin D
        [_rod(lam, L5, (L5, 0.0)), (load.joint_kg, (L5, 0.0), 0.0)],  # pin E
    ]
    lumped = [_lump(b) for b in bodies]
    return Inertia(mass=np.array([b[0] for b in lumped]), com=np.array([b[1] for b in lumped]),
                   inertia=np.array([b[2] for b in lumped]), gravity_m_s2=load.gravity_m_s2)


def _u(a: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(a), np.sin(a)])


def _n(a: np.ndarray) -> np.ndarray:
    return np.stack([-np.sin(a), np.cos(a)])


def _perp(v: np.ndarray) -> np.ndarray:
    return np.stack([-v[1], v[0]])


@dataclass(frozen=True)
class BodyMotion:
    """Angle, rate and angular acceleration (4, n) of each body; centres of mass (4, 2, n) in m."""

    angle: np.ndarray
    omega: np.ndarray
    alpha: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray


class SingularPoseError(ValueError):
    """The loop B-D-E does not close, or BD and ED are aligned (no unique motion of the coupler)."""


@dataclass(frozen=True)
class _Pose:
    """What body_motion needs of the poses alone (m, rad), shared by every motion at them."""

    q: np.ndarray
    n1: np.ndarray  # crank AB's normal and direction (2, n)
    u1: np.ndarray
    n5: np.ndarray  # crank FE's
    u5: np.ndarray
    u3: np.ndarray  # the directions of BD and ED
    u4: np.ndarray
    c1: np.ndarray  # the loop's 2x2 columns and determinant (Cramer's rule)
    c2: np.ndarray
    det: np.ndarray
    lengths: tuple[float, float, float, float]  # L1, L3, L4, L5
    angle: np.ndarray  # (4, n)
    origin: np.ndarray  # (4, 2, n)
    r: np.ndarray  # (4, 2, n) centre of mass from each body's origin
    rp: np.ndarray


def _pose(mech: Mechanism, inertia: Inertia, q: np.ndarray) -> _Pose:
    pose = forward(mech, q[0], q[1])
    if not pose.assembles.all():
        raise SingularPoseError(f'the loop B-D-E does not close at {int((~pose.assembles).sum())} of the poses')
    A, F = mech.A * MM, mech.F * MM
    B, D, E = pose.B.T * MM, pose.D.T * MM, pose.E.T * MM
    th3 = np.arctan2(D[1] - B[1], D[0] - B[0])
    th4 = np.arctan2(D[1] - E[1], D[0] - E[0])
    L1, L3, L4, L5 = (v * MM for v in (mech.L1, mech.L3, mech.L4, mech.L5))
    # D = B + L3 u3 = E + L4 u4: L3 w3 n3 - L4 w4 n4 = E' - B', and for accelerations
    # L3 a3 n3 - L4 a4 n4 = E'' - B'' + L3 w3^2 u3 - L4 w4^2 u4. Cramer's rule on the 2x2.
    c1, c2 = L3 * _n(th3), -L4 * _n(th4)
    det = c1[0] * c2[1] - c1[1] * c2[0]
    if np.any(np.abs(det) < 1e-9 * L3 * L4):
        raise SingularPoseError('BD and ED are aligned: the coupler is at a dead point')
    n = q.shape[1]
    angle = np.stack([q[0], th3, th4, q[1]])
    origin = np.stack([np.broadcast_to(A[:, None], (2, n)), B, E, np.broadcast_to(F[:, None], (2, n))])
    c, s = np.cos(angle), np.sin(angle)
    r = np.stack([c * inertia.com[:, 0, None] - s * inertia.com[:, 1, None],
                  s * inertia.com[:, 0, None] + c * inertia.com[:, 1, None]], axis=1)  # (4, 2, n)
    return _Pose(q=q, n1=_n(q[0]), u1=_u(q[0]), n5=_n(q[1]), u5=_u(q[1]), u3=_u(th3), u4=_u(th4), c1=c1, c2=c2,
                 det=det, lengths=(L1, L3, L4, L5), angle=angle, origin=origin, r=r,
                 rp=np.stack([-r[:, 1], r[:, 0]], axis=1))


def _motion(p: _Pose, qd: np.ndarray, qdd: np.ndarray) -> BodyMotion:
    L1, L3, L4, L5 = p.lengths
    w1, w5, a1, a5 = qd[0], qd[1], qdd[0], qdd[1]
    Bd = L1 * w1 * p.n1
    Ed = L5 * w5 * p.n5
    Bdd = L1 * a1 * p.n1 - L1 * w1**2 * p.u1
    Edd = L5 * a5 * p.n5 - L5 * w5**2 * p.u5
    c1, c2, det = p.c1, p.c2, p.det

    def solve(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (r[0] * c2[1] - r[1] * c2[0]) / det, (c1[0] * r[1] - c1[1] * r[0]) / det

    w3, w4 = solve(Ed - Bd)
    a3, a4 = solve(Edd - Bdd + L3 * w3**2 * p.u3 - L4 * w4**2 * p.u4)
    n = p.q.shape[1]
    omega = np.stack([w1, w3, w4, w5])
    alpha = np.stack([a1, a3, a4, a5])
    origin_v = np.stack([np.zeros((2, n)), Bd, Ed, np.zeros((2, n))])
    origin_a = np.stack([np.zeros((2, n)), Bdd, Edd, np.zeros((2, n))])
    return BodyMotion(angle=p.angle, omega=omega, alpha=alpha, pos=p.origin + p.r,
                      vel=origin_v + omega[:, None] * p.rp,
                      acc=origin_a + alpha[:, None] * p.rp - omega[:, None] ** 2 * p.r)


def _as_rows(*xs: np.ndarray) -> list[np.ndarray]:
    return [np.atleast_2d(np.asarray(x, dtype=float)).reshape(2, -1) for x in xs]


def body_motion(mech: Mechanism, inertia: Inertia, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> BodyMotion:
    """Motion of every body for crank angles, rates and accelerations q, qd, qdd (2, n)."""
    q, qd, qdd = _as_rows(q, qd, qdd)
    return _motion(_pose(mech, inertia, q), qd, qdd)


def crank_torques(mech: Mechanism, inertia: Inertia, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """Torques (2, n) N m the two cranks must apply for the motion q, qd, qdd (2, n) (rad, /s, /s^2).

    Positive torque turns a crank the way its angle grows. Joint friction is not modelled.
    """
    q, qd, qdd = _as_rows(q, qd, qdd)
    pose = _pose(mech, inertia, q)  # once for the motion and both partial velocities
    m = _motion(pose, qd, qdd)
    zero = np.zeros_like(q)
    g = np.array([0.0, inertia.gravity_m_s2])[None, :, None]
    force = inertia.mass[:, None, None] * (m.acc + g)  # (4, 2, n): d'Alembert force plus weight
    moment = inertia.inertia[:, None] * m.alpha  # (4, n)
    tau = np.empty_like(q)
    for k in range(2):
        unit = zero.copy()
        unit[k] = 1.0
        partial = _motion(pose, unit, zero)  # partial velocities for q_k
        tau[k] = (force * partial.vel).sum(axis=(0, 1)) + (moment * partial.omega).sum(axis=0)
    return tau


def static_torques(mech: Mechanism, inertia: Inertia, q: np.ndarray) -> np.ndarray:
    """Torques (2, n) that hold the linkage still at q against gravity."""
    q = np.atleast_2d(np.asarray(q, dtype=float)).reshape(2, -1)
    return crank_torques(mech, inertia, q, np.zeros_like(q), np.zeros_like(q))


def potential_energy(mech: Mechanism, inertia: Inertia, q: np.ndarray) -> np.ndarray:
    """Gravitational potential energy (n,) J, zero at the paper's y = 0 (the crate's rim)."""
    q = np.atleast_2d(np.asarray(q, dtype=float)).reshape(2, -1)
    m = body_motion(mech, inertia, q, np.zeros_like(q), np.zeros_like(q))
    return inertia.gravity_m_s2 * (inertia.mass[:, None] * m.pos[:, 1]).sum(axis=0)


def kinetic_energy(mech: Mechanism, inertia: Inertia, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """Kinetic energy (n,) J of the moving bodies."""
    q = np.atleast_2d(np.asarray(q, dtype=float)).reshape(2, -1)
    m = body_motion(mech, inertia, q, qd, np.zeros_like(q))
    return 0.5 * ((inertia.mass[:, None] * (m.vel**2).sum(axis=1)) + inertia.inertia[:, None] * m.omega**2).sum(axis=0)
