"""synthesis_node: holds the mechanism and its crank profile, and resynthesises on request.

Topics (relative names; /fivebar by default):
  mechanism            std_msgs/String, JSON of the mechanism, metrics, cycle time, packages per
                       minute and the desired path it was made for (desired_path: points_mm,
                       key, boundary, place_m, place_n). Transient local, depth 1: late
                       subscribers get the current one.
  crank_profile        trajectory_msgs/JointTrajectory, the whole double cycle (see ros/convert).
                       Transient local, depth 1.
  synthesis/progress   std_msgs/String, "stage k/N fraction=F" while a resynthesis runs (F: the
                       done fraction 0..1 of the whole resynthesis). Reliable, depth 10.
Services:
  synthesis/resynthesize  std_srvs/Trigger: the full pipeline in a worker process.
  synthesis/cancel        std_srvs/Trigger: stop the resynthesis in progress (the previous
                          mechanism stays); refused when none runs.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from ..cell import state as cell
from ..cell.scene import path_doc
from ..config import shipped_config
from ..linkage.layout import GeometryError
from ..linkage.path import PointsError, load_points, path_from_geometry
from ..motion.trajectory import JOINTS, LimitError
from ..ros import params as prm
from ..ros.messages import json_msg, profile_to_msg
from ..ros.spin import run_node
from ..synthesis.selection import SELECTIONS

# Latched results: a late subscriber (the trajectory node after a restart, a monitor) must get
# the current mechanism and profile at once, and only the newest one matters.
LATCHED = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
WORKER_TIMEOUT_S = 600.0
WORKER_POLL_S = 0.1  # the worker's queue is read this often while a resynthesis runs


@dataclass(frozen=True)
class SynthesisParams:
    """The node's parameters, read once after each accepted change."""

    points_file: str
    geometry_file: str
    population: int
    generations: int
    seed: int
    cycle_s: float | None
    dwell_p_s: float
    dwell_m_s: float
    dwell_n_s: float
    max_velocity: float
    max_acceleration: float
    max_jerk: float
    selection: str
    state_dir: str
    joint_names: tuple[str, ...]

    def request(self) -> cell.CellRequest:
        return cell.CellRequest(
            points_file=self.points_file, geometry_file=self.geometry_file, population=self.population,
            generations=self.generations, seed=self.seed,
            cycle_s=self.cycle_s, dwell_p_s=self.dwell_p_s, dwell_m_s=self.dwell_m_s, dwell_n_s=self.dwell_n_s,
            max_velocity=self.max_velocity, max_acceleration=self.max_acceleration, max_jerk=self.max_jerk,
            selection=self.selection)


# Nice 3: the worker weighs half a nice-0 thread, so the nodes' Python threads (whose GIL a
# motor-rate SCHED_FIFO thread may wait for) keep their share; the motor loop is SCHED_FIFO and
# outside nice's reach anyway. bench/resynthesis_bench.py (docs/benchmarks.md): beside two busy
# loops a resynthesis took 9 times its quiet time at nice 10, 3.2-3.8 at 3-5, 1.8 at 0; at nice
# 0, 3 and 5, test_concurrency (resyntheses back to back beside the running cell) passed beside
# two busy loops (at nice 0 it once starved the stream, when trajectory_node's main thread still
# woke 150 times a second). FIVEBAR_SYNTH_WORKER_NICE sets another.
WORKER_NICE = 3


def worker_nice() -> int:
    """WORKER_NICE, or FIVEBAR_SYNTH_WORKER_NICE (0..19) where set (bench/resynthesis_bench.py)."""
    env = os.environ.get('FIVEBAR_SYNTH_WORKER_NICE', '').strip()
    if not env:
        return WORKER_NICE
    if not env.isdigit() or int(env) > 19:
        raise ValueError(f'FIVEBAR_SYNTH_WORKER_NICE must be an integer in 0..19, got {env!r}')
    return int(env)


