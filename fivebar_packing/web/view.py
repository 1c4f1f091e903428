"""What the operator page shows, as plain JSON-able frames, downsampled on the server.

The setpoint stream (500 Hz) and the feedback (125 Hz) come in faster than a page can use; the
plot keeps one sample per `plot_dt` (50 Hz by default): each feedback sample kept is paired with
the setpoint at its own time (interpolated from the stream's points[0]), so the following error
is setpoint minus feedback at one instant. Frames (10-20 Hz) carry the samples added since the
previous frame; a page that joins gets the whole window first (`history`).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np

from ..cell.scene import Scene, crate_outline, doc_path, linkage_pose, make_scene
from ..linkage.kinematics import mechanism_from_dict

PLOT_DT_S = 0.02  # 50 samples/s in the plots: a few per frame, smooth at the cranks' speeds
WINDOW_S = 20.0  # plot history a page gets when it joins
SETPOINT_DT_S = 0.009  # stream messages decoded at most this often (the rest skipped unread): all of the 100 Hz copy
MAX_WAIT_S = 0.25  # a feedback sample waits this long for the setpoint at its time, then goes without


@dataclass(frozen=True)
class Sample:
    """One plot sample: time (s, ROS time), setpoint and feedback of both cranks (rad)."""

    t: float
    sp: tuple[float | None, float | None]
    fb: tuple[float, float]

    def row(self) -> list[float | None]:
        err = [None if s is None else s - f for s, f in zip(self.sp, self.fb, strict=True)]
        return [round(self.t, 4), *_r(self.sp), *_r(self.fb), *_r(err)]


def _r(values: Any) -> list[float | None]:
    return [None if v is None or not math.isfinite(v) else round(float(v), 6) for v in values]


# The columns of Sample.row, in the frames' `samples` (a list of rows) and the page's plots.
SAMPLE_COLUMNS = ('t', 'sp_ab', 'sp_fe', 'fb_ab', 'fb_fe', 'err_ab', 'err_fe')


class PlotJoiner:
    """Setpoints and feedback in, plot samples (one per plot_dt) out. Not thread-safe: CellView
    holds the lock."""

    def __init__(self, plot_dt: float = PLOT_DT_S, window_s: float = WINDOW_S):
        self.plot_dt = plot_dt
        self._sp: deque[tuple[float, float, float]] = deque(maxlen=400)  # (t, ab, fe), time order
        self._waiting: deque[tuple[float, float, float]] = deque(maxlen=200)  # feedback to pair
        self._last_fb = -math.inf
        self.samples: deque[tuple[int, Sample]] = deque(maxlen=int(window_s / plot_dt))
        self.seq = 0  # number of the last sample made

    def wants_setpoint(self, t: float) -> bool:
        """Whether a stream message stamped t is worth decoding (one per SETPOINT_DT_S)."""
        return not self._sp or t - self._sp[-1][0] >= SETPOINT_DT_S or t < self._sp[-1][0]

    def setpoint(self, t: float, ab: float, fe: float) -> None:
        if self._sp and t < self._sp[-1][0]:
            self._sp.clear()  # the clock went back (a restarted publisher, sim time): start again
        self._sp.append((t, ab, fe))

    def feedback(self, t: float, ab: float, fe: float) -> None:
        if t - self._last_fb >= self.plot_dt or t < self._last_fb:
            self._last_fb = t
            self._waiting.append((t, ab, fe))

    def flush(self, now: float) -> None:
        """Pair the waiting feedback with the setpoints now known (`now`: the newest ROS time)."""
        if not self._waiting:
            return
        sp_arr = np.array(self._sp, dtype=float).reshape(-1, 3)  # once a flush: (t, ab, fe) rows
        sp_t = sp_arr[:, 0]
        while self._waiting:
            t, ab, fe = self._waiting[0]
            sp: tuple[float | None, float | None]
            if sp_t.size and sp_t[0] <= t <= sp_t[-1]:
                sp = (float(np.interp(t, sp_t, sp_arr[:, 1])), float(np.interp(t, sp_t, sp_arr[:, 2])))
            elif (sp_t.size and t < sp_t[0]) or now - t > MAX_WAIT_S:
                sp = (None, None)  # before the setpoints kept, or none came in time: no stream
            else:
                break  # its setpoint is still on the way
            self._waiting.popleft()
            self.seq += 1
            self.samples.append((self.seq, Sample(t, sp, (ab, fe))))

    def since(self, seq: int) -> list[list[float | None]]:
        """The rows of the samples after number seq, oldest first (read from the newest end: a
        frame wants the few made since the last, not the whole window)."""
        new = []
        for n, s in reversed(self.samples):
            if n <= seq:
                break
            new.append(s)
        return [s.row() for s in reversed(new)]


def scene_doc(scene: Scene) -> dict[str, Any]:
    """The parts of the drawing that change only with a new mechanism or profile (mm)."""
    path = scene.path
    return dict(path=_xy(path.xy), points={k: _xy(path.xy[i]) for k, i in (('P', 0), ('M', path.place_m),
                                                                               ('N', path.place_n))},
                crate=_xy(crate_outline()), coupler=_xy(scene.coupler_path), A=_xy(scene.mech.A),
                F=_xy(scene.mech.F))


def _xy(a: Any) -> Any:
    """Coordinates (mm) rounded to 0.01 as nested lists; NaN (a pose that does not assemble) as None."""
    arr = np.round(np.asarray(a, dtype=float), 2).astype(object)
    arr[~np.isfinite(arr.astype(float))] = None
    return arr.tolist()


class CellView:
    """The page's model of the cell: fed from the ROS side (any thread), read by the server."""

    def __init__(self, plot_dt: float = PLOT_DT_S, window_s: float = WINDOW_S):
        self._lock = threading.Lock()
        self.plot = PlotJoiner(plot_dt, window_s)
        self._mech_doc: dict[str, Any] | None = None
        self._profile_pos: np.ndarray | None = None
        self._scene: Scene | None = None
        self.scene: dict[str, Any] | None = None
        self.scene_version = 0
        self.scene_error = ''
        self._angles: tuple[float, float] | None = None
        self._ros_now = 0.0

    # -- in (the ROS side) ----------------------------------------------------------------
    def wants_setpoint(self, t: float) -> bool:
        with self._lock:
            return self.plot.wants_setpoint(t)

    def take_setpoint(self, t: float, ab: float, fe: float) -> None:
        with self._lock:
            self.plot.setpoint(t, ab, fe)
            self._ros_now = max(self._ros_now, t)

    def take_feedback(self, t: float, ab: float, fe: float) -> None:
        with self._lock:
            self._angles = (ab, fe)
            self.plot.feedback(t, ab, fe)
            self._ros_now = max(self._ros_now, t)

    def take_mechanism(self, doc: dict[str, Any]) -> None:
        """The mechanism message's document; a malformed one is kept out, with the reason shown."""
        with self._lock:
            self._mech_doc = doc
            self._rebuild()

    def take_profile(self, pos: np.ndarray) -> None:
        """The crank profile's positions (2, n) rad: the coupler curve is drawn from them."""
        with self._lock:
            self._profile_pos = np.asarray(pos, dtype=float)
            self._rebuild()

    def _rebuild(self) -> None:
        if self._mech_doc is None:
            return
        try:
            scene = make_scene(mechanism_from_dict(self._mech_doc['mechanism']),
                               doc_path(self._mech_doc['desired_path']), 2, self._profile_pos)
        except (KeyError, TypeError, ValueError) as exc:
            self.scene_error = f'mechanism message unusable: {exc!r}'
            return
        self._scene, self.scene_error = scene, ''
        self.scene = scene_doc(scene)
        self.scene_version += 1

    # -- out (the server) -----------------------------------------------------------------
    def frame(self, status: dict[str, Any], since: int, wall_now: float | None = None) -> dict[str, Any]:
        """One update: the cell's status (CellMonitor.snapshot), the linkage at the fed-back angles
        and the plot samples after `since` (a sample number)."""
        wall = time.time() if wall_now is None else wall_now
        with self._lock:
            self.plot.flush(max(self._ros_now, wall))
            rows = self.plot.since(since)
            seq = self.plot.seq
            linkage = None
            if self._scene is not None and self._angles is not None:
                pose = linkage_pose(self._scene.mech, *self._angles)
                linkage = {k: _xy(getattr(pose, k)) for k in 'ABCDEF'}
                linkage['assembles'] = pose.assembles
            scene_version, scene_error = self.scene_version, self.scene_error
        fault = None
        if status.get('last_fault', 'none') != 'none':
            at = status.get('last_fault_time')
            fault = dict(reason=status['last_fault'],
                         time=None if at is None else datetime.fromtimestamp(at, UTC).isoformat(timespec='seconds'))
        return dict(
            t=round(wall, 3), seq=seq, samples=rows, linkage=linkage, scene_version=scene_version,
            scene_error=scene_error, state=status.get('state', '?'), bridge=status.get('bridge', '?'),
            cycles=status.get('cycles', 0), packages=status.get('packages_placed', 0),
            crate_fill=status.get('crate_fill'), crate_capacity=status.get('crate_capacity'),
            last_event=status.get('last_event', ''), fault=fault,
            motor_rate_hz=round(float(status.get('motor_rate_hz', 0.0)), 1),
            stream_rate_hz=round(float(status.get('stream_rate_hz', 0.0)), 1),
            silent=list(status.get('silent', [])),
        )
