"""The pick/place cycle sequencer: P (pick) -> M (place) -> P (pick) -> N (place) -> P, again and again.

`CellSequencer` turns a cycle profile and start/stop/resume commands into setpoints at any time,
as a plan of segments (hold, jerk-limited move, cycling). Advancing it past P/M/N arrivals
yields the cycle events; it counts packages and pauses at P when the crate is full.
It is ROS-free and deterministic: time is passed in, never read.

A double cycle places two packages, so `cycles` is packages placed // 2: a stop, fault or
recovery restarts from P (the interrupted cycle's places stay counted, its pick is not repeated
while carrying), and counting arrivals at the cycle boundary instead lost a cycle with each
restart.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from ..motion.moves import Move, move_to, stop_from
from ..motion.trajectory import CycleProfile, LimitError, ServoLimits, check_profile


@dataclass(frozen=True)
class CrateConfig:
    """Packages per crate: 2 columns (M and N) x rows x layers (Table 1: crate 565 x 365 x 330 mm,
    package 180 x 180 x 60 mm: 2 rows across 365 mm, 5 layers in 330 mm)."""

    rows: int = 2
    layers: int = 5

    def __post_init__(self) -> None:
        if self.rows < 1 or self.layers < 1:
            raise ValueError('a crate needs at least one row and one layer')

    @property
    def capacity(self) -> int:
        return 2 * self.rows * self.layers


class Phase(StrEnum):
    IDLE = 'idle'  # no profile yet, or never started: holding
    STARTING = 'starting'  # jerk-limited move to the cycle start
    CYCLING = 'cycling'
    STOPPING = 'stopping'  # jerk-limited stop
    HOLDING = 'holding'  # stopped on request
    PAUSED = 'paused'  # crate full: holding at P until resumed


@dataclass(frozen=True)
class Setpoint:
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray


@dataclass
class _Segment:
    t0: float
    kind: str  # 'hold', 'move', 'cycle'
    hold: np.ndarray | None = None
    move: Move | None = None
    profile: CycleProfile | None = None
    offset: np.ndarray | None = None  # added to the profile's positions (whole turns, cycle index)
    then: str = ''  # what follows a move: 'cycle' or 'hold'


class CellSequencer:
    """Setpoints and cycle events of the packing cell over time."""

    def __init__(self, limits: ServoLimits, crate: CrateConfig, initial: np.ndarray | None = None,
                 move_limits: ServoLimits | None = None):
        """limits: the profiles' caps; move_limits: the start, stop and resume moves' (ruckig plans
        them without the load model; default: limits)."""
        self.limits = limits
        self.move_limits = move_limits
        self.crate = crate
        p = np.zeros(2) if initial is None else np.asarray(initial, dtype=float)
        self.revision = 0  # counts changes of the plan: setpoints computed ahead hold while it stays
        self._seg = _Segment(t0=0.0, kind='hold', hold=p)
        self.phase = Phase.IDLE
        self.profile: CycleProfile | None = None
        self._pending: CycleProfile | None = None
        self._last_t: float | None = None
        self.packages = 0
        self.in_crate = 0
        self.crate_full = False
        self.last_event = ''

    @property
    def _seg(self) -> _Segment:
        return self._segment

    @_seg.setter
    def _seg(self, seg: _Segment) -> None:
        self._segment = seg
        self.revision += 1

    @property
    def _move_limits(self) -> ServoLimits:
        return self.move_limits or self.limits

    @property
    def cycles(self) -> int:
        """Double cycles placed: two packages each, however often a restart went back to P."""
        return self.packages // 2

    # -- commands ---------------------------------------------------------------------------
    def offer_profile(self, profile: CycleProfile) -> None:
        """Take a new profile: at once when idle, otherwise at the next cycle boundary at P.

        Raises LimitError (naming the joint and limit) if it breaks the servo limits; the running
        profile then stays.
        """
        check_profile(profile, self.limits)
        if self.profile is None or self.phase in (Phase.IDLE, Phase.HOLDING):
            self.profile = profile
            self._pending = None
        else:
            self._pending = profile

    @property
    def pending(self) -> bool:
        return self._pending is not None

    @property
    def last_time(self) -> float | None:
        """Time of the last advance (the newest setpoint given out), None before the first."""
        return self._last_t

    def start(self, now: float, pos: np.ndarray | None = None, vel: np.ndarray | None = None) -> None:
        """Move (jerk-limited) from the present state, or from feedback pos/vel, to the cycle start."""
        if self.profile is None:
            raise LimitError('no crank profile yet')
        if self.phase in (Phase.CYCLING, Phase.STARTING):
            return
        sp = self.setpoint(now)
        p = sp.pos if pos is None else np.asarray(pos, dtype=float)
        v = sp.vel if vel is None else np.asarray(vel, dtype=float)
        # A full crate stays full (only resume empties it): the move ends paused at P.
        self._begin_move_to_cycle(now, p, v, sp.acc if pos is None else np.zeros(2))
        self.phase = Phase.STARTING

    def stop(self, now: float) -> None:
        """Bring both cranks to rest together, then hold."""
        if self.phase in (Phase.IDLE, Phase.HOLDING, Phase.PAUSED):
            self.phase = Phase.HOLDING if self.phase != Phase.IDLE else Phase.IDLE
            return
        sp = self.setpoint(now)
        mv = stop_from(sp.pos, sp.vel, sp.acc, self._move_limits)
        self._seg = _Segment(t0=now, kind='move', move=mv, then='hold')
        self.phase = Phase.STOPPING

    def hold_at(self, now: float, pos: np.ndarray) -> None:
        """Hold at pos from now on, without a move: the drives were stopped by something else
        (a fault on the bus), and pos is where they are. Paused stays paused: the crate is still
        full, and resume is still what goes on."""
        self._seg = _Segment(t0=now, kind='hold', hold=np.asarray(pos, dtype=float).copy())
        if self.phase not in (Phase.IDLE, Phase.PAUSED):
            self.phase = Phase.HOLDING

    def resume(self, now: float) -> bool:
        """After a full crate: a new crate is in place; continue cycling. False if not paused."""
        if self.phase != Phase.PAUSED:
            return False
        self.in_crate = 0
        self.crate_full = False
        sp = self.setpoint(now)
        self._begin_move_to_cycle(now, sp.pos, sp.vel, sp.acc)
        self.phase = Phase.STARTING
        return True

    # -- time -------------------------------------------------------------------------------
    def _begin_move_to_cycle(self, now: float, p: np.ndarray, v: np.ndarray, a: np.ndarray) -> None:
        prof = self.profile
        assert prof is not None
        start_p, start_v, start_a = (x[:, 0] for x in prof.sample(0.0))
        # Aim at the copy of the start that lies nearest, whole turns apart.
        turns = np.round((p - start_p) / (2 * np.pi))
        offset = 2 * np.pi * turns
        mv = move_to(p, v, a, start_p + offset, start_v, start_a, self._move_limits)
        self._seg = _Segment(t0=now, kind='move', move=mv, then='cycle', profile=prof, offset=offset)

    def setpoint(self, t: float) -> Setpoint:
        """Setpoint at time t >= the last advance, under the present plan (no state change)."""
        seg = self._seg
        if seg.kind == 'hold':
            assert seg.hold is not None
            return Setpoint(seg.hold.copy(), np.zeros(2), np.zeros(2))
        if seg.kind == 'move':
            assert seg.move is not None
            dt = t - seg.t0
            if dt <= seg.move.duration or seg.then == 'hold':
                p, v, a = seg.move.at(dt)
                if dt > seg.move.duration:
                    v, a = np.zeros(2), np.zeros(2)
                return Setpoint(p, v, a)
            assert seg.profile is not None and seg.offset is not None
            return self._cycle_setpoint(seg.profile, seg.offset, t - seg.t0 - seg.move.duration)
        assert seg.profile is not None and seg.offset is not None
        return self._cycle_setpoint(seg.profile, seg.offset, t - seg.t0)

    @property
    def vectorised(self) -> bool:
        """Whether setpoints() of the present plan is one numpy pass (cycling or holding), not a
        point at a time through ruckig (a move)."""
        return self._seg.kind != 'move'

    def setpoints(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Setpoints at several times (m,) under the present plan: positions, velocities,
        accelerations, each (m, 2). Vectorised where the plan is cycling."""
        seg = self._seg
        if seg.kind == 'cycle':
            assert seg.profile is not None and seg.offset is not None
            p, v, a = seg.profile.sample(ts - seg.t0)
            return (p + seg.offset[:, None]).T, v.T, a.T
        if seg.kind == 'hold':
            assert seg.hold is not None
            zeros = np.zeros((np.size(ts), 2))
            return np.broadcast_to(seg.hold, zeros.shape).copy(), zeros, zeros.copy()
        sps = [self.setpoint(float(t)) for t in ts]
        return (np.array([s.pos for s in sps]), np.array([s.vel for s in sps]), np.array([s.acc for s in sps]))

    @staticmethod
    def _cycle_setpoint(profile: CycleProfile, offset: np.ndarray, tau: float) -> Setpoint:
        p, v, a = profile.sample(tau)
        return Setpoint(p[:, 0] + offset, v[:, 0], a[:, 0])

    def advance(self, now: float) -> list[str]:
        """Move the plan to time now; returns the cycle events passed since the last call."""
        events: list[str] = []
        last = self._last_t if self._last_t is not None else now
        while True:
            seg = self._seg
            if seg.kind == 'move':
                assert seg.move is not None
                end = seg.t0 + seg.move.duration
                if now < end:
                    break
                if seg.then == 'hold':
                    p, _, _ = seg.move.at(seg.move.duration)
                    self._seg = _Segment(t0=end, kind='hold', hold=p)
                    self.phase = Phase.PAUSED if self.phase == Phase.PAUSED else Phase.HOLDING
                    break
                assert seg.profile is not None and seg.offset is not None
                if self.crate_full:  # a start or restart with the crate still full: wait at P
                    self._pause_at_p(end, self._cycle_setpoint(seg.profile, seg.offset, 0.0))
                else:
                    self._seg = _Segment(t0=end, kind='cycle', profile=seg.profile, offset=seg.offset)
                    self.phase = Phase.CYCLING
                    events += self._advance_cycle(end, now, include_last=True)
            elif seg.kind == 'cycle':
                events += self._advance_cycle(last, now, include_last=False)
            else:
                break
            if self._seg.kind != 'move':
                break
            last = self._seg.t0  # a profile swap began a transition move at the boundary
        self._last_t = now
        return events

    def _advance_cycle(self, last: float, now: float, include_last: bool) -> list[str]:
        """Events in (last, now] of the running cycle (the one at last too, if include_last),
        and what happens at each cycle boundary at P: count, pause if the crate is full, swap in
        a pending profile."""
        events: list[str] = []
        seg = self._seg
        assert seg.profile is not None and seg.offset is not None
        while True:
            T = seg.profile.cycle_s
            end = seg.t0 + T
            for ev in seg.profile.events:
                te = seg.t0 + ev.t
                if (last < te or (include_last and te == last)) and te <= now and te < end:
                    if ev.name == 'pick:P' and self.last_event == 'pick:P':
                        # A restart after a stop in mid-carry comes back through P with the
                        # package still in the cup: no second pick, the next place places it.
                        continue
                    events.append(ev.name)
                    self._count(ev.name)
            if now < end:
                return events
            seg.offset = seg.offset + seg.profile.winding
            seg.t0 = end
            start = self._cycle_setpoint(seg.profile, seg.offset, 0.0)
            if self.crate_full:
                self._pause_at_p(end, start)
                return events
            if self._pending is not None:
                self.profile, self._pending = self._pending, None
                self._begin_move_to_cycle(end, start.pos, start.vel, start.acc)
                self.phase = Phase.STARTING
                return events
            last, include_last = end, True

    def _pause_at_p(self, t: float, start: Setpoint) -> None:
        """The crate is full: come to rest at the cycle start P from `start`, its setpoint at t,
        and wait there for resume."""
        if np.abs(start.vel).max() > 1e-9:  # P is no stop point: brake first
            self._seg = _Segment(t0=t, kind='move', then='hold', move=stop_from(start.pos, start.vel, start.acc,
                                                                               self._move_limits))
        else:
            self._seg = _Segment(t0=t, kind='hold', hold=start.pos)
        self.phase = Phase.PAUSED

    def _count(self, name: str) -> None:
        self.last_event = name
        if name.startswith('place'):
            self.packages += 1
            self.in_crate += 1
            if self.in_crate >= self.crate.capacity:
                self.crate_full = True

    def state(self) -> dict[str, object]:
        return dict(state=self.phase.value, cycles=self.cycles, packages_placed=self.packages,
                    crate_fill=self.in_crate, crate_capacity=self.crate.capacity, crate_full=self.crate_full,
                    last_event=self.last_event, profile_pending=self.pending)