def _niced(start: Callable[[], None]) -> None:
    """Run start() (which starts a process) from a thread of its own at WORKER_NICE.

    A resynthesis takes a whole core for seconds, and on the cell's controller it must not take
    CPU from the motor-rate paths. On Linux the nice value belongs to the thread and a child
    process inherits its starter's, so what start() starts runs niced from its first
    instruction while no thread of this node is slowed.
    """
    failed: list[BaseException] = []
    nice = worker_nice()

    def niced() -> None:
        try:
            os.nice(nice)
        except OSError:  # not allowed here: the worker runs at this node's priority
            pass
        try:
            start()
        except BaseException as exc:  # handed to the caller below
            failed.append(exc)
    starter = threading.Thread(target=niced, name='synthesis-worker-start')
    starter.start()
    starter.join()
    if failed:
        raise failed[0]


# What a worker needs imported (numpy, scipy, pymoo, toppra and, through toppra, matplotlib: one
# or two seconds of CPU on the cell's controller).
WORKER_PRELOAD = ('fivebar_packing.cell.state',)


def worker_context() -> Any:
    """How workers start: forked from a fork server that imported WORKER_PRELOAD once, at the
    node's start, so a resynthesis begins at once. The server is a process of its own (a fork of
    this node would inherit its DDS threads), started niced, so that it and every worker it
    forks run at WORKER_NICE. spawn where there is no fork server (each worker imports)."""
    if 'forkserver' not in mp.get_all_start_methods():
        return mp.get_context('spawn')
    ctx = mp.get_context('forkserver')
    ctx.set_forkserver_preload(list(WORKER_PRELOAD))
    from multiprocessing import forkserver
    _niced(forkserver.ensure_running)
    return ctx


def _worker_entry(target: Callable[[cell.CellRequest, Any], None], env: dict[str, str], nice: int,
                  req: cell.CellRequest, out: Any) -> None:
    """A worker's first steps: this node's environment as it was when the resynthesis was asked
    for (a fork server's children inherit the server's, from the node's start) and the nice
    value it asked for (the server's, unless that was changed since); then target."""
    os.environ.clear()
    os.environ.update(env)
    try:
        if nice != os.nice(0):
            os.nice(nice - os.nice(0))
    except OSError:  # lowering it needs privileges: it stays where the server put it
        pass
    target(req, out)


def _end_worker(proc: mp.process.BaseProcess) -> None:
    """Wait for a worker that was told to end (or has ended); kill it if SIGTERM is not enough."""
    proc.join(timeout=5.0)
    if proc.is_alive():
        proc.kill()
        proc.join(timeout=5.0)


