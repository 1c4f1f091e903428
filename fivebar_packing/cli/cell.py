"""packing_cell: the whole packing cell with one command, in simulation by default.

    packing_cell [--cycles N] [--namespace NAME] [--params-file FILE] [--log-dir DIR] [--http HOST:PORT|off]
                 [--plain] [--record FILE.mcap] [--fault-dir DIR] [--record-args 'OPTIONS'] [--ros-args ...]

It starts synthesis_node, trajectory_node and can_bridge_node (with the simulated drives), each
with the one parameters file (`config/packing_cell.yaml`) and the given --ros-args, and shows the
live status of the cell. The nodes run as child processes of this one: in one process the
motor-rate paths would share one GIL with every executor callback, so each node gets its own
process (the CAN bridge's cycle is a native thread inside its node that never takes the GIL),
and packing_cell starts, watches and stops them (docs/architecture.md).

synthesis_node comes first, alone: can_bridge_node starts once its start-up crank profile
(latched) has arrived, trajectory_node once the bridge is active. The motor-rate threads would
otherwise compete with the start-up work, and with several cells on one machine it never
finished (issue 20); and trajectory_node, which cycles as soon as it has the profile, would
place packages before any drive followed, then start again from P when they did.

`--namespace NAME` runs the cell under /NAME (default /fivebar, or `-r __ns:=` in --ros-args);
the page and the recorder watch that one. Each cell keeps its logs (the nodes', the CAN log) and
its state (synthesis_node's state_dir) in a folder of its own by default,
/tmp/fivebar_packing/<namespace>-domain<ROS_DOMAIN_ID>/{logs,state}; --log-dir, and state_dir or
can_log_file in the parameters file or in --ros-args, still say otherwise.

`--cycles N` ends it after N double cycles, that is 2N packages placed in this run, however many
stops and recoveries came between (each restart goes back to P); 0 runs until Ctrl-C. A full crate in
simulation is swapped for an empty one after `--crate-swap-s` and cycling resumes. Ctrl-C (or the
last cycle) stops the motion through trajectory/stop, then the nodes in order (trajectory, CAN
bridge: drives disabled, NMT stop, bus and log closed; synthesis), and exits 0.

The operator page (fivebar-web) runs as one more child process, on 127.0.0.1:8080 or the next
free port unless `--http` says where (`--http off`: none); its URL is printed once it serves.

`--record FILE.mcap` and `--fault-dir DIR` start fivebar-record as one more child process
(docs/recording.md), stopped last so that the recording ends with the cell's stop; a recorder
that fails (a full disk) is reported and the cell goes on.

can_bridge_node is a lifecycle node; packing_cell starts it with autostart false and makes its
transitions: configure and activate once its change_state service is up, deactivate and cleanup
before it stops the node.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import rclpy
import yaml
from lifecycle_msgs.msg import Transition, TransitionEvent
from lifecycle_msgs.srv import ChangeState
from rclpy.context import Context
from rclpy.executors import Executor
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from std_srvs.srv import Trigger

from ..config import cell_dir, domain_id, shipped_config
from ..ros.names import cell_namespace
from ..ros.spin import spin_once
from ..ros.transport import this_host_only
from ..web.access import parse_http
from .monitor import CellMonitor, StatusView

NODES = ('synthesis_node', 'trajectory_node', 'can_bridge_node')
FIRST = ('synthesis_node', 'recorder')  # started at once; the recorder so that it has the profile too
STOP_ORDER = ('trajectory_node', 'can_bridge_node', 'synthesis_node', 'recorder')

# Run in a child before it execs the node: SIGINT when packing_cell dies (Linux prctl
# PR_SET_PDEATHSIG, kept across execve), unless it died already. A few lines in the child's own
# interpreter rather than a preexec_fn: MOTION start after rclpy's threads run here, and
# Python's documentation calls preexec_fn unsafe in a threaded parent (a deadlock before exec).
_PDEATHSIG = ("import ctypes, os, signal, sys\n"
              "try:\n    ctypes.CDLL(None).prctl(1, signal.SIGINT)\nexcept (OSError, AttributeError):\n    pass\n"
              "if os.getppid() != int(sys.argv[1]):\n    sys.exit('packing_cell ended before this process started')\n"
              "os.execv(sys.argv[2], sys.argv[2:])\n")


def _interrupted_when_parent_dies(cmd: list[str]) -> list[str]:
    """cmd, started through _PDEATHSIG (-S: the few lines need no site-packages)."""
    return [sys.executable, '-S', '-c', _PDEATHSIG, str(os.getpid()), *cmd]


# Ctrl-C (SIGINT) and SIGTERM (systemd, timeout) set this; the main loop stops the cell in order.
# A flag, not an exception raised wherever the main thread happens to be: raised inside rclpy's
# executor, a KeyboardInterrupt was seen swallowed there, leaving the status view frozen and the
# cell running.
_STOP = threading.Event()


def _request_stop(signum: int, frame: Any) -> None:
    _STOP.set()


def _given(params_file: Path, ros_args: list[str], node: str, name: str, ns: str = '/fivebar') -> Any:
    """A parameter's value as the user gave it: the last `-p name:=` of --ros-args (a string), else
    the parameters file's entry for the node (`/**/<node>`, `<node>`, `<ns>/<node>` or `/**`);
    None when neither sets it. Raises OSError, yaml.YAMLError or AttributeError for a file that
    cannot be read."""
    for i in range(len(ros_args) - 2, -1, -1):
        if ros_args[i] in ('-p', '--param') and ros_args[i + 1].startswith(f'{name}:='):
            return ros_args[i + 1].split(':=', 1)[1].strip()
    doc = yaml.safe_load(params_file.read_text()) or {}
    keys = (f'/**/{node}', node, f'{ns}/{node}', f'{ns.lstrip("/")}/{node}', '/**')
    values = [doc[k].get('ros__parameters', {}).get(name) for k in keys if isinstance(doc.get(k), dict)]
    return next((v for v in values if v is not None), None)


def _simulated(params_file: Path, ros_args: list[str]) -> bool:
    """Whether the CAN bridge runs the simulated drives (its `simulate` parameter)."""
    try:
        value = _given(params_file, ros_args, 'can_bridge_node', 'simulate')
    except (OSError, yaml.YAMLError, AttributeError):
        return False
    if isinstance(value, str):
        return value.lower() == 'true'
    return True if value is None else bool(value)


# The parameters that make the nodes' files this cell's own: (node, parameter, file in the cell's
# folder) with 'logs' standing for the log folder.
OWN_FILES = (('synthesis_node', 'state_dir', 'state'), ('can_bridge_node', 'can_log_file', 'logs/can.log'))


def cell_defaults(ns: str, place: Path, log_dir: Path, params_file: Path, ros_args: list[str]) -> list[str]:
    """The nodes' ROS arguments that make them this cell's: its namespace, and state_dir and the
    CAN log in its own folder where neither the parameters file nor the user's -p set them.

    Only where unset: rcl applies its overrides by the first appearance of each node pattern, not
    by argument order, so a `-p` given before the file would still beat the file's `/**/<node>`.
    """
    out = ['-r', f'__ns:={ns}']
    for node, name, rel in OWN_FILES:
        try:
            given = _given(params_file, ros_args, node, name, ns)
        except (OSError, yaml.YAMLError, AttributeError):
            given = None  # the node says what is wrong with the file
        if given is None:
            where = log_dir / rel.split('/', 1)[1] if rel.startswith('logs/') else place / rel
            out += ['-p', f'{name}:={where}']
    return out


def _given_or(params_file: Path, ros_args: list[str], ns: str, node: str, name: str, default: Path) -> str:
    """A parameter as this run gives it, for the start-up line."""
    try:
        value = _given(params_file, ros_args, node, name, ns)
    except (OSError, yaml.YAMLError, AttributeError):
        value = None
    return str(default) if value is None else str(value) or 'off'


def _split_ros_args(argv: list[str]) -> tuple[list[str], list[str]]:
    if '--ros-args' in argv:
        i = argv.index('--ros-args')
        return argv[:i], argv[i:]
    return argv, []


def _namespace(ros_args: list[str]) -> str | None:
    """The namespace a `-r __ns:=` of --ros-args gives, None without one."""
    for i, a in enumerate(ros_args):
        if a in ('-r', '--remap') and i + 1 < len(ros_args) and ros_args[i + 1].startswith('__ns:='):
            return ros_args[i + 1].split(':=', 1)[1]
    return None


def cell_namespace_arg(given: str | None, ros_args: list[str]) -> str:
    """The cell's namespace from --namespace or `-r __ns:=` (the same when both), /fivebar by
    default; ValueError naming the bad one."""
    remapped = _namespace(ros_args)
    ns = cell_namespace(given) if given is not None else None
    by_remap = cell_namespace(remapped) if remapped is not None else None
    if ns is not None and by_remap is not None and ns != by_remap:
        raise ValueError(f'--namespace {ns} and --ros-args -r __ns:={remapped} name two cells; give one of them')
    return ns or by_remap or '/fivebar'


def _kill(p: subprocess.Popen[bytes]) -> None:
    """SIGKILL, and reap it if that comes within 10 s. On a host at a load of 38 (four cells and
    others, bench/cells_bench.py) a killed node was not reaped within 1 s, and the wait's
    TimeoutExpired ended packing_cell before its last line."""
    p.kill()
    with contextlib.suppress(subprocess.TimeoutExpired):
        p.wait(10.0)


class Cell:
    """The child processes and the operator's view of them."""

    def __init__(self, params_file: Path, ros_args: list[str], log_dir: Path, recorder: list[str] | None = None,
                 defaults: list[str] | None = None):
        self.params_file, self.ros_args, self.log_dir = params_file, ros_args, log_dir
        self.recorder = recorder  # fivebar-record's arguments, None: no recorder
        self.defaults = defaults or []  # ROS arguments after the user's (cell_defaults)
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._logs: list[Any] = []

    def start(self, names: tuple[str, ...]) -> None:
        """Start these of NODES and 'recorder' (the recorder only with recorder arguments)."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        for name in names:
            if name == 'recorder' and self.recorder is None:
                continue
            log = open(self.log_dir / f'{name}.log', 'ab')
            self._logs.append(log)
            # Own sessions: Ctrl-C reaches only packing_cell, which then stops them in order. And
            # should packing_cell die without that (SIGKILL), the kernel sends them SIGINT.
            self.procs[name] = subprocess.Popen(_interrupted_when_parent_dies(self.command(name)), stdout=log,
                                                stderr=subprocess.STDOUT, start_new_session=True)

    def command(self, name: str) -> list[str]:
        """The command line of one of NODES, or of the recorder."""
        if name == 'recorder':
            return [sys.executable, '-m', 'fivebar_packing.cli.record', *(self.recorder or [])]
        # The file first: what the user gives after --ros-args (-p ...) overrides it.
        cmd = [sys.executable, '-m', f'fivebar_packing.nodes.{name}', '--ros-args', '--params-file',
               str(self.params_file), *self.ros_args[1:], *self.defaults]
        if name == 'can_bridge_node':  # last, over the user's: this process drives its lifecycle
            cmd += ['-p', 'autostart:=false']
        return cmd

    def last_line(self, name: str) -> str:
        """The last non-empty line of a node's log (why it exited, as a rule)."""
        try:
            lines = (self.log_dir / f'{name}.log').read_text(errors='replace').splitlines()
        except OSError:
            return ''
        return next((line for line in reversed(lines) if line.strip()), '')

    def exited(self) -> dict[str, int]:
        """The nodes that have exited, with their codes (the recorder: recorder_exited)."""
        return {n: p.returncode for n, p in self.procs.items() if n != 'recorder' and p.poll() is not None}

    def recorder_exited(self) -> int | None:
        p = self.procs.get('recorder')
        return None if p is None else p.poll()

    def stop(self, timeout: float = 2.0) -> dict[str, int | None]:
        codes: dict[str, int | None] = {}
        for name in STOP_ORDER:
            p = self.procs.get(name)
            if p is None:
                continue
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                grace = 10.0 if name == 'recorder' else timeout  # the recorder's footer is worth a longer wait
                try:
                    p.wait(grace)
                except subprocess.TimeoutExpired:
                    print(f'packing_cell: {name} did not end within {grace:g} s of SIGINT: killed', file=sys.stderr,
                          flush=True)
                    _kill(p)
            codes[name] = p.returncode
        for log in self._logs:
            log.close()
        return codes


