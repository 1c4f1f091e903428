"""What the synthesis node computes, ROS-free: a mechanism and its cell profile, saved and loaded.

A cell profile differs from the paper-comparison profile: the cranks stop at P, M and N for the
suction cup's dwells, and the cycle time may be 'auto' (the shortest within the servo limits).
The state file (state_dir/state.json) holds the last good result; it is written atomically.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import logging
import math
import os
import tempfile
import traceback
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..config import shipped_config
from ..linkage.dynamics import SingularPoseError
from ..linkage.kinematics import MECH_KEYS, Mechanism, mechanism_from_dict
from ..linkage.layout import GeometryError
from ..linkage.path import DesiredPath, PointsError, default_points_file, load_points, path_from_geometry
from ..motion import splines
from ..motion.fit import cycle_profile, one_blas_thread
from ..motion.servo import DriveModel, drive_model
from ..motion.trajectory import CycleEvent, CycleProfile, LimitError, ServoLimits, check_profile
from ..synthesis.pipeline import profile_for_mechanism, synthesize
from ..synthesis.problems import SynthesisError, SynthesisSettings
from ..synthesis.requirements import Requirements
from .scene import path_doc

STATE_VERSION = 1
# What the synthesis node publishes from a state (a file without one of these would crash its start).
STATE_KEYS = ('source', 'mechanism', 'cycle_s', 'packages_per_minute', 'metrics', 'profile')
_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CellRequest:
    """Everything a (re)synthesis needs; plain values so it can cross into a worker process."""

    points_file: str = ''
    geometry_file: str = ''  # when set, the path is generated from this cell geometry instead
    population: int = 100
    generations: int = 100
    seed: int = 1
    cycle_s: float | None = 12.0  # None: auto (shortest within the servo limits)
    dwell_p_s: float = 0.3
    dwell_m_s: float = 0.2
    dwell_n_s: float = 0.2
    max_velocity: float = 6.0
    max_acceleration: float = 40.0
    max_jerk: float = 5000.0
    servo_file: str = ''  # the drives and the load (config/servo.yaml when empty): torque limits on auto
    selection: str = 'gra-c'  # synthesis/selection.SELECTIONS: 'fastest' takes the shortest time-optimal cycle

    @property
    def limits(self) -> ServoLimits:
        return ServoLimits(self.max_velocity, self.max_acceleration, self.max_jerk)

    def drive(self, mech: Mechanism) -> DriveModel:
        return drive_model(mech, self.servo_file or None)

    def profile_settings(self) -> splines.ProfileSettings:
        return splines.ProfileSettings(cycle_s=self.cycle_s or splines.REF_CYCLE_S, stop_points=True,
                                    dwell_p_s=self.dwell_p_s, dwell_m_s=self.dwell_m_s, dwell_n_s=self.dwell_n_s)

    def path(self) -> DesiredPath:
        if self.geometry_file:
            return path_from_geometry(self.geometry_file)
        return load_points(self.points_file or default_points_file())


def _cell_profile(path: DesiredPath, mech: Mechanism, branch_ab: int, branch_fe: int,
                  req: CellRequest) -> tuple[CycleProfile, dict[str, Any]]:
    cp, metrics = profile_for_mechanism(path, mech, branch_ab, branch_fe, req.profile_settings())
    profile = _timed(cycle_profile(path, cp), req, mech, metrics)
    return profile, metrics


def _timed(profile: CycleProfile, req: CellRequest, mech: Mechanism, metrics: dict[str, Any]) -> CycleProfile:
    """The cell profile retimed (auto: as fast as the caps and the drives' peak and RMS torque allow) and
    checked; metrics['drive'] gets its peak and RMS torques against the servo model."""
    drive = req.drive(mech)
    thermal: dict[str, Any] = {}
    if req.cycle_s is None:
        from ..motion.timescale import time_optimal_thermal  # toppra (and matplotlib): only for auto

        with one_blas_thread():  # toppra's small solves, a few times over where the heat binds
            profile, thermal = time_optimal_thermal(profile, req.limits, drive)
    check_profile(profile, req.limits)
    metrics['drive'] = dict(servo=drive.servo.name, **drive.torque_check(profile.t, profile.pos, profile.vel,
                                                                          profile.acc))
    if thermal:  # the RMS torque binds: what was scaled down, and how far
        metrics['drive']['thermal'] = thermal
    return profile


# What of synthesis_node's parameters in config/packing_cell.yaml shapes the cell's cycle.
_CELL_CYCLE_KEYS = ('dwell_p_s', 'dwell_m_s', 'dwell_n_s', 'max_velocity', 'max_acceleration', 'max_jerk')


def shipped_cell_request(cell_file: Path | None = None) -> CellRequest:
    """cycle_s: auto under the caps and dwells of the shipped cell (synthesis_node's parameters in
    config/packing_cell.yaml, or cell_file), the nodes' defaults for whatever it leaves out."""
    f = cell_file or shipped_config('packing_cell.yaml')
    doc = yaml.safe_load(f.read_text()) or {}
    params = (doc.get('/**/synthesis_node') or {}).get('ros__parameters') or {}
    try:
        given: dict[str, Any] = {k: float(params[k]) for k in _CELL_CYCLE_KEYS if k in params}
        req = CellRequest(cycle_s=None, **given)
        req.profile_settings(), req.limits  # both check their values
    except (TypeError, ValueError) as exc:
        raise ValueError(f'{f}: synthesis_node parameters: {exc}') from None
    return req


@dataclass(frozen=True)
class CycleTimer:
    """A mechanism's fastest cell cycle (cycle_s: auto under req's caps, dwells and servo; the
    cell's defaults by default): the profile, or called, its double cycle in s (what
    throughput_doc reports as cycle_s). LimitError or SingularPoseError where no timing within
    the limits exists. Plain values, so the synthesis can time its candidates ('fastest') in its
    pool of processes."""

    path: DesiredPath
    req: CellRequest = CellRequest(cycle_s=None)

    def __post_init__(self) -> None:
        if self.req.cycle_s is not None:
            raise ValueError('the cycle is timed here: give a CellRequest with cycle_s=None')
        # toppra now, in the process that makes the timer: a synthesis's pool forked after it
        # inherits the import instead of paying it (0.5 s) in every worker
        importlib.import_module('fivebar_packing.motion.timescale')

    def profile(self, mech: Mechanism, branch_ab: int, branch_fe: int) -> CycleProfile:
        return _cell_profile(self.path, mech, branch_ab, branch_fe, self.req)[0]

    def __call__(self, mech: Mechanism, branch_ab: int, branch_fe: int) -> float:
        return self.profile(mech, branch_ab, branch_fe).cycle_s


def throughput_doc(path: DesiredPath, mech: Mechanism, branch_ab: int, branch_fe: int,
                   req: CellRequest | None = None) -> dict[str, Any]:
    """A mechanism's fastest cell cycle (CycleTimer): motion.timescale.throughput_report, or
    {'error': why} when no timing within the limits exists."""
    from ..motion.timescale import throughput_report

    timer = CycleTimer(path, req or CellRequest(cycle_s=None))
    try:
        profile = timer.profile(mech, branch_ab, branch_fe)
    except (LimitError, SingularPoseError) as exc:
        return dict(error=str(exc))
    return throughput_report(profile, timer.req.limits, timer.req.drive(mech))


def state_doc(mech: Mechanism, branch_ab: int, branch_fe: int, profile: CycleProfile, metrics: dict[str, Any],
              source: str, path: DesiredPath) -> dict[str, Any]:
    return dict(
        version=STATE_VERSION, source=source, desired_path=path_doc(path),
        mechanism=dict(asdict(mech), branch_ab=branch_ab, branch_fe=branch_fe, total_length=mech.total_length),
        cycle_s=profile.cycle_s, packages_per_minute=120.0 / profile.cycle_s,  # M and N: two a double cycle
        metrics={k: v for k, v in metrics.items() if k != 'point_error_mm'},
        profile=dict(t=profile.t.tolist(), pos=profile.pos.tolist(), vel=profile.vel.tolist(),
                     acc=profile.acc.tolist(), events=[asdict(e) for e in profile.events]),
    )


def doc_profile(doc: dict[str, Any]) -> CycleProfile:
    p = doc['profile']
    return CycleProfile(t=np.array(p['t']), pos=np.array(p['pos']), vel=np.array(p['vel']), acc=np.array(p['acc']),
                        events=tuple(CycleEvent(**e) for e in p['events']))


def doc_mechanism(doc: dict[str, Any]) -> Mechanism:
    return mechanism_from_dict(doc['mechanism'])


def run_request(req: CellRequest, progress: Any = None) -> dict[str, Any]:
    """Full synthesis with the requirements checked on the cell profile itself (stops, dwells,
    servo limits); SynthesisError names the unmet requirements when no candidate meets them."""
    path = req.path()
    synth = SynthesisSettings(pop_size=req.population, n_gen=req.generations, seed=req.seed)
    # With cycle_s auto the profile is retimed within the limits below, and checked there.
    reqs = Requirements(max_reversals=synth.max_reversals, vel_std=None, acc_std=None,
                        limits=req.limits if req.cycle_s is not None else None)
    # 'fastest' times each candidate as cycle_s: auto would (the mechanism's best, whatever cycle_s says).
    timer = CycleTimer(path, replace(req, cycle_s=None)) if req.selection == 'fastest' else None
    res = synthesize(path, synth, req.profile_settings(), progress=progress, requirements=reqs,
                     selection=req.selection, cycle_time=timer)
    if not res.metrics['requirements_met']:
        raise SynthesisError('requirements not met: ' + '; '.join(res.metrics['requirement_failures']))
    if progress is not None:
        progress('cell profile', 0, 1)
    metrics = {k: v for k, v in res.metrics.items() if k not in ('selection', 'requirement_checks')}
    profile = _timed(cycle_profile(path, res.profile), req, res.mechanism, metrics)
    metrics['selection_metrics'] = dict({k: res.metrics[k] for k in ('rmse_mm', 'requirements_met', 'total_length_mm')},
                                        criterion=res.metrics['selection']['criterion'])
    return state_doc(res.mechanism, res.branch_ab, res.branch_fe, profile, metrics, 'synthesis', path)


def paper_state(req: CellRequest, mechanism_file: Path) -> dict[str, Any]:
    """The shipped mechanism (Table 11) with its cell profile, computed now."""
    doc = yaml.safe_load(mechanism_file.read_text())['mechanism']
    mech = mechanism_from_dict(doc)
    path = req.path()
    profile, metrics = _cell_profile(path, mech, int(doc['branch_ab']), int(doc['branch_fe']), req)
    return state_doc(mech, int(doc['branch_ab']), int(doc['branch_fe']), profile, metrics, 'paper Table 11', path)


# The start-up profile of the shipped mechanism, kept beside state.json: computing it takes a core
# for about 3 s, and several cells starting at once on one machine each computed it (issue 20).
STARTUP_FILE = 'startup.json'
# What the start-up profile is computed by: a change in any of these files computes it anew.
_STARTUP_CODE = ('cell', 'linkage', 'motion', 'synthesis')


def startup_key(req: CellRequest, mechanism_file: Path) -> str:
    """What the start-up profile depends on, hashed: the request, the mechanism, path and servo
    files, and the package's code that computes it (its version alone is not bumped by every
    change while it is developed). OSError for a file that cannot be read."""
    # The selection criterion picks among synthesised mechanisms: the shipped one's profile is the same.
    fields = {k: v for k, v in asdict(req).items() if k != 'selection'}
    h = hashlib.sha256(f'{STATE_VERSION}\n{json.dumps(fields, sort_keys=True)}'.encode())
    path_file = Path(req.geometry_file or req.points_file or default_points_file())
    servo_file = Path(req.servo_file) if req.servo_file else shipped_config('servo.yaml')
    package = Path(__file__).resolve().parents[1]
    code = sorted(f for d in _STARTUP_CODE for f in (package / d).glob('*.py'))
    for f in (mechanism_file, path_file, servo_file, *code):
        h.update(f.read_bytes())
    return h.hexdigest()


def startup_state(req: CellRequest, mechanism_file: Path, state_dir: Path) -> tuple[dict[str, Any], bool]:
    """paper_state(req, mechanism_file), from state_dir/startup.json when that was computed for
    the same key, else computed and saved there (atomically; a folder that cannot be written is
    logged and only costs the next start the same work). Returns (the state, whether it came from
    the file)."""
    try:
        key = startup_key(req, mechanism_file)
    except OSError:
        return paper_state(req, mechanism_file), False  # paper_state names the unreadable file
    try:
        doc = json.loads((state_dir / STARTUP_FILE).read_text())
        if isinstance(doc, dict) and doc.get('startup_key') == key:
            doc_profile(doc)
            return doc, True
    except FileNotFoundError:
        pass
    except (OSError, ValueError, KeyError, TypeError) as exc:
        _log.warning('%s unusable, computing the start-up profile again (%s: %s)', state_dir / STARTUP_FILE,
                     type(exc).__name__, exc)
    doc = dict(paper_state(req, mechanism_file), startup_key=key)
    try:
        _write_atomic(state_dir, STARTUP_FILE, doc)
    except (OSError, TypeError, ValueError) as exc:
        _log.warning('cannot keep the start-up profile in %s (%s)', state_dir, exc)
    return doc, False


def save_state(state_dir: Path, doc: dict[str, Any]) -> Path:
    """Write state.json atomically: a temporary file in the same folder, fsync, then rename."""
    return _write_atomic(state_dir, 'state.json', doc)


def _write_atomic(state_dir: Path, name: str, doc: dict[str, Any]) -> Path:
    state_dir.mkdir(parents=True, exist_ok=True)
    target = state_dir / name
    fd, tmp = tempfile.mkstemp(prefix=f'.{Path(name).stem}.', suffix='.tmp', dir=state_dir)
    try:
        with os.fdopen(fd, 'w') as fh:
            json.dump(doc, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target


def load_state(state_dir: Path) -> dict[str, Any] | None:
    """The last good state, or None when there is none or it cannot be used.

    Only state.json is read, never a temporary of an interrupted write. Why an existing file
    cannot be used is logged as a warning (Python logging: stderr unless configured).
    """
    f = state_dir / 'state.json'
    try:
        doc = json.loads(f.read_text())
        if not isinstance(doc, dict):
            raise TypeError(f'not a JSON object but {type(doc).__name__}')
        if doc.get('version') != STATE_VERSION:
            raise ValueError(f"version {doc.get('version')!r}, expected {STATE_VERSION}")
        missing = [k for k in STATE_KEYS if k not in doc]
        if missing:
            raise KeyError(f'missing {", ".join(missing)}')
        doc_profile(doc)
        mech = doc_mechanism(doc)
        if not all(math.isfinite(getattr(mech, k)) for k in MECH_KEYS):
            raise ValueError('mechanism holds NaN or inf')
        return doc
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError) as exc:
        _log.warning('%s unusable, ignored (%s: %s)', f, type(exc).__name__, exc)
        return None


# Share of a resynthesis that each progress stage ends at (and the one before it starts from):
# roughly their share of the time of a default run. A stage may come again (a second pivot's
# stage 2); the fraction never goes back.
PROGRESS_STAGES = (('stage1', 0.30), ('screen', 0.35), ('stage2', 0.65), ('profile', 0.95), ('cell profile', 1.0))


class ProgressFraction:
    """The done fraction of a resynthesis, 0..1, from its progress reports (stage, k, n)."""

    def __init__(self) -> None:
        self.value = 0.0

    def update(self, stage: str, k: int, n: int) -> float:
        lo = 0.0
        for name, hi in PROGRESS_STAGES:
            if name == stage:
                frac = min(max(k / n, 0.0), 1.0) if n > 0 else 1.0
                self.value = max(self.value, lo + (hi - lo) * frac)
                break
            lo = hi
        return self.value


class Cancelled(BaseException):
    """The worker was asked to stop (SIGTERM): not an error of the synthesis, so not an Exception."""


def _cancel_on_sigterm() -> None:
    """SIGTERM raises Cancelled in the worker's main thread, so the synthesis unwinds and ends its
    own pool of processes (pipeline._Jobs.close) instead of leaving it behind."""
    import signal

    def handler(signum: int, frame: Any) -> None:
        raise Cancelled()
    signal.signal(signal.SIGTERM, handler)


def worker_main(req: CellRequest, queue: Any, run: Any = None) -> None:
    """Entry point of the synthesis worker process: progress and the result go through queue.

    SIGTERM cancels: the worker ends its own worker processes and reports ('cancelled', text).
    run: what computes the state (run_request; a test's stand-in).
    """
    _cancel_on_sigterm()
    run = run_request if run is None else run

    def progress(stage: str, k: int, n: int) -> None:
        queue.put(('progress', stage, k, n))

    try:
        queue.put(('done', run(req, progress)))
    except Cancelled:
        queue.put(('cancelled', 'cancelled on request'))
    except (PointsError, GeometryError, SynthesisError, ValueError) as exc:
        queue.put(('error', f'{type(exc).__name__}: {exc}'))
    except Exception as exc:  # reported to the caller, never lost
        queue.put(('error', f'internal error {type(exc).__name__}: {exc}; {traceback.format_exc(limit=3)}'))
