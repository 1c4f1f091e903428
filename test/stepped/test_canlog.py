"""The candump log the core writes itself (native/canlog.hpp, Core.open_log): byte for byte the
lines python-can's CanutilsLogWriter writes for the same frames, read back whole by python-can's
reader and by can-utils' log2asc; the lost-frames note; bad paths refused, naming them. The core
is stepped on a ScriptedBus (flush at chosen times): no loop thread."""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fivebar_packing._motor_core as mc
from fivebar_packing._motor_core.testing import LOG_RING_SIZE, ScriptedBus
from fivebar_packing.drives.bridge import BridgeConfig, BridgeState, BringUpError, CanBridge, SimSpec, SteppedClock
from fivebar_packing.drives.corebus import message
from fivebar_packing.drives.setpoints import JointCalibration

EDS = Path(__file__).resolve().parents[2] / 'config' / 'hybrid_servo.eds'
WALL = 1734430000.123456789  # a wall-clock offset with more digits than a double keeps


@dataclass(frozen=True)
class Sent:
    """A frame through the core: received (pushed on the bus) or sent (queued by Python)."""

    id: int
    data: bytes
    flags: int  # FLAG_EXTENDED, FLAG_RTR, FLAG_ERROR (received only)
    tx: bool


Logged = tuple[int, int, int, bytes]  # (t_ns, id, flags, data), as the core's log ring holds a frame


def run_frames(core: mc.Core, bus: ScriptedBus, batches: list[tuple[int, list[Sent]]]) -> list[Logged]:
    """Each batch's frames through the core at its time; the (t_ns, id, flags, data) the log ring
    gets, in its order (a flush sends the queued frames first, then reads the bus)."""
    expected = []
    for t_ns, frames in batches:
        for f in frames:
            if f.tx:
                assert core.send_frame(f.id, f.data, f.flags)
            else:
                bus.push_rx(f.id, f.data, f.flags)
        core.flush(t_ns)
        expected += [(t_ns, f.id, f.flags | mc.FLAG_TX, f.data) for f in frames if f.tx]
        expected += [(t_ns, f.id, f.flags, f.data) for f in frames if not f.tx]
    return expected


def python_can_lines(frames: list[Logged], wall: float, channel: str) -> str:
    """What the Python writer (python-can's CanutilsLogWriter) wrote for these frames."""
    out = io.StringIO()
    writer = can.io.CanutilsLogWriter(out)
    for f in frames:
        writer.on_message_received(message(f, wall, channel))
    return out.getvalue()


def assert_read_back(path: str, frames: list[Logged]) -> None:
    """python-can's reader finds every frame, in order, with its id, data and flags."""
    got = list(can.LogReader(path))
    assert len(got) == len(frames)
    for m, (_, can_id, flags, data) in zip(got, frames, strict=True):
        assert m.is_error_frame == bool(flags & mc.FLAG_ERROR)
        if m.is_error_frame:
            continue  # candump writes an error frame's class, not its id
        assert (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_rx) == (
            can_id, bool(flags & mc.FLAG_EXTENDED), bool(flags & mc.FLAG_RTR), not flags & mc.FLAG_TX)
        assert bytes(m.data) == (b'' if flags & mc.FLAG_RTR else data)


def new_core() -> tuple[mc.Core, ScriptedBus]:
    bus = ScriptedBus()
    return mc.Core(bus, mc.Config()), bus


# A mix of every kind of frame the log carries.
MIX = [Sent(0x601, bytes([0x40, 0x41, 0x60, 0, 0, 0, 0, 0]), 0, True), Sent(0x000, b'\x81\x01', 0, True),
       Sent(0x581, bytes([0x4B, 0x41, 0x60, 0, 0x40, 0x02, 0, 0]), 0, False), Sent(0x080, b'', 0, True),
       Sent(0x1ABCDE01, b'\x01\x02\x03', mc.FLAG_EXTENDED, False), Sent(0x1F, b'\xff', mc.FLAG_EXTENDED, True),
       Sent(0x723, b'', mc.FLAG_RTR, False), Sent(0x724, b'', mc.FLAG_RTR, True),
       Sent(0x004, bytes(8), mc.FLAG_ERROR, False), Sent(0x701, b'\x05', 0, False)]
BATCHES = [(1_000_000_000 + k * 2_000_000, MIX[k % 3:k % 3 + 4]) for k in range(30)]