class SynthesisNode(Node):
    # What the worker process runs (a test may put a fake worker here: a module-level function
    # taking (request, queue), like cell.worker_main).
    worker_target: Callable[[cell.CellRequest, Any], None] = staticmethod(cell.worker_main)

    def __init__(self, **kwargs: Any):
        super().__init__('synthesis_node', namespace='fivebar', **kwargs)
        prm.str_param(self, 'points_file', '', "desired path (.yaml or .csv); '' = the shipped Table 2")
        prm.str_param(self, 'geometry_file', '', "cell geometry (.yaml, like config/cell_geometry.yaml): "
                      "resynthesize makes the path from it, then the mechanism; '' = use points_file")
        prm.int_param(self, 'population', 100, 4, 5000, 'NSGA-II population')
        prm.int_param(self, 'generations', 100, 1, 100000, 'NSGA-II generations per stage')
        prm.int_param(self, 'seed', 1, 0, 2**31 - 1, 'optimiser seed (runs repeat exactly)')
        prm.cycle_param(self, 12.0)
        prm.float_param(self, 'dwell_p_s', 0.3, 0.0, 10.0, 'crank stop at P for the grasp, s')
        prm.float_param(self, 'dwell_m_s', 0.2, 0.0, 10.0, 'crank stop at M for the release, s')
        prm.float_param(self, 'dwell_n_s', 0.2, 0.0, 10.0, 'crank stop at N for the release, s')
        prm.float_param(self, 'max_velocity', 6.0, 0.01, 200.0, 'servo velocity limit, rad/s')
        prm.float_param(self, 'max_acceleration', 40.0, 0.01, 1e4, 'servo acceleration limit, rad/s^2')
        prm.float_param(self, 'max_jerk', 5000.0, 0.1, 1e7, 'servo jerk limit, rad/s^3')
        prm.str_param(self, 'selection', 'gra-c', "how the next resynthesis picks the mechanism among the stage-2 "
                      "candidates that meet every requirement, one of: 'gra-c' (the first in G-C order) or "
                      "'fastest' (the shortest time-optimal double cycle under the servo limits)")
        prm.str_param(self, 'state_dir', str(Path.home() / '.fivebar_packing'), 'folder of the last good result')
        prm.str_list_param(self, 'joint_names', list(JOINTS), 'crank AB (theta1), crank FE (theta5)')
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(lambda _: self._read_parameters())
        self._read_parameters()

        self._service_group = ReentrantCallbackGroup()
        self.mechanism_pub = self.create_publisher(String, 'mechanism', LATCHED)
        self.profile_pub = self.create_publisher(JointTrajectory, 'crank_profile', LATCHED)
        self.progress_pub = self.create_publisher(String, 'synthesis/progress', 10)
        self.create_service(Trigger, 'synthesis/resynthesize', self._resynthesize, callback_group=self._service_group)
        self.create_service(Trigger, 'synthesis/cancel', self._cancel, callback_group=self._service_group)
        self._lock = threading.Lock()
        self._busy = False
        self._proc: Any = None
        self._fraction = cell.ProgressFraction()
        self._queue: Any = None
        self._outcome: tuple[str, Any] | None = None
        self._done = threading.Event()

        self.state = self._initial_state()
        self._publish(self.state)
        # after the start-up profile is out: the fork server's imports must not delay the cell's start
        self._ctx = worker_context()

    # -- parameters ---------------------------------------------------------------------------
    def _check_parameters(self, changes: list[Any]) -> SetParametersResult:
        for p in changes:
            if p.name.startswith('mechanism.') and not getattr(self, '_updating_mechanism', False):
                return SetParametersResult(successful=False, reason=f'{p.name} is read-only: set by resynthesis')
            try:
                if p.name == 'cycle_s':
                    prm.parse_cycle(p.value)
                elif p.name == 'points_file' and p.value:
                    load_points(p.value)
                elif p.name == 'geometry_file' and p.value:
                    path_from_geometry(p.value)  # the geometry must give a path, or the reason why not
                elif p.name == 'state_dir' and not p.value:
                    raise ValueError('state_dir must not be empty')
                elif p.name == 'selection' and p.value not in SELECTIONS:
                    raise ValueError(f"must be one of {', '.join(SELECTIONS)}, got {p.value!r}")
            except (ValueError, PointsError, GeometryError) as exc:
                return SetParametersResult(successful=False, reason=f'{p.name}: {exc}')
        new = {p.name: p.value for p in changes if p.name in ('points_file', 'geometry_file')}
        if new and hasattr(self, 'params'):
            pts = new.get('points_file', self.params.points_file)
            geo = new.get('geometry_file', self.params.geometry_file)
            if pts and geo:
                return SetParametersResult(successful=False, reason='points_file and geometry_file are both set: '
                                           'the path comes from one of them; clear the other in the same call')
        dwell = {p.name: p.value for p in changes if p.name.startswith('dwell_')}
        current = self.params if hasattr(self, 'params') else None
        if current is not None:
            total = (2 * dwell.get('dwell_p_s', current.dwell_p_s) + dwell.get('dwell_m_s', current.dwell_m_s)
                     + dwell.get('dwell_n_s', current.dwell_n_s))
            cyc = current.cycle_s
            for p in changes:
                if p.name == 'cycle_s':
                    cyc = prm.parse_cycle(p.value)
            if cyc is not None and total >= 0.8 * cyc:
                return SetParametersResult(successful=False,
                                           reason=f'dwells ({total:g} s) leave too little of the {cyc:g} s cycle')
        return SetParametersResult(successful=True)

    def _read_parameters(self) -> None:
        v = prm.values(self, ['points_file', 'geometry_file', 'population', 'generations', 'seed', 'cycle_s',
                            'dwell_p_s', 'dwell_m_s', 'dwell_n_s', 'max_velocity', 'max_acceleration', 'max_jerk',
                            'selection', 'state_dir', 'joint_names'])
        v['cycle_s'] = prm.parse_cycle(v['cycle_s'])
        v['joint_names'] = tuple(v['joint_names'])
        self.params = SynthesisParams(**v)

    # -- state --------------------------------------------------------------------------------
    def _initial_state(self) -> dict[str, Any]:
        state_dir = Path(self.params.state_dir)
        doc = cell.load_state(state_dir)
        if doc is not None:
            try:
                cell.doc_profile(doc)
                self.get_logger().info(f'loaded the last good result from {state_dir / "state.json"}')
                return doc
            except ValueError as exc:
                self.get_logger().warning(f'{state_dir / "state.json"} unusable ({exc}); using the shipped mechanism')
        req = self.params.request()
        mechanism_file = shipped_config('paper_mechanism.yaml')
        try:
            doc, kept = cell.startup_state(req, mechanism_file, state_dir)
        except LimitError as exc:
            # Come up anyway: at the fastest timing within the limits, and say so.
            self.get_logger().error(f'cycle_s {req.cycle_s} s breaks the servo limits ({exc}); '
                                    'timing the start profile as cycle_s: auto instead')
            doc, kept = cell.startup_state(replace(req, cycle_s=None), mechanism_file, state_dir)
        where = f'kept in {state_dir / cell.STARTUP_FILE}' if kept else 'computed now'
        self.get_logger().info(f"no saved result in {state_dir}: using the paper's mechanism (Table 11), cycle "
                               f"{doc['cycle_s']:.2f} s (start profile {where})")
        return doc

    def _publish(self, doc: dict[str, Any]) -> None:
        profile = cell.doc_profile(doc)
        self.profile_pub.publish(profile_to_msg(profile, self.params.joint_names))
        mech = {k: doc[k] for k in ('source', 'mechanism', 'cycle_s', 'packages_per_minute', 'metrics')}
        # A state.json from before the path was saved with it: the path of the current request.
        mech['desired_path'] = doc.get('desired_path') or path_doc(self.params.request().path())
        self.mechanism_pub.publish(json_msg(mech))
        self._declare_mechanism(doc['mechanism'])

    def _declare_mechanism(self, mech: dict[str, Any]) -> None:
        """The mechanism as parameters mechanism.<name>, read-only from outside.

        rclpy can neither set nor undeclare a parameter declared read_only, so these are
        declared writable and the on-set callback refuses every change that does not come from
        here (self._updating_mechanism).
        """
        self._updating_mechanism = True
        try:
            for k in cell.MECH_KEYS:
                name = f'mechanism.{k}'
                if self.has_parameter(name):
                    self.set_parameters([Parameter(name, value=float(mech[k]))])
                else:
                    unit = 'rad' if k in ('alpha', 'beta') else 'mm'
                    prm.float_param(self, name, float(mech[k]), -1e9, 1e9,
                                    f'{k} of the current mechanism, {unit} (read-only: set by resynthesis)')
        finally:
            self._updating_mechanism = False

    # -- resynthesis --------------------------------------------------------------------------
    def _resynthesize(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        with self._lock:
            if self._busy:
                response.success = False
                response.message = 'busy: a resynthesis is already running'
                return response
            self._busy = True
            self._done.clear()
            self._outcome = None
            self._fraction = cell.ProgressFraction()
        req = self.params.request()
        try:
            req.path()  # a bad points file fails here, in one line
            req.limits  # noqa: B018 - validates the limits
        except (PointsError, ValueError) as exc:
            with self._lock:
                self._busy = False
            response.success = False
            response.message = f'resynthesis refused: {exc}'
            return response
        self.get_logger().info('resynthesis started in a worker process')
        with self._lock:  # this resynthesis's own queue: what an earlier worker still says is not read
            self._queue = self._ctx.Queue()
        # Not daemonic: the worker runs its own pool of processes (pipeline._Jobs), which a
        # daemonic process may not; destroy_node ends it instead.
        nice = min(19, os.nice(0) + worker_nice())
        proc = self._ctx.Process(target=_worker_entry, daemon=False,
                                 args=(type(self).worker_target, dict(os.environ), nice, req, self._queue))
        try:
            _niced(proc.start)
        except OSError as exc:
            return self._refuse(response, f'resynthesis failed, previous mechanism kept: cannot start the worker '
                                          f'({exc})', error=True)
        with self._lock:
            self._proc = proc
            cancelled = self._outcome is not None  # a cancel came while the worker started
        if cancelled:
            proc.terminate()
        # This call's thread reads the worker's queue (progress, the outcome) while it waits: no
        # timer wakes the node between resyntheses (a 10 Hz one cost it 1 % of a core idle).
        deadline = time.monotonic() + WORKER_TIMEOUT_S
        while not self._done.is_set() and time.monotonic() < deadline:
            self._poll_worker()
            self._done.wait(WORKER_POLL_S)
        finished = self._done.is_set()
        with self._lock:
            outcome = self._outcome
        kind: str
        payload: Any
        if not finished or outcome is None:
            proc.terminate()
            kind, payload = 'error', f'the worker gave no result within {WORKER_TIMEOUT_S:.0f} s'
        else:
            kind, payload = outcome
        _end_worker(proc)
        with self._lock:
            self._proc = None
            self._queue = None
        if kind == 'cancelled':
            return self._refuse(response, f'resynthesis cancelled ({payload}), previous mechanism kept', error=False)
        try:
            if kind != 'done':
                raise RuntimeError(payload)
            cell.doc_profile(payload)  # validates
            cell.save_state(Path(self.params.state_dir), payload)
            self.state = payload
            self._publish(payload)
            m = payload['mechanism']
            met = payload['metrics']
            response.success = True
            response.message = (f"mechanism L1..L6 = {m['L1']:.1f}, {m['L2']:.1f}, {m['L3']:.1f}, {m['L4']:.1f}, "
                                f"{m['L5']:.1f}, {m['L6']:.1f} mm (total {m['total_length']:.0f} mm); "
                                f"RMSE {met['rmse_mm']:.3f} mm; cycle {payload['cycle_s']:.2f} s, "
                                f"{payload['packages_per_minute']:.1f} packages/min")
            self.get_logger().info(f'resynthesis done: {response.message}')
        except (RuntimeError, ValueError, OSError, LimitError) as exc:
            response.success = False
            response.message = f'resynthesis failed, previous mechanism kept: {exc}'
            self.get_logger().error(response.message)
        finally:
            with self._lock:
                self._busy = False
        return response

    def _refuse(self, response: Trigger.Response, message: str, error: bool) -> Trigger.Response:
        """End a resynthesis call that keeps the previous mechanism: not busy any more, logged."""
        with self._lock:
            self._busy = False
        response.success = False
        response.message = message
        (self.get_logger().error if error else self.get_logger().info)(message)
        return response

    def _cancel(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Stop the resynthesis in progress: SIGTERM to the worker, which ends its own pool and
        reports ('cancelled', ...); the resynthesize call then answers success=false."""
        with self._lock:
            busy, proc = self._busy, self._proc
            if busy and self._outcome is None:
                self._outcome = ('cancelled', 'cancelled on request')
        if not busy:
            response.success = False
            response.message = 'no resynthesis is running'
            return response
        if proc is not None:  # else the resynthesize call ends it as soon as it has started it
            proc.terminate()
        self._done.set()
        response.success = True
        response.message = 'resynthesis cancelled; the previous mechanism stays'
        self.get_logger().info(response.message)
        return response

    def destroy_node(self) -> None:
        with self._lock:
            proc = self._proc
        if proc is not None:  # a resynthesis still running: not to outlive the node
            proc.terminate()
            _end_worker(proc)
        super().destroy_node()

    def _poll_worker(self) -> None:
        with self._lock:
            q = self._queue
        if q is None:
            return
        while True:
            try:
                item = q.get_nowait()
            except queue.Empty:
                return
            except (OSError, ValueError, EOFError):
                return
            if item[0] == 'progress':
                _, stage, k, n = item
                text = f'{stage} {k}/{n} fraction={self._fraction.update(stage, k, n):.3f}'
                self.progress_pub.publish(String(data=text))
                if k == n or k % 25 == 0:
                    self.get_logger().info(f'resynthesis: {text}')
            else:
                with self._lock:
                    if q is not self._queue:  # the last word of a resynthesis that has ended (cancelled)
                        return
                    if self._outcome is None:  # a cancel's outcome stays
                        self._outcome = item
                    self._queue = None
                if item[0] == 'done':
                    self.progress_pub.publish(String(data='done 1/1 fraction=1.000'))
                self._done.set()
                return


def main(args: list[str] | None = None) -> None:
    run_node('synthesis_node', SynthesisNode, lambda: MultiThreadedExecutor(num_threads=3), args)


if __name__ == '__main__':
    main()
