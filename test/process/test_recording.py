"""fivebar-record from outside (issue 17's done list, items 1, 2 and the recorder's refusals of 7).

One simulated cell run of `packing_cell --cycles 3 --record x.mcap` carries three recorders: its
own (read back with mcap, mcap-ros2-support and rosbags), one killed with SIGKILL mid-run, and one
under a file-size limit (a full disk as the kernel reports it, EFBIG). A second run injects a
drive fault and reads its fault file. Deadlines are for a hang; rates are judged from the
publishers' own stamps, which a loaded host cannot change.
"""

import base64
import json
import os
import re
import resource
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, SeekingReader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from std_msgs.msg import String
from std_srvs.srv import SetBool

from ..support.domains import process_domain
from ..support.rclpy_harness import outside_client, spin_for, stop_process

BIN = Path(sys.executable).parent
RECORD = [sys.executable, '-m', 'fivebar_packing.cli.record']
LATCHED = {'/fivebar/mechanism', '/fivebar/crank_profile', '/fivebar/suction', '/fivebar/can_bridge/state'}
FSIZE_LIMIT = 300_000  # bytes: the "disk" of the full-disk recorder


def _env(offset):
    return dict(os.environ, ROS_DOMAIN_ID=process_domain(offset), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')


def _cell(tmp_path, *extra, cycles=3):
    return [str(BIN / 'packing_cell'), '--cycles', str(cycles), '--plain', '--http', 'off', '--log-dir',
            str(tmp_path / 'logs'), *extra,
            '--ros-args', '-p', f'state_dir:={tmp_path / "state"}']


def _logs(tmp_path, out=''):
    parts = [out[-1500:]]
    for log in sorted((tmp_path / 'logs').glob('*.log')):
        parts.append(f'--- {log.name}: ' + log.read_text(errors='replace')[-800:])
    return '\n'.join(parts)


def _decoded(path, seeking=True):
    """[(topic, log_time, publish_time, message)] in file order."""
    with open(path, 'rb') as f:
        r = (SeekingReader if seeking else NonSeekingReader)(f, decoder_factories=[DecoderFactory()])
        return [(ch.topic, m.log_time, m.publish_time, d) for _, ch, m, d in r.iter_decoded_messages(
            log_time_order=False)]


def _streamed(path):
    """What a streaming reader gets out of a file cut short (no footer): all up to the cut."""
    got = []
    with open(path, 'rb') as f:
        try:
            for _, ch, m, d in NonSeekingReader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                    log_time_order=False):
                got.append((ch.topic, m.log_time, d))
        except McapError:
            pass
    return got