def test_the_log_is_python_cans_lines_byte_for_byte_and_reads_back_whole(tmp_path):
    core, bus = new_core()
    path = str(tmp_path / 'can.log')
    core.open_log(path, WALL, 'fivebar', 0.0)
    frames = run_frames(core, bus, BATCHES)
    core.close_log()
    text = Path(path).read_text()
    assert text == python_can_lines(frames, WALL, 'fivebar')
    assert text.splitlines()[:4] == ['(1734430001.123457) fivebar 601#4041600000000000 T',  # sent first
                                     '(1734430001.123457) fivebar 000#8101 T',
                                     '(1734430001.123457) fivebar 080# T',
                                     '(1734430001.123457) fivebar 581#4B41600040020000 R']
    assert_read_back(path, frames)
    assert not Path(path + '.lost').exists()


@settings(max_examples=60, deadline=None, derandomize=True)
@given(wall=st.floats(0.0, 2e9), channel=st.sampled_from(['can0', '0', 'fivebar', 'vcan12']),
       batches=st.lists(st.tuples(
           st.integers(-5_000_000, 50_000_000),  # a step back in time too: python-can's first-stamp rule
           st.lists(st.one_of(
               st.builds(Sent, st.integers(0, 0x7FF), st.binary(max_size=8), st.sampled_from([0, mc.FLAG_RTR]),
                         st.booleans()),
               st.builds(Sent, st.integers(0, 0x1FFFFFFF), st.binary(max_size=8),
                         st.sampled_from([mc.FLAG_EXTENDED, mc.FLAG_EXTENDED | mc.FLAG_RTR]), st.booleans()),
               st.builds(Sent, st.integers(0, 0x1FFFFFFF), st.binary(max_size=8), st.just(mc.FLAG_ERROR),
                         st.just(False))), max_size=12)), min_size=1, max_size=8))
def test_any_frames_are_written_as_python_can_writes_them(wall, channel, batches):
    core, bus = new_core()
    t, timed = 10_000_000_000, []
    for dt, frames in batches:
        t += dt
        timed.append((t, frames))
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, 'can.log')
        core.open_log(path, wall, channel, 0.0)
        frames = run_frames(core, bus, timed)
        core.close_log()
        assert Path(path).read_text() == python_can_lines(frames, wall, channel)
        if frames:
            assert_read_back(path, frames)


def test_log2asc_reads_the_log_whole(tmp_path):
    log2asc = shutil.which('log2asc')
    if log2asc is None:
        pytest.skip("can-utils' log2asc is not installed (apt-get install can-utils; scripts/test installs it)")
    core, bus = new_core()
    path = str(tmp_path / 'can.log')
    core.open_log(path, WALL, 'can0', 0.0)
    frames = run_frames(core, bus, BATCHES)
    core.close_log()
    out = subprocess.run([log2asc, '-I', path, 'can0'], capture_output=True, text=True, timeout=60, check=True).stdout
    rows = [ln.split() for ln in out.splitlines() if ln.startswith(' ')]  # the frames (the header is flush left)
    assert len(rows) == len(frames)
    t0 = frames[0][0]
    for row, (t_ns, can_id, flags, data) in zip(rows, frames, strict=True):
        assert abs(float(row[0]) - (t_ns - t0) * 1e-9) < 2e-6 and row[1] == '1'
        if flags & mc.FLAG_ERROR:
            assert row[2:] == ['ErrorFrame']
            continue
        assert row[2] == f'{can_id:X}' + ('x' if flags & mc.FLAG_EXTENDED else '')
        assert row[3] == ('Tx' if flags & mc.FLAG_TX else 'Rx')
        if flags & mc.FLAG_RTR:
            assert row[4] == 'r'
        else:
            assert row[4:] == ['d', str(len(data)), *(f'{b:02X}' for b in data)]


def test_a_full_ring_is_noted_beside_the_log_in_its_time_base(tmp_path):
    core, bus = new_core()
    path = str(tmp_path / 'can.log')
    core.open_log(path, WALL, 'can0', 0.0)
    for i in range(LOG_RING_SIZE + 10):
        bus.push_rx(0x7E0, i.to_bytes(4, 'little'))
    core.flush(2_000_000_000)
    assert core.snapshot(False).log_dropped == 10
    core.flush_log()
    lines = Path(path).read_text().splitlines()
    assert len(lines) == LOG_RING_SIZE  # the oldest kept, every one
    assert lines[-1] == f'({2.0 + WALL:f}) can0 7E0#{(LOG_RING_SIZE - 1).to_bytes(4, "little").hex().upper()} R'
    note = Path(path + '.lost')
    assert note.read_text() == f'{2.0 + WALL:.6f} fivebar motor core: 10 frames lost from this log (ring full)\n'
    for _ in range(LOG_RING_SIZE + 5):  # a second overflow: noted with its own count
        bus.push_rx(0x7E1, b'')
    core.flush(3_000_000_000)
    core.close_log()
    assert note.read_text().splitlines()[1] == f'{3.0 + WALL:.6f} fivebar motor core: 5 frames lost from this log ' \
                                               '(ring full)'
    assert len(Path(path).read_text().splitlines()) == 2 * LOG_RING_SIZE


