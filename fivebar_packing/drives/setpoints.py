"""What the CAN bridge needs without CAN: unit conversion, setpoint checks and sampling.

* `JointCalibration` maps crank angles (rad, paper frame, unwrapped) to drive counts (int32,
  wrapping as CiA 402 position counters do) and back.
* `SetpointWindow` is one /fivebar/joint_trajectory message in core form: the setpoint at its
  stamp and the look-ahead after it. `check_window` refuses anything unsafe with a reason;
  `SetpointWindow.sample` interpolates (cubic Hermite) at the bus time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .native import mc as _motor_core

INT32_SPAN = 1 << 32


class SetpointError(ValueError):
    """A setpoint that must not reach the bus; the message names why."""


@dataclass(frozen=True)
class JointCalibration:
    """One crank's drive: node id, encoder counts per motor turn, gear ratio (motor turns per
    crank turn), direction (+1 or -1: sign of counts per positive theta) and the count at theta = 0."""

    name: str
    node_id: int
    counts_per_rev: int = 10000
    gear_ratio: float = 1.0
    direction: int = 1
    zero_offset: int = 0

    def __post_init__(self) -> None:
        if not 1 <= self.node_id <= 127:
            raise ValueError(f'{self.name}: node_id must lie in 1..127, got {self.node_id}')
        if self.counts_per_rev <= 0 or not self.gear_ratio > 0:
            raise ValueError(f'{self.name}: counts_per_rev and gear_ratio must be positive')
        if self.direction not in (1, -1):
            raise ValueError(f'{self.name}: direction must be 1 or -1, got {self.direction}')

    @property
    def counts_per_rad(self) -> float:
        return self.direction * self.counts_per_rev * self.gear_ratio / (2 * math.pi)

    def to_counts(self, theta: float) -> int:
        """Target position for 0x607A: int32, wrapped modulo 2**32 like the drive's counter."""
        c = round(self.zero_offset + theta * self.counts_per_rad)
        return (c + (1 << 31)) % INT32_SPAN - (1 << 31)

    def to_rad(self, counts: int, near: float | None = None) -> float:
        """Crank angle of a position count; with `near` (rad), the unwrapped angle nearest it."""
        c = float(counts - self.zero_offset)
        if near is not None:
            expected = near * self.counts_per_rad
            c += INT32_SPAN * round((expected - c) / INT32_SPAN)
        return c / self.counts_per_rad

    def velocity_to_counts(self, omega: float) -> float:
        return omega * self.counts_per_rad

    def velocity_to_rad(self, counts_per_s: float) -> float:
        return counts_per_s / self.counts_per_rad


@dataclass(frozen=True)
class JointLimits:
    """Per-joint position range (rad) and the shared velocity and acceleration limits. The cranks
    turn fully, so the position range is wide by default; narrow it where cables limit travel."""

    position_min: tuple[float, float] = (-1e6, -1e6)
    position_max: tuple[float, float] = (1e6, 1e6)
    max_velocity: float = 6.0
    max_acceleration: float = 40.0


@dataclass(frozen=True)
class SetpointWindow:
    """Setpoints from one stream message: times (s, bus clock), positions, velocities and
    accelerations (m, 2) in rad, rad/s, rad/s^2."""

    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray

    @property
    def stamp(self) -> float:
        return float(self.t[0])

    @property
    def end(self) -> float:
        return float(self.t[-1])

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Position and velocity at t by cubic Hermite interpolation; None past the look-ahead.
        The motor core's own sampling (native), so the bus and this agree exactly."""
        return _motor_core.sample_window(self.t, self.pos, self.vel, t)


def check_window(names: list[str], expected: tuple[str, ...], t: np.ndarray, pos: np.ndarray,
                 vel: np.ndarray | None, acc: np.ndarray | None, limits: JointLimits) -> SetpointWindow:
    """A SetpointWindow from raw message fields, or SetpointError naming what is unsafe.

    Joints may come in any order; they are reordered to `expected`. Missing velocities or
    accelerations are refused too: the bridge does not guess them.
    """
    if sorted(names) != sorted(expected) or len(names) != len(expected):
        raise SetpointError(f'joint names {list(names)} are not {list(expected)}')
    order = [list(names).index(n) for n in expected]
    if t.size == 0:
        raise SetpointError('no points')
    if vel is None or acc is None:
        raise SetpointError('every point needs positions, velocities and accelerations')
    return checked_window(t, pos[:, order], vel[:, order], acc[:, order], limits, expected)


def checked_window(t: np.ndarray, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, limits: JointLimits,
                   names: tuple[str, ...]) -> SetpointWindow:
    """The window of fields already in the order of `names`, or SetpointError naming what is unsafe."""
    # The checks are the motor core's (native): the core applies the same ones to every window
    # it is handed, so a window this passes is one the bus would take.
    why = _motor_core.check_window(t, pos, vel, acc, tuple(limits.position_min), tuple(limits.position_max),
                                   limits.max_velocity, limits.max_acceleration, list(names))
    if why:
        raise SetpointError(why)
    return SetpointWindow(t=t, pos=pos, vel=vel, acc=acc)


def interpolation_period(period_s: float) -> tuple[int, int]:
    """0x60C2 (value, index) with value * 10**index = period_s, value an integer 1..255."""
    for index in range(-3, -7, -1):
        value = period_s / 10.0**index
        if abs(value - round(value)) < 1e-6 and 1 <= round(value) <= 255:
            return round(value), index
    raise ValueError(f'no 0x60C2 encoding for a period of {period_s} s')