class _WebSocket:
    """A bare WebSocket client (RFC 6455) for the Foxglove server: text and binary frames."""

    def __init__(self, port, protocol='foxglove.sdk.v1'):
        self.sock = socket.create_connection(('127.0.0.1', port), timeout=10)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f'GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n'
                           f'Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n'
                           f'Sec-WebSocket-Protocol: {protocol}\r\n\r\n').encode())
        self.buf = b''
        while b'\r\n\r\n' not in self.buf:
            self.buf += self.sock.recv(4096)
        head, self.buf = self.buf.split(b'\r\n\r\n', 1)
        assert head.startswith(b'HTTP/1.1 101'), head

    def _need(self, n):
        while len(self.buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise EOFError('the server closed the connection')
            self.buf += chunk

    def recv(self):
        """(opcode, payload) of the next frame (the server's are unmasked)."""
        self._need(2)
        op, n = self.buf[0] & 0x0F, self.buf[1] & 0x7F
        head = 2 + {126: 2, 127: 8}.get(n, 0)
        self._need(head)
        if n >= 126:
            n = int.from_bytes(self.buf[2:head], 'big')
        self._need(head + n)
        payload, self.buf = self.buf[head:head + n], self.buf[head + n:]
        return op, payload

    def send_json(self, doc):
        data, mask = json.dumps(doc).encode(), os.urandom(4)
        assert len(data) < 126
        self.sock.sendall(bytes([0x81, 0x80 | len(data)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))


def _listening_on_loopback_only(port):
    """Every listening TCP socket on port is bound to 127.0.0.1 (/proc/net/tcp, tcp6)."""
    binds = []
    for table in ('/proc/net/tcp', '/proc/net/tcp6'):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(':')
            if int(p, 16) == port and state == '0A':
                binds.append(addr)
    return binds and all(a == '0100007F' for a in binds), binds


def _limit_file_size():
    resource.setrlimit(resource.RLIMIT_FSIZE, (FSIZE_LIMIT, FSIZE_LIMIT))


def test_an_existing_output_is_refused_unless_overwrite(tmp_path):
    out = tmp_path / 'x.mcap'
    out.write_bytes(b'an earlier recording')
    p = subprocess.run([*RECORD, str(out)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and f'{out} exists (overwrite it with --overwrite)' in p.stderr, p.stderr
    p = subprocess.run(_cell(tmp_path, '--record', str(out)), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and 'exists' in p.stderr, p.stderr
    assert out.read_bytes() == b'an earlier recording'
    p = subprocess.run([*RECORD], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and 'give an output file, --fault-dir, or both' in p.stderr


@pytest.mark.slow
def test_recording_of_three_cycles_reads_back_and_survives_sigkill_and_a_full_disk(tmp_path):
    env = _env(20)
    x, killed, full = tmp_path / 'x.mcap', tmp_path / 'killed.mcap', tmp_path / 'full.mcap'
    cell_out = tmp_path / 'cell.out'
    with cell_out.open('w') as f:
        cell = subprocess.Popen(_cell(tmp_path, '--record', str(x)), env=env, stdout=f, stderr=subprocess.STDOUT,
                                text=True, start_new_session=True)
    victim = subprocess.Popen([*RECORD, str(killed), '--setpoints', 'off', '--compression', 'none'], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    filler = subprocess.Popen([*RECORD, str(full), '--setpoints', 'whole', '--compression', 'none'], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                              preexec_fn=_limit_file_size)
    try:
        # the victim: killed once it has flushed some seconds of joint states. Its first flush
        # with the latched topics is over 60 kB (the crank profile), and packing_cell starts the
        # bridge only once the profile is out: so 30 kB more after that (joint states, 125 Hz)
        def size() -> int:
            return killed.stat().st_size if killed.exists() else 0
        end = time.monotonic() + 180
        while time.monotonic() < end and size() <= 60_000:
            time.sleep(0.2)
        first = size()
        while time.monotonic() < end and size() <= first + 30_000:
            time.sleep(0.2)
        assert size() > first + 30_000, _logs(tmp_path, cell_out.read_text())
        time.sleep(2.5)
        t_kill = time.time_ns()
        victim.send_signal(signal.SIGKILL)
        victim.wait(10)
        # the full disk ends the filler, with a clear message and exit code 1
        out, err = filler.communicate(timeout=180)
        assert filler.returncode == 1, (out, err)
        assert 'fivebar-record: disk full: File too large writing' in err and 'the recording ends here' in err, err
        cell.wait(timeout=300)
    finally:
        for p in (cell, victim, filler):
            stop_process(p, timeout=30.0)
    text = cell_out.read_text()
    last = text.strip().splitlines()[-1]
    # the nodes' own exit codes are test_packing_cell's; here the recorder's, stopped last
    assert last.startswith('packing_cell: done after 3 cycles, 6 packages placed'), _logs(tmp_path, text)
    assert "'recorder': 0}" in last, last

    # 1. the cell's own recording: mcap reads and decodes it, every place event, the counters
    msgs = _decoded(x)
    by_topic = {}
    for topic, t, pub, m in msgs:
        by_topic.setdefault(topic, []).append((t, pub, m))
    assert set(by_topic) >= {'/fivebar/joint_states', '/fivebar/cycle_event', '/fivebar/suction',
                             '/fivebar/cycle_state', '/fivebar/can_bridge/state', '/diagnostics',
                             '/fivebar/mechanism', '/fivebar/crank_profile', '/fivebar/joint_trajectory'}, set(by_topic)
    events = [m.data for _, _, m in by_topic['/fivebar/cycle_event']]
    places = [e for e in events if e.startswith('place')]
    assert len(places) == 6, events  # every place of the cell's 6, each once
    if ' 0 stream-stall recoveries' in last:  # a recovered stall restarts the cycle at P -> M
        assert places == ['place:M', 'place:N'] * 3, events
    assert all(events[i - 1] == 'pick:P' for i, e in enumerate(events) if e.startswith('place')), events
    states = [json.loads(m.data) for _, _, m in by_topic['/fivebar/cycle_state']]
    assert (states[-1]['packages_placed'], states[-1]['cycles']) == (6, 3), states[-1]
    # joint states at their rate: the bridge's own stamps, 125 Hz (joint_states_rate_hz), none decimated
    stamps = np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
                       for _, _, m in by_topic['/fivebar/joint_states']])
    assert abs(np.median(np.diff(stamps)) - 1 / 125) < 1e-3, np.median(np.diff(stamps))
    # the setpoint stream decimated to 50 Hz by default (500 Hz published)
    sp = np.array([t for t, _, _ in by_topic['/fivebar/joint_trajectory']]) * 1e-9
    assert 100 < len(sp) <= 50 * (sp[-1] - sp[0]) + 2, (len(sp), sp[-1] - sp[0])
    # taken from trajectory_node's decimated copy (100 Hz), not the 500 Hz stream: every stamp on its 10 ms grid
    stamped = np.array([m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
                        for _, _, m in by_topic['/fivebar/joint_trajectory']])
    steps = np.diff(stamped) / 10_000_000
    assert np.allclose(steps, np.round(steps), atol=1e-4) and steps.min() >= 1, steps
    # rosbag2's conventions as read by rosbags, an independent rosbag2 reader
    ts = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([x], default_typestore=ts) as ar:
        conns = {c.topic: c for c in ar.connections}
        assert {t: c.msgcount for t, c in conns.items()} == {t: len(v) for t, v in by_topic.items()}
        for t in LATCHED:
            assert conns[t].ext.offered_qos_profiles[0].durability.name == 'TRANSIENT_LOCAL', t
        assert conns['/fivebar/joint_states'].ext.offered_qos_profiles[0].durability.name == 'VOLATILE'
        got = [ar.deserialize(raw, c.msgtype).data for c, _, raw in ar.messages([conns['/fivebar/cycle_event']])]
        assert got == events
    with open(x, 'rb') as f:
        summary = SeekingReader(f).get_summary()
    for ch in summary.channels.values():
        assert ch.metadata['topic_type_hash'] == ts.hash_rihs01(summary.schemas[ch.schema_id].name), ch.topic
    assert summary.statistics.message_count == len(msgs)

    # 2. the SIGKILLed recording: no footer, but everything up to its last flush streams out
    with open(killed, 'rb') as f, pytest.raises(McapError):
        SeekingReader(f).get_summary()
    cut = _streamed(killed)
    assert len(cut) > 200 and '/fivebar/joint_trajectory' not in {t for t, _, _ in cut}
    lost_s = (t_kill - max(t for _, t, _ in cut)) / 1e9
    assert lost_s < 2.5, f'the last {lost_s:.2f} s before the SIGKILL are lost (the recorder flushes every 1 s)'
    # and repaired in place: then rosbags reads it as a whole rosbag2 file
    p = subprocess.run([*RECORD, '--repair', str(killed)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and f'{len(cut)} messages, indexed' in p.stdout, (p.stdout, p.stderr)
    with AnyReader([killed], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as ar:
        assert sum(c.msgcount for c in ar.connections) == len(cut)

    # 3. the full disk: the file is within the limit and holds what the message says, indexed
    # where the index fitted in the space the torn chunk gave back (test_recording.py in pure/
    # makes each case happen), else for a streaming reader
    kept = int(re.search(r'keeps (\d+) messages', err).group(1))
    assert full.stat().st_size <= FSIZE_LIMIT and kept > 0
    assert len(_decoded(full) if 'indexed: any MCAP reader' in err else _streamed(full)) == kept, err


def _foxglove_serves_the_cell(log):
    """The recorder's Foxglove server: on loopback only, the topics advertised as ros2msg/cdr, and
    live joint states to a subscriber."""
    port = int(re.search(r'Foxglove server on ws://127\.0\.0\.1:(\d+)', log.read_text()).group(1))
    ok, binds = _listening_on_loopback_only(port)
    assert ok, binds
    ws = _WebSocket(port)
    channels, deadline = {}, time.monotonic() + 30
    while '/fivebar/joint_states' not in channels and time.monotonic() < deadline:
        op, payload = ws.recv()
        if op == 1:
            doc = json.loads(payload)
            if doc['op'] == 'advertise':
                channels.update({c['topic']: c for c in doc['channels']})
    js = channels['/fivebar/joint_states']
    assert (js['encoding'], js['schemaEncoding'], js['schemaName']) == ('cdr', 'ros2msg', 'sensor_msgs/msg/JointState')
    ws.send_json({'op': 'subscribe', 'subscriptions': [{'id': 7, 'channelId': js['id']}]})
    while True:  # binary frames: opcode 1 = message data, then the subscription id
        op, payload = ws.recv()
        if op == 2 and payload[0] == 1 and int.from_bytes(payload[1:5], 'little') == 7:
            break
    ws.sock.close()


@pytest.mark.slow
def test_a_drive_fault_leaves_a_fault_recording_with_its_diagnostics_and_what_came_before(tmp_path):
    env = _env(40)
    faults = tmp_path / 'faults'
    cell_out = tmp_path / 'cell.out'
    with outside_client(env['ROS_DOMAIN_ID']) as (node, ex):
        events = []
        node.create_subscription(String, '/fivebar/cycle_event', lambda m: events.append(m.data), 50)
        with cell_out.open('w') as f:  # no continuous recording: the fault ring alone
            cell = subprocess.Popen(_cell(tmp_path, '--fault-dir', str(faults), '--record-args',
                                          '--fault-before-s 20 --fault-after-s 3 --foxglove 0', cycles=0),
                                    env=env, stdout=f, stderr=subprocess.STDOUT, text=True, start_new_session=True)
        try:
            assert spin_for(ex, 180.0, lambda: len(events) >= 2), _logs(tmp_path, cell_out.read_text())
            _foxglove_serves_the_cell(tmp_path / 'logs' / 'recorder.log')
            fault = node.create_client(SetBool, '/fivebar/sim/crank_fe/fault')
            assert fault.wait_for_service(timeout_sec=30.0)
            t_call = time.time_ns()
            fut = fault.call_async(SetBool.Request(data=True))
            assert spin_for(ex, 30.0, fut.done) and fut.result().success

            def closed():
                return any(os.path.getsize(p) > 0 and 'fault file' in (tmp_path / 'logs' / 'recorder.log').read_text()
                           for p in faults.glob('fault-*.mcap'))
            assert spin_for(ex, 60.0, closed), _logs(tmp_path, cell_out.read_text())
        finally:
            stop_process(cell, timeout=30.0)
    last = cell_out.read_text().strip().splitlines()[-1]
    assert last.startswith('packing_cell: interrupted after') and "'recorder': 0}" in last, \
        _logs(tmp_path, cell_out.read_text())
    files = sorted(faults.glob('fault-*.mcap'))
    assert len(files) == 1 and 'crank-fe' in files[0].name, files
    msgs = _decoded(files[0])
    with open(files[0], 'rb') as f:
        meta = [m.metadata for m in SeekingReader(f).iter_metadata() if m.name == 'fivebar_fault']
    assert len(meta) == 1 and 'crank_fe' in meta[0]['reason'], meta
    t_fault = int(meta[0]['time_ns'])
    assert t_call <= t_fault
    # the joint states of the seconds before the fault, and the window's end 3 s after it
    before = [t for topic, t, _, _ in msgs if topic == '/fivebar/joint_states' and t < t_fault]
    assert len(before) > 100 and (t_fault - min(before)) / 1e9 > 1.0, len(before)  # all since the bridge came up
    assert max(t for _, t, _, _ in msgs) <= t_fault + 3 * 10**9
    # the fault's diagnostics: the bus status at ERROR naming the drive (a byte, decoded as an int),
    # and the bridge state
    diag = [st for topic, t, _, m in msgs if topic == '/diagnostics' and t >= t_fault for st in m.status]
    assert any(st.level == DiagnosticStatus.ERROR[0] and 'crank_fe' in st.message for st in diag), \
        [(st.level, st.message) for st in diag[:4]]
    bridge = [json.loads(m.data) for topic, _, _, m in msgs if topic == '/fivebar/can_bridge/state']
    assert bridge[-1]['state'] == 'fault' and 'crank_fe' in bridge[-1]['reason'], bridge[-1]
    # the mechanism in force, latched long before the window
    assert any(topic == '/fivebar/mechanism' for topic, _, _, _ in msgs)
