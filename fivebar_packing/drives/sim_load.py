"""The load the simulated drives feel: tables over both crank angles of the linkage's dynamics,
with the servo's peak torque curve, for the native SimBus (sim.cpp, `load` of mc.SimBus).

The two cranks are coupled (the off-diagonal of the mass matrix is as large as its diagonal on the
cell's path), so the table holds the whole closed-chain inverse dynamics in the form
tau = M(q) qdd + h(q, qd) + G(q), with h quadratic in the crank rates:

    h_k = c_k[0] w1^2 + c_k[1] w1 w5 + c_k[2] w5^2

M includes the rotor and gearbox inertia (servo.reflected_inertia), G is the gravity torque. Each
of the 11 entries (M11, M12, M22, c1 x3, c2 x3, G1, G2) is sampled on an n x n grid over
[0, 2 pi) x [0, 2 pi) (the cranks turn fully) and interpolated bilinearly, periodically. Where the
linkage does not assemble, or is within a few degrees of a dead point (where M grows without
bound), the nearest good grid value stands in: the cell's path stays clear of both.

At each SYNC the bus hands every following drive the acceleration its CSP lag asks for; where a
crank's torque would pass the peak curve at its speed (without the planning margin: the sim is the
machine), that torque is held at the curve and the accelerations follow from the dynamics. A too
fast profile then lags and ends in a following-error fault.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..config import shipped_config
from ..linkage.dynamics import SingularPoseError
from ..linkage.kinematics import Mechanism, forward, mechanism_from_dict
from ..motion.servo import RPM, DriveModel, drive_model
from .setpoints import JointCalibration

GRID = 144  # 2.5 degrees per cell
# Grid points whose coupler is within this of a dead point (|sin| of the angle between BD and ED).
DEAD_POINT_SIN = 0.1
ENTRIES = ('m11', 'm12', 'm22', 'c1_11', 'c1_15', 'c1_55', 'c5_11', 'c5_15', 'c5_55', 'g1', 'g5')


@dataclass(frozen=True)
class LoadTable:
    """The dynamics of a mechanism on a periodic grid: values (11, n, n) in ENTRIES order, axis 1
    over theta1 and axis 2 over theta5, both from 0 in steps of 2 pi / n."""

    values: np.ndarray
    curve_rad_s: tuple[float, ...]  # the peak curve at the crank: speeds, rad/s ...
    curve_nm: tuple[float, ...]  # ... and torques, N m (0 beyond the last speed)
    name: str = ''

    @property
    def n(self) -> int:
        return int(self.values.shape[1])

    def at(self, q: np.ndarray) -> np.ndarray:
        """The 11 entries (11, m) at crank angles q (2, m), interpolated as the native drive does."""
        q = np.asarray(q, dtype=float).reshape(2, -1)
        h = 2 * np.pi / self.n
        x = np.mod(q, 2 * np.pi) / h
        i = np.floor(x).astype(int)
        f = x - i
        i0, j0 = i[0] % self.n, i[1] % self.n
        i1, j1 = (i0 + 1) % self.n, (j0 + 1) % self.n
        v = self.values
        return (v[:, i0, j0] * (1 - f[0]) * (1 - f[1]) + v[:, i1, j0] * f[0] * (1 - f[1])
                + v[:, i0, j1] * (1 - f[0]) * f[1] + v[:, i1, j1] * f[0] * f[1])

    def torques(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Drive torques (2, m) from the table (compare DriveModel.drive_torques)."""
        e = self.at(q)
        qd = np.asarray(qd, dtype=float).reshape(2, -1)
        qdd = np.asarray(qdd, dtype=float).reshape(2, -1)
        quad = np.stack([qd[0] ** 2, qd[0] * qd[1], qd[1] ** 2])
        t1 = e[0] * qdd[0] + e[1] * qdd[1] + (e[3:6] * quad).sum(axis=0) + e[9]
        t5 = e[1] * qdd[0] + e[2] * qdd[1] + (e[6:9] * quad).sum(axis=0) + e[10]
        return np.stack([t1, t5])


