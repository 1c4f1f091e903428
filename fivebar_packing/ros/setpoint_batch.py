"""The setpoint stream's messages, serialised a batch of periods at a time (trajectory_node).

A batch holds the /fivebar/joint_trajectory messages of periods n0, n0 + 1, ... of one stream
clock, computed in one vectorised pass under one plan of the sequencer and one set of
parameters; the stream takes its rows while both hold and computes a new batch when either
changes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .cdr import SetpointsCdr

# setpoints at times (m,) -> positions, velocities, accelerations, each (m, 2)
Setpoints = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class SetpointBatch:
    base: float  # the stream clock: period n is at base + n * period
    n0: int
    raw: np.ndarray  # (periods, message size) uint8 CDR
    revision: int  # the sequencer's plan they were computed under
    params: object  # the parameters they were computed under (by identity)

    def index(self, base: float, n: int, revision: int, params: object) -> int:
        """Row of the message for period n, -1 if this batch does not hold it."""
        i = n - self.n0
        ok = base == self.base and revision == self.revision and params is self.params and 0 <= i < len(self.raw)
        return i if ok else -1


class SetpointBatcher:
    """Batches of one stream: its identity (header.frame_id) and its clock's zero in ROS time
    (header.stamp of the setpoint at stream time t is ros_t0_ns + t)."""

    def __init__(self, identity: str, ros_t0_ns: int):
        self.identity, self.ros_t0_ns = identity, ros_t0_ns
        self._encoder: SetpointsCdr | None = None

    def batch(self, setpoints: Setpoints, period: float, base: float, n: int, k: int, lookahead_s: float,
              lookahead_stride: int, joint_names: tuple[str, ...], revision: int, params: object) -> SetpointBatch:
        """The messages of periods n .. n + k - 1: each the setpoint now and its look-ahead."""
        # Look-ahead points every `lookahead_stride` periods: the bridge interpolates between them
        # (cubic Hermite on position and velocity); 11 points instead of 51 keep messages small.
        step = period * lookahead_stride
        n_points = round(lookahead_s / step) + 1
        ts = base + period * np.arange(n, n + k)
        pos, vel, acc = setpoints((ts[:, None] + step * np.arange(n_points)).ravel())
        key = (n_points, step, joint_names, 2, self.identity)
        if self._encoder is None or self._encoder.key != key:
            self._encoder = SetpointsCdr(n_points, step, joint_names, frame_id=self.identity)
        stamps = self.ros_t0_ns + np.round(ts * 1e9).astype(np.int64)
        shape = (k, n_points, 2)
        raw = self._encoder.encode(stamps, pos.reshape(shape), vel.reshape(shape), acc.reshape(shape))
        return SetpointBatch(base, n, raw, revision, params)
