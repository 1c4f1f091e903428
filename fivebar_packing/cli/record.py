"""fivebar-record: record a running packing cell as rosbag2 does (MCAP), and keep each fault.

    fivebar-record [OUTPUT.mcap] [--overwrite] [--fault-dir DIR] [--setpoints {decimated,whole,off}]
                   [--split-size MB] [--split-duration S] [--compression {zstd,lz4,none}]
                   [--foxglove PORT] [--namespace /fivebar] [--duration S]
    fivebar-record --repair FILE.mcap

It subscribes raw to the cell's topics (docs/recording.md lists them) with the QoS their
publishers offer (latched ones transient local), once each topic has a publisher, and writes the
bytes as received to OUTPUT.mcap under rosbag2's conventions (`ros2 bag info`, Foxglove and
rosbags open it). It flushes every second, so a SIGKILL loses at most the last second.
`--fault-dir` keeps the minute before and after each bridge fault as a file of its own there,
with or without OUTPUT. `--foxglove PORT` serves the same messages live to Foxglove on
ws://127.0.0.1:PORT (config/foxglove_layout.json is a layout for it). `--repair` indexes a
recording cut short, in place, so that every reader opens it.

Its own process: the writing, compression and the Foxglove server's logging (which holds the GIL
while it writes) never share a GIL with a motor-rate thread. Exit codes: 0 done (Ctrl-C, SIGTERM,
--duration), 1 the recording failed (a full disk: the file keeps all up to its last flush), 2 bad
options or OUTPUT exists without --overwrite.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import queue
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import String

from ..record.conventions import QosOffer, TopicSpec, topic_spec
from ..record.recording import BRIDGE_STATE, DECIMATED, DECIMATED_HZ, SETPOINTS, TOPICS, Recording, full_name
from ..record.ring import FaultRing
from ..record.writer import COMPRESSION, Message, RecordingExistsError, RecordingFullError, RotatingWriter, repair
from ..ros.names import cell_namespace
from ..ros.spin import PolledTakers, spin_once
from ..ros.transport import this_host_only

DISCOVERY_PERIOD_S = 0.2
# How often the topics' queues are emptied into the recording (not a callback per message);
# request_qos's depths hold what comes between (joint_states: 125 Hz, about 6 a take).
TAKE_HZ = 20.0


def qos_offer(profile: QoSProfile) -> QosOffer:
    """rclpy's QoS of one publisher (endpoint info) in rosbag2's words."""
    return QosOffer(history=profile.history.name.lower(), depth=int(profile.depth),
                    reliability=profile.reliability.name.lower(), durability=profile.durability.name.lower(),
                    deadline_ns=profile.deadline.nanoseconds, lifespan_ns=profile.lifespan.nanoseconds,
                    liveliness=profile.liveliness.name.lower(),
                    liveliness_lease_duration_ns=profile.liveliness_lease_duration.nanoseconds,
                    avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


def request_qos(offers: list[QoSProfile], topic: str) -> QoSProfile:
    """What to subscribe with, as rosbag2 adapts to the offers: reliable if all offer it, transient
    local (latched) if all offer it. Except the setpoint stream: best effort whatever is offered,
    as the bridge takes it, so that the 500 Hz writer never keeps or resends a sample for us."""
    reliable = all(o.reliability == ReliabilityPolicy.RELIABLE for o in offers) and topic != SETPOINTS
    latched = all(o.durability == DurabilityPolicy.TRANSIENT_LOCAL for o in offers)
    # deep queues: taken TAKE_HZ times a second, in bursts; a latched topic's few transitions
    # between two takes are all kept too (a fault followed at once by a recover)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10 if latched else 200,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


class Recorder(Node):
    """Subscribes raw to each topic once it has a publisher; puts what comes on `out` for the writer thread."""

    def __init__(self, context: Context, ns: str, topics: list[tuple[str, str]], out: queue.SimpleQueue[Any],
                 sources: dict[str, str] | None = None):
        """sources: topic (relative) -> the topic subscribed to for it, whose messages are the same
        (the setpoint stream's decimated copy, recorded under the stream's name)."""
        super().__init__('fivebar_record', context=context)
        self.ns, self.out = ns, out
        # every topic taken by a thread of its own: the executor keeps only the discovery timer
        self._takers = PolledTakers(self, TAKE_HZ, thread='fivebar_record takes')
        src = sources or {}
        # the topic subscribed to -> (the topic as recorded, relative; type; its full name)
        self.pending = {full_name(ns, src.get(t, t)): (t, ty, full_name(ns, t)) for t, ty in topics}
        self.subscribed: list[str] = []
        self._bridge_state = ''
        self.create_timer(DISCOVERY_PERIOD_S, self._discover)

    def _discover(self) -> None:
        for source, (rel, type_name, name) in list(self.pending.items()):
            infos = self.get_publishers_info_by_topic(source)
            infos = [i for i in infos if i.topic_type.replace('/msg/', '/') == type_name.replace('/msg/', '/')]
            if not infos:
                continue
            del self.pending[source]
            offers = [i.qos_profile for i in infos]
            hashes = {str(i.topic_type_hash) for i in infos if i.topic_type_hash.version >= 0}
            self.out.put(('topic', name, type_name, [qos_offer(o) for o in offers], min(hashes) if hashes else ''))
            # Every message, in order, taken in batches by the one taker thread of all topics: a
            # callback each (joint_states at 125 Hz, the stream at 500 Hz) kept this process's
            # executor waking hundreds of times a second. The decimated stream too: Recording keeps one per
            # slot by the messages' reception times, whenever they are taken.
            self._takers.add(_type_of(type_name), source, self._taker(name, rel == BRIDGE_STATE),
                             qos=request_qos(offers, rel), newest_only=False)
            self.subscribed.append(name)

    def destroy_node(self) -> None:
        self._takers.destroy()
        super().destroy_node()

    def _taker(self, name: str, bridge_state: bool) -> Any:
        def take(data: bytes, info: dict[str, int]) -> None:
            now = time.time_ns()
            recv = info.get('received_timestamp') or now
            msg = Message(name, recv, info.get('source_timestamp') or recv,
                          info.get('publication_sequence_number', 0) % (1 << 32), data)
            self.out.put(('msg', msg))
            if bridge_state:
                self._on_bridge_state(msg)
        return take

    def _on_bridge_state(self, msg: Message) -> None:
        try:
            doc = json.loads(deserialize_message(msg.data, String).data)
        except (ValueError, TypeError):
            return
        state = str(doc.get('state', ''))
        if state == 'fault' and self._bridge_state != 'fault':
            self.out.put(('fault', msg.log_time, str(doc.get('reason', '')) or 'fault'))
        self._bridge_state = state


def _type_of(type_name: str) -> Any:
    pkg, _, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


class FoxgloveLive:
    """A foxglove-sdk WebSocket server on 127.0.0.1:port with one channel per recorded topic."""

    def __init__(self, port: int):
        import foxglove

        self._fg = foxglove
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name='fivebar_packing', host='127.0.0.1', port=port, context=self.context)
        self.port = self.server.port
        self.channels: dict[str, Any] = {}

    def add_topic(self, spec: TopicSpec) -> None:
        schema = self._fg.Schema(name=spec.type, encoding='ros2msg', data=spec.definition.encode())
        self.channels[spec.name] = self._fg.Channel(spec.name, schema=schema, message_encoding='cdr',
                                                    context=self.context)

    def log(self, msg: Message) -> None:
        ch = self.channels.get(msg.topic)
        if ch is not None:
            ch.log(msg.data, log_time=msg.log_time)

    def close(self) -> None:
        self.server.stop()


class WriterThread(threading.Thread):
    """All file work, off the executor: topics, messages and faults from the queue, a tick each 0.1 s."""

    def __init__(self, q: queue.SimpleQueue[Any], recording: Recording, fox: FoxgloveLive | None):
        super().__init__(name='fivebar-record-writer', daemon=True)
        self.q, self.recording, self.fox = q, recording, fox
        self.stop = threading.Event()
        self.error: BaseException | None = None
        self.faults: list[str] = []

    def run(self) -> None:
        try:
            while True:
                try:
                    item = self.q.get(timeout=0.1)
                except queue.Empty:
                    item = None
                    if self.stop.is_set():
                        break
                if item is not None:
                    self._handle(item)
                self.recording.tick(time.time_ns())
            self.recording.close()
        except BaseException as exc:  # a full disk above all: main() reports it
            self.error = exc
            self.recording.close_after_error()

    def _handle(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        if kind == 'msg':
            self.recording.handle(item[1])
        elif kind == 'topic':
            _, name, type_name, offers, hash_str = item
            spec = topic_spec(name, type_name, offers, hash_str)
            self.recording.add_topic(spec)
            if self.fox is not None:
                self.fox.add_topic(spec)
        elif kind == 'fault':
            _, t, reason = item
            self.recording.fault(t, reason)
            self.faults.append(reason)


_STOP = threading.Event()


def _request_stop(signum: int, frame: Any) -> None:
    _STOP.set()


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='fivebar-record', description=__doc__.split('\n\n')[0],
                                 epilog='Arguments from --ros-args on go to its ROS node.')
    ap.add_argument('output', nargs='?', type=Path, help='the recording, FILE.mcap (none: only --fault-dir)')
    ap.add_argument('--overwrite', action='store_true', help='replace OUTPUT if it exists (refused otherwise)')
    ap.add_argument('--repair', action='store_true',
                    help='no recording: index OUTPUT, a recording cut short (SIGKILL, power cut), in place')
    ap.add_argument('--fault-dir', type=Path, help='keep the minute before and after each bridge fault here')
    ap.add_argument('--fault-before-s', type=float, default=60.0, help='fault files: seconds before the fault')
    ap.add_argument('--fault-after-s', type=float, default=60.0, help='fault files: seconds after the fault')
    ap.add_argument('--setpoints', choices=('decimated', 'whole', 'off'), default='decimated',
                    help='the setpoint stream: at --setpoints-hz (default), every message, or not at all')
    ap.add_argument('--setpoints-hz', type=float, default=50.0, help='rate of the decimated setpoint stream')
    ap.add_argument('--split-size', type=float, default=0.0, metavar='MB',
                    help='start a new file (x_0.mcap, x_1.mcap, ...) at this size; 0: never')
    ap.add_argument('--split-duration', type=float, default=0.0, metavar='S',
                    help='start a new file after this many seconds; 0: never')
    ap.add_argument('--compression', choices=tuple(COMPRESSION), default='zstd', help='chunk compression')
    ap.add_argument('--foxglove', type=int, metavar='PORT', help='serve the topics live to Foxglove on 127.0.0.1:PORT')
    ap.add_argument('--namespace', default='/fivebar', help='the cell to record (default /fivebar)')
    ap.add_argument('--duration', type=float, default=0.0, help='stop after this many seconds (0: until Ctrl-C)')
    return ap


def main(argv: list[str] | None = None) -> int:
    raw = sys.argv[1:] if argv is None else argv
    i = raw.index('--ros-args') if '--ros-args' in raw else len(raw)
    ap = _parser()
    args = ap.parse_args(raw[:i])
    if args.repair:
        if args.output is None:
            ap.error('--repair needs the file to repair')
        try:
            n = repair(args.output)
        except (OSError, ValueError) as exc:
            print(f'fivebar-record: {exc}', file=sys.stderr)
            return 2
        print(f'fivebar-record: {args.output} repaired: {n} messages, indexed', flush=True)
        return 0
    if args.output is None and args.fault_dir is None:
        ap.error('give an output file, --fault-dir, or both')
    try:
        args.namespace = cell_namespace(args.namespace)
    except ValueError as exc:
        ap.error(str(exc))
    for opt in ('fault_before_s', 'fault_after_s', 'split_size', 'split_duration', 'duration'):
        if getattr(args, opt) < 0:
            ap.error(f'--{opt.replace("_", "-")} must be 0 or more')
    if not 0 < args.setpoints_hz <= 10000:
        ap.error('--setpoints-hz must be in (0, 10000]')
    if args.foxglove is not None and not 0 <= args.foxglove <= 65535:
        ap.error('--foxglove PORT must be 0..65535 (0: any free port)')
    if args.output is not None and args.output.is_dir():
        ap.error(f'{args.output} is a folder: give a file name, FILE.mcap')
    # A full disk or a file-size limit: an error to report (EFBIG), not a signal that kills
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    signal.signal(signal.SIGINT, _request_stop)
    signal.signal(signal.SIGTERM, _request_stop)

    writer = fox = None
    try:
        if args.output is not None:
            writer = RotatingWriter(args.output, args.compression, args.overwrite,
                                    int(args.split_size * 1e6), args.split_duration)
        ring = FaultRing(args.fault_dir, args.fault_before_s, args.fault_after_s, args.compression,
                         on_closed=lambda p, f: print(f'fivebar-record: fault file {p} ({len(f)} fault(s))',
                                                      flush=True)) if args.fault_dir else None
        if args.foxglove is not None:
            fox = FoxgloveLive(args.foxglove)
            print(f'fivebar-record: Foxglove server on ws://127.0.0.1:{fox.port} (open it in Foxglove: '
                  f'{fox.server.app_url()}, layout config/foxglove_layout.json)', flush=True)
    except RecordingExistsError as exc:
        print(f'fivebar-record: {exc}', file=sys.stderr)
        return 2
    except (OSError, RuntimeError) as exc:  # an unwritable folder, a port in use
        print(f'fivebar-record: {exc}', file=sys.stderr)
        if writer is not None:
            writer.close()
        return 2
    topics = [(t, ty) for t, ty in TOPICS if not (t == SETPOINTS and args.setpoints == 'off')]
    decimate = {full_name(args.namespace, SETPOINTS): 1.0 / args.setpoints_hz} if args.setpoints == 'decimated' else {}
    # Decimated at up to trajectory_node's decimated copy's rate: from that copy (the same
    # messages), so that this process takes no motor-rate stream.
    sources = {SETPOINTS: DECIMATED} if args.setpoints == 'decimated' and args.setpoints_hz <= DECIMATED_HZ else {}
    recording = Recording(writer, ring, 1.0, decimate, also=fox.log if fox is not None else None)
    q: queue.SimpleQueue[Any] = queue.SimpleQueue()
    thread = WriterThread(q, recording, fox)
    this_host_only()  # as every process of the cell: DDS on this machine only unless the environment opens it
    ctx = Context()
    rclpy.init(args=['fivebar_record', *raw[i:]], context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    node = Recorder(ctx, args.namespace, topics, q, sources)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    thread.start()
    print(f'fivebar-record: recording {args.namespace} to {args.output or "-"}'
          f'{f", faults to {args.fault_dir}" if args.fault_dir else ""} (setpoints {args.setpoints})', flush=True)
    end = time.monotonic() + args.duration if args.duration else None
    try:
        while not _STOP.is_set() and thread.is_alive() and (end is None or time.monotonic() < end):
            spin_once(ex, node, 0.2)  # the discovery timer only: the topics have their own thread
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        thread.stop.set()
        thread.join(30.0)
        if fox is not None:
            fox.close()
    missing = sorted(node.pending)
    if thread.error is not None:
        kind = 'disk full' if isinstance(thread.error, RecordingFullError) else 'failed'
        print(f'fivebar-record: {kind}: {thread.error}', file=sys.stderr, flush=True)
        return 1
    files = writer.paths if writer is not None else []
    print(f'fivebar-record: done: {recording.kept} messages kept ({recording.dropped} setpoints decimated away) '
          f'in {", ".join(map(str, files)) or "no continuous file"}; '
          f'{len(thread.faults)} fault(s), fault files: {", ".join(map(str, ring.written)) if ring else "-"}; '
          f'never published: {", ".join(missing) or "none"}', flush=True)
    return 0


if __name__ == '__main__':
    os.environ.setdefault('PYTHONUNBUFFERED', '1')
    sys.exit(main())