def _fill_nearest(values: np.ndarray, good: np.ndarray) -> np.ndarray:
    """Bad grid points take the value of a good neighbour, growing out from the good region
    (periodic), until none is left."""
    out = values.copy()
    good = good.copy()
    if not good.any():
        raise ValueError('the mechanism assembles nowhere on the grid')
    while not good.all():
        for axis in (0, 1):
            for step in (1, -1):
                nb_good = np.roll(good, step, axis=axis)
                take = nb_good & ~good
                out[:, take] = np.roll(out, step, axis=axis + 1)[:, take]
                good = good | take
    return out


def load_table(drive: DriveModel, n: int = GRID) -> LoadTable:
    """The LoadTable of a drive model (mechanism, load and servo) on an n x n grid."""
    mech = drive.mech
    g = np.arange(n) * 2 * np.pi / n
    q1, q5 = (a.ravel() for a in np.meshgrid(g, g, indexing='ij'))
    pose = forward(mech, q1, q5)
    bd, ed = pose.D - pose.B, pose.D - pose.E
    with np.errstate(invalid='ignore'):
        sin = np.abs(bd[:, 0] * ed[:, 1] - bd[:, 1] * ed[:, 0]) / (mech.L3 * mech.L4)
    good = pose.assembles & (sin > DEAD_POINT_SIN)
    q = np.stack([q1[good], q5[good]])
    z = np.zeros_like(q)
    one = np.ones(q.shape[1])
    e1, e5 = np.stack([one, 0 * one]), np.stack([0 * one, one])
    try:
        G = drive.drive_torques(q, z, z)
        m1 = drive.drive_torques(q, z, e1) - G
        m5 = drive.drive_torques(q, z, e5) - G
        h1 = drive.drive_torques(q, e1, z) - G
        h5 = drive.drive_torques(q, e5, z) - G
        h15 = drive.drive_torques(q, e1 + e5, z) - G - h1 - h5
    except SingularPoseError as exc:  # the filter above should have kept every pose clear
        raise ValueError(f'load table: {exc}') from None
    vals = np.zeros((len(ENTRIES), n * n))
    rows = [m1[0], 0.5 * (m1[1] + m5[0]), m5[1], h1[0], h15[0], h5[0], h1[1], h15[1], h5[1], G[0], G[1]]
    for k, r in enumerate(rows):
        vals[k, good] = r
    vals = _fill_nearest(vals.reshape(len(ENTRIES), n, n), good.reshape(n, n))
    servo = drive.servo
    rpm, motor_nm = np.array(servo.peak_torque).T
    return LoadTable(values=vals, curve_rad_s=tuple((rpm * RPM / servo.gear_ratio).tolist()),
                     curve_nm=tuple((motor_nm * servo.gear_ratio * servo.efficiency).tolist()), name=servo.name)


def mechanism_file(path: Path | str | None = None) -> Mechanism:
    """The mechanism of a YAML file with a `mechanism` section (config/paper_mechanism.yaml, the
    cell's start state, by default) or of a synthesis state.json (its `mechanism`)."""
    f = Path(path) if path else shipped_config('paper_mechanism.yaml')
    doc = yaml.safe_load(f.read_text()) or {}
    if not isinstance(doc, dict) or not isinstance(doc.get('mechanism'), dict):
        raise ValueError(f'{f}: no mechanism section')
    try:
        return mechanism_from_dict(doc['mechanism'])
    except (KeyError, ValueError, TypeError) as exc:
        raise ValueError(f'{f}: mechanism: {exc}') from None


def sim_load_doc(table: LoadTable, joints: tuple[JointCalibration, JointCalibration]) -> dict[str, Any]:
    """The `load` argument of mc.SimBus: the table and both drives' calibration (counts to rad)."""
    return dict(node_ids=[j.node_id for j in joints], counts_per_rad=[j.counts_per_rad for j in joints],
                zero_offset=[j.zero_offset for j in joints], n=table.n,
                values=np.ascontiguousarray(table.values, dtype=float).ravel().tolist(),
                curve_rad_s=list(table.curve_rad_s), curve_nm=list(table.curve_nm))


def cell_load_table(mech_file: Path | str | None = None, servo_file: Path | str | None = None) -> LoadTable:
    """The table of a mechanism file (default: the paper's, the cell's start state) under
    config/servo.yaml (or another file of its form)."""
    return load_table(drive_model(mechanism_file(mech_file), servo_file))