def test_close_writes_every_frame_the_writer_thread_had_not_drained(tmp_path):
    core, bus = new_core()
    path = str(tmp_path / 'can.log')
    core.open_log(path, WALL, 'can0', 10.0)  # its thread would drain in 10 s: close must not wait for it
    frames = run_frames(core, bus, BATCHES)
    core.close_log()
    assert Path(path).read_text() == python_can_lines(frames, WALL, 'can0')
    core.close_log()  # closed already: nothing to do


def test_the_writer_thread_drains_the_ring_on_its_own(tmp_path):
    core, bus = new_core()
    path = tmp_path / 'can.log'
    core.open_log(str(path), WALL, 'can0', 0.01)
    frames = run_frames(core, bus, BATCHES)
    want = python_can_lines(frames, WALL, 'can0')
    deadline = time.monotonic() + 30.0  # only a hang fails
    while path.read_text() != want:
        assert time.monotonic() < deadline, 'the writer thread wrote nothing within 30 s'
        time.sleep(0.01)
    core.close_log()
    assert path.read_text() == want


def test_bad_arguments_are_refused_naming_the_problem(tmp_path):
    core, _ = new_core()
    missing = str(tmp_path / 'no' / 'such' / 'dir' / 'can.log')
    with pytest.raises(FileNotFoundError) as exc:
        core.open_log(missing, 0.0, 'can0', 0.0)
    assert exc.value.filename == missing and missing in str(exc.value)
    with pytest.raises(IsADirectoryError):
        core.open_log(str(tmp_path), 0.0, 'can0', 0.0)
    for channel in ('', 'can 0', 'x' * 65):
        with pytest.raises(ValueError, match="channel name"):
            core.open_log(str(tmp_path / 'a.log'), 0.0, channel, 0.0)
    with pytest.raises(ValueError, match='wall_offset_s'):
        core.open_log(str(tmp_path / 'a.log'), float('nan'), 'can0', 0.0)
    with pytest.raises(ValueError, match='drain_s'):
        core.open_log(str(tmp_path / 'a.log'), 0.0, 'can0', -1.0)
    core.open_log(str(tmp_path / 'a.log'), 0.0, 'can0', 0.0)
    with pytest.raises(RuntimeError, match=r'open already: .*a\.log'):
        core.open_log(str(tmp_path / 'b.log'), 0.0, 'can0', 0.0)
    core.close_log()


# ---- the bridge: which writer, and a bad can_log_file at bring-up ------------------------------------
JOINTS = (JointCalibration('crank_ab', 1, counts_per_rev=10000), JointCalibration('crank_fe', 2, counts_per_rev=4096))


def bridge(log: str) -> CanBridge:
    return CanBridge(BridgeConfig(joints=JOINTS, eds=EDS, can_log_file=log), SimSpec(), clock=SteppedClock())


@pytest.mark.parametrize('name, why', [
    ('afile/can.log', 'File exists|Not a directory'),  # its folder would be a file
    ('adir.log', 'Is a directory'),
    ('can.xyz', 'No write support for unknown log format ".xyz"'),  # python-can's refusal, as before
])
def test_a_bad_can_log_file_fails_the_bring_up_naming_it(tmp_path, name, why):
    (tmp_path / 'afile').write_text('')
    (tmp_path / 'adir.log').mkdir()
    path = str(tmp_path / name)
    b = bridge(path)
    with pytest.raises(BringUpError, match=f"^bring-up failed: can_log_file '{path}': .*({why})"):
        b.open()
    assert b.state == BridgeState.CLOSED and b._network is None


@pytest.mark.parametrize('name, native', [('can.log', True), ('CAN.LOG', True), ('can.asc', False),
                                          ('can.blf', False), ('can.log.gz', False)])
def test_the_native_writer_takes_candump_logs_and_python_can_the_rest(tmp_path, name, native):
    b = bridge(str(tmp_path / name))
    b.open()
    assert b._log is not None and b._log.native == native
    b.step(50)
    b.close()
    frames = b.snapshot(False)['frames']
    assert sum(1 for _ in can.LogReader(str(tmp_path / name))) == frames > 0