class Page:
    """The operator page's process (fivebar-web): started with the nodes, stopped first. Its
    end does not end the cell (the page is a view; the nodes go on)."""

    def __init__(self, http: str | None, ns: str, log_dir: Path):
        self.log_path = log_dir / 'fivebar_web.log'
        self._log = open(self.log_path, 'ab')
        self._at = self._log.tell()  # what this run writes comes after
        cmd = [sys.executable, '-m', 'fivebar_packing.cli.web', '--namespace', ns, *(['--http', http] if http else [])]
        self.proc = subprocess.Popen(_interrupted_when_parent_dies(cmd), stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        self.url = ''
        self._told_exit = False

    def poll(self) -> None:
        """Print the page's URL once it serves, or why it ended (non-blocking)."""
        if not self.url and not self._told_exit:
            try:
                with open(self.log_path, 'rb') as f:
                    f.seek(self._at)
                    lines = f.read().decode(errors='replace').splitlines()
            except OSError:
                lines = []
            line = next((x for x in lines if x.startswith('fivebar-web: serving ')), '')
            if line:
                self.url = line.split()[2]
                print(f'packing_cell: operator page at {self.url}', flush=True)
        if self.proc.poll() is not None and not self._told_exit:
            self._told_exit = True
            print(f'packing_cell: the operator page exited with code {self.proc.returncode}; see {self.log_path}',
                  file=sys.stderr, flush=True)

    def stop(self) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                _kill(self.proc)
        self._log.close()
        return self.proc.returncode


class BridgeLifecycle:
    """can_bridge_node's transitions, made by packing_cell: configure and activate at the start
    (`step`, from the main loop, never blocking), deactivate and cleanup at the end (`finish`).
    As the launch file does, a configure made from outside (can_bridge/recover after a failed
    bring-up) is followed by an activate."""

    def __init__(self, node: Node, ns: str):
        self.client = node.create_client(ChangeState, f'{ns}/can_bridge_node/change_state')
        # rcl_lifecycle's own publisher: reliable, volatile (rcl's default options)
        node.create_subscription(TransitionEvent, f'{ns}/can_bridge_node/transition_event', self._on_event, 10)
        self.todo = ['configure', 'activate']
        self.done: list[str] = []
        self.pending: tuple[str, Any] | None = None
        self.failed = ''
        self.state = ''  # the node's lifecycle state, from its transition events
        self._own_configure = False  # a configure of ours is under way
        self._configured_outside = False  # a configuring -> inactive that was not ours

    def _on_event(self, ev: TransitionEvent) -> None:
        self.state = ev.goal_state.label
        if ev.start_state.label == 'configuring' and ev.goal_state.label == 'inactive':
            if self._own_configure:
                self._own_configure = False
            else:
                self._configured_outside = True

    def step(self) -> None:
        if self.pending is not None:
            label, fut = self.pending
            if not fut.done():
                return
            self.pending = None
            res = fut.result()
            if res is None or not res.success:
                self.failed, self.todo = label, []
                self._own_configure = False
                print(f'packing_cell: can_bridge_node {label} failed (its log and /diagnostics say why)',
                      file=sys.stderr, flush=True)
                return
            self.done.append(label)
            print(f'packing_cell: can_bridge_node {label}: done', flush=True)
        if self._configured_outside and self.pending is None and not self.todo:
            self._configured_outside = False  # configured from outside: activate it
            self.failed, self.todo = '', ['activate']
        if self.todo and self.client.service_is_ready():
            label = self.todo.pop(0)
            self._own_configure = self._own_configure or label == 'configure'
            self.pending = (label, self.client.call_async(ChangeState.Request(transition=Transition(label=label))))

    def finish(self, ex: Executor, timeout: float = 5.0) -> None:
        """Deactivate (hold and disable) and clean up (close), each waited for at most `timeout`."""
        if self.pending is not None or self.failed or not self.client.service_is_ready():
            return  # a failed transition leaves the node where rclpy put it: its SIGINT closes it
        last = self.state or {'activate': 'active', 'configure': 'inactive'}.get(self.done[-1] if self.done else '', '')
        steps = {'active': ['deactivate', 'cleanup'], 'inactive': ['cleanup']}.get(last, [])
        for label in steps:
            fut = self.client.call_async(ChangeState.Request(transition=Transition(label=label)))
            end = time.monotonic() + timeout
            while not fut.done() and time.monotonic() < end:
                ex.spin_once(timeout_sec=0.02)
            ok = fut.done() and fut.result() is not None and fut.result().success
            print(f'packing_cell: can_bridge_node {label}: {"done" if ok else "failed"}', flush=True)
            if not ok:
                return


def _recorder_args(args: argparse.Namespace, ns: str, ap: argparse.ArgumentParser) -> list[str] | None:
    """fivebar-record's arguments for --record / --fault-dir / --record-args; None: no recorder.
    Its refusals that need no cell (an existing file) come now, before anything starts."""
    if args.record is None and args.fault_dir is None:
        if args.record_args:
            ap.error('--record-args needs --record or --fault-dir')
        return None
    extra = shlex.split(args.record_args)
    out = [str(args.record)] if args.record is not None else []
    if args.record is not None and args.record.exists() and '--overwrite' not in extra:
        print(f'packing_cell: {args.record} exists (overwrite it with --record-args --overwrite)', file=sys.stderr)
        raise SystemExit(2)
    fault = ['--fault-dir', str(args.fault_dir)] if args.fault_dir is not None else []
    return [*out, *fault, '--namespace', ns, *extra]


def main(argv: list[str] | None = None) -> int:
    own, ros_args = _split_ros_args(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog='packing_cell', description=__doc__.split('\n\n')[0],
                                 epilog='Arguments from --ros-args on go to every node.')
    ap.add_argument('--cycles', type=int, default=0, help='stop after N double cycles (2N packages); 0: run on')
    ap.add_argument('--namespace', default=None, metavar='NAME',
                    help='the cell\'s namespace (default /fivebar, or the -r __ns:= of --ros-args)')
    ap.add_argument('--params-file', type=Path, default=None, help='default: the shipped config/packing_cell.yaml')
    ap.add_argument('--log-dir', type=Path, default=None,
                    help='the nodes\' logs (default: the cell\'s own, /tmp/fivebar_packing/<namespace>-domain<D>/logs)')
    ap.add_argument('--crate-swap-s', type=float, default=2.0, help='simulated crate change when full, s')
    ap.add_argument('--plain', action='store_true', help='plain status lines even on a terminal')
    ap.add_argument('--start-timeout-s', type=float, default=60.0,
                    help='give up if no crank profile came by then, or if the cell is not cycling that long after')
    ap.add_argument('--http', default=None, metavar='HOST:PORT|off',
                    help='the operator page (fivebar-web): default 127.0.0.1:8080 or the next free port; off: none')
    ap.add_argument('--record', type=Path, metavar='FILE.mcap', help='record the cell with fivebar-record')
    ap.add_argument('--fault-dir', type=Path, metavar='DIR', help='fivebar-record keeps each fault\'s two minutes here')
    ap.add_argument('--record-args', default='', metavar="'OPTIONS'",
                    help="more fivebar-record options, in one argument: --record-args '--setpoints whole'")
    args = ap.parse_args(own)
    if args.cycles < 0:
        ap.error('--cycles must be 0 or more')
    params_file = args.params_file or shipped_config('packing_cell.yaml')
    if not params_file.is_file():
        ap.error(f'no such parameters file: {params_file}')
    try:
        ns = cell_namespace_arg(args.namespace, ros_args)
        place = cell_dir(ns, domain_id())
    except ValueError as exc:
        ap.error(str(exc))
    log_dir = args.log_dir or place / 'logs'
    recorder = _recorder_args(args, ns, ap)
    if args.http not in (None, 'off'):
        try:
            parse_http(args.http)
        except ValueError as exc:
            ap.error(str(exc))

    signal.signal(signal.SIGINT, _request_stop)
    signal.signal(signal.SIGTERM, _request_stop)
    this_host_only()  # the nodes inherit it
    cell = Cell(params_file, ros_args, log_dir, recorder, cell_defaults(ns, place, log_dir, params_file, ros_args))
    cell.start(FIRST)
    page = Page(args.http, ns, log_dir) if args.http != 'off' else None
    ctx = Context()
    # Its own node takes no user arguments (the nodes do); the namespace is passed explicitly.
    rclpy.init(args=['packing_cell'], context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('packing_cell', context=ctx)
    monitor = CellMonitor(node, ns, watch_stream=False)
    stop_client = node.create_client(Trigger, f'{ns}/trajectory/stop')
    recover_client = node.create_client(Trigger, f'{ns}/can_bridge/recover')
    simulated = _simulated(params_file, ros_args)
    fault_since: float | None = None
    recoveries = 0
    resume_client = node.create_client(Trigger, f'{ns}/trajectory/resume')
    lifecycle = BridgeLifecycle(node, ns)
    # The EventsExecutor (rclpy's, its wait and dispatch in C++): this loop wakes some 20 times a
    # second for the monitor's topics, and the Python executor's wait-set rebuild each wake cost
    # the supervisor about 1 % of a core. Its subscriptions are all plain callbacks (no polled takes,
    # whose callback groups it would ignore).
    ex = EventsExecutor(context=ctx)
    ex.add_node(node)
    interrupted = False
    code = 0
    state_dir = _given_or(params_file, ros_args, ns, 'synthesis_node', 'state_dir', place / 'state')
    can_log = _given_or(params_file, ros_args, ns, 'can_bridge_node', 'can_log_file', log_dir / 'can.log')
    print(f'packing_cell: cell {ns}: synthesis_node started (logs in {log_dir}, CAN log {can_log}, state in '
          f'{state_dir}), parameters {params_file}', flush=True)
    t_start = time.monotonic()
    motion = False  # trajectory_node and can_bridge_node started
    bridge_started = False  # can_bridge_node started (first: trajectory_node waits for its drives)
    full_since: float | None = None
    recorder_code: int | None = None
    try:
        with StatusView(plain=True if args.plain else None) as view:
            while not _STOP.is_set():
                spin_once(ex, node)
                lifecycle.step()
                if page is not None:
                    page.poll()
                snap = monitor.snapshot()
                view.show(snap)
                dead = cell.exited()
                if dead:
                    print(f'packing_cell: {", ".join(f"{n} exited with code {c}" for n, c in dead.items())}; '
                          f'see {log_dir}', file=sys.stderr)
                    for name in dead:
                        print(f'  {name}: {cell.last_line(name)}', file=sys.stderr)
                    code = 1
                    break
                if not motion:
                    if not bridge_started and monitor.heard('crank_profile'):
                        cell.start(('can_bridge_node',))
                        bridge_started = True
                        print(f'packing_cell: crank profile received after {time.monotonic() - t_start:.1f} s; '
                              f'can_bridge_node started', flush=True)
                        t_start = time.monotonic()  # the cycling deadline counts from here
                    # trajectory_node once the drives are enabled (or their bring-up failed: the
                    # cell then says why as before). Started earlier it would cycle on its own
                    # (auto_start) while nobody follows, and start again from P when the bridge
                    # comes: places counted that no drive made.
                    if bridge_started and ('activate' in lifecycle.done or lifecycle.failed):
                        cell.start(('trajectory_node',))
                        motion = True
                        print(f'packing_cell: trajectory_node started after {time.monotonic() - t_start:.1f} s',
                              flush=True)
                    elif time.monotonic() - t_start > args.start_timeout_s:
                        what = ('can_bridge_node not active' if bridge_started else
                                'no crank profile from synthesis_node')
                        print(f'packing_cell: {what} after {args.start_timeout_s} s; see {log_dir}', file=sys.stderr)
                        code = 1
                        break
                if recorder_code is None and (recorder_code := cell.recorder_exited()) is not None:
                    print(f'packing_cell: the recorder exited with code {recorder_code}, the cell goes on: '
                          f'{cell.last_line("recorder")}', file=sys.stderr, flush=True)
                if args.cycles and snap['placed_run'] >= 2 * args.cycles:
                    break
                # In simulation only, a stop because the setpoint stream stalled, or a bring-up
                # whose SDO answers came late (this machine was too busy: the drives are simulated
                # in the bridge's own process), is recovered after a second, as an operator would;
                # drive faults are not.
                stream_fault = snap['bridge'] == 'fault' and any(
                    w in snap['last_fault'] for w in ('starved', 'watchdog', 'bring-up failed'))
                if simulated and stream_fault:
                    fault_since = fault_since or time.monotonic()
                    if time.monotonic() - fault_since >= 1.0 and recover_client.service_is_ready():
                        recover_client.call_async(Trigger.Request())
                        recoveries += 1
                        fault_since = None
                        print(f"packing_cell: recovering (simulation) from: {snap['last_fault']}", flush=True)
                else:
                    fault_since = None
                # A full crate: in simulation the simulated operator swaps it; on a real cell a
                # person does, and calls trajectory/resume.
                if simulated and snap['state'] == 'paused':
                    full_since = full_since or time.monotonic()
                    if time.monotonic() - full_since >= args.crate_swap_s and resume_client.service_is_ready():
                        resume_client.call_async(Trigger.Request())
                        full_since = None
                if motion and snap['placed_run'] == 0 and snap['state'] in ('?', 'idle') and \
                        time.monotonic() - t_start > args.start_timeout_s:
                    print(f'packing_cell: the cell is not cycling after {args.start_timeout_s} s; '
                          f'see {log_dir}', file=sys.stderr)
                    code = 1
                    break
    except KeyboardInterrupt:  # a SIGINT before the handler above was in place
        interrupted = True
    finally:
        interrupted = interrupted or _STOP.is_set()
        # Stop the motion first (jerk-limited, within the limits), then the nodes in order. The
        # wait ends as soon as trajectory_node reports holding, whose cycle_state then carries the
        # final counters of the last line; the deadline is for a busy host, not the usual case.
        if stop_client.service_is_ready() and not cell.exited():
            fut = stop_client.call_async(Trigger.Request())
            end = time.monotonic() + 5.0
            while time.monotonic() < end:
                ex.spin_once(timeout_sec=0.02)
                if fut.done() and monitor.snapshot()['state'] in ('holding', 'idle'):
                    break
        final = monitor.snapshot()
        if page is not None:
            page.stop()
        if not cell.exited():
            lifecycle.finish(ex)
        codes = cell.stop()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    placed = final['placed_run']
    print(f"packing_cell: {'interrupted' if interrupted else 'done'} after {placed // 2} cycles, "
          f"{placed} packages placed (trajectory_node's cycle_state: {final['cycles']} cycles, "
          f"{final['packages_placed']} packages); {recoveries} stream-stall recoveries; node exit codes {codes}",
          flush=True)
    if any(c not in (0, None) for c in codes.values()):
        code = code or 1
    return code


if __name__ == '__main__':
    os.environ.setdefault('PYTHONUNBUFFERED', '1')
    sys.exit(main())
