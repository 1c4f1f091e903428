"""The native simulated drives (_motor_core.SimBus / SimDrive), driven frame by frame.

Deterministic: no threads, no sleeps, no wall clock. Time is what the test passes to advance().
"""

from __future__ import annotations

import itertools
import math
import struct
from pathlib import Path

import canopen
import pytest

import fivebar_packing._motor_core as mc
from fivebar_packing.drives.sim_od import od_entries

EDS = Path(__file__).resolve().parents[2] / 'config' / 'hybrid_servo.eds'
OD = od_entries(EDS)
MS = 1_000_000
PERIOD_MS = 2
MASTER = 127
FLAG_ERROR = 1

SW_FOLLOWING_ERROR = 0x2000


def state_bits(sw: int) -> int:
    return sw & 0x6F


SOD, READY, SWITCHED_ON, OP_ENABLED, QUICK_STOP = 0x40, 0x21, 0x23, 0x27, 0x07
FAULT_REACTION, FAULT = 0x0F, 0x08


class Master:
    """A test master on the SimBus: NMT, SDO, RPDO, SYNC and time."""

    def __init__(self, *node_ids: int, lag_s: float = 0.004, initial_counts: int = 0, od=None):
        self.bus = mc.SimBus([{'node_id': n, 'lag_s': lag_s, 'initial_counts': initial_counts,
                               'od': OD if od is None else od} for n in node_ids])
        self.t = 0
        self.targets = {n: initial_counts for n in node_ids}
        self.cw = {n: 0 for n in node_ids}

    def advance(self, ms: float) -> list:
        self.t += round(ms * MS)
        self.bus.advance(self.t)
        return self.frames()

    def frames(self) -> list:
        out = []
        while (f := self.bus.recv()) is not None:
            out.append(f)
        return out

    def send(self, cob: int, data: bytes, flags: int = 0) -> list:
        assert self.bus.send(cob, data, flags)
        return self.frames()

    def nmt(self, cmd: int, node: int = 0) -> list:
        return self.send(0, bytes([cmd, node]))

    def sdo(self, node: int, request: bytes) -> bytes:
        answers = [f for f in self.send(0x600 + node, request) if f[1] == 0x580 + node]
        assert len(answers) == 1
        return answers[0][3]

    def write(self, node: int, index: int, sub: int, value: int, size: int, signed: bool = False) -> bytes:
        data = value.to_bytes(size, 'little', signed=signed)
        return self.sdo(node, bytes([0x23 | ((4 - size) << 2)]) + struct.pack('<HB', index, sub) + data.ljust(4, b'\0'))

    def read(self, node: int, index: int, sub: int = 0) -> bytes:
        return self.sdo(node, bytes([0x40]) + struct.pack('<HB', index, sub) + bytes(4))

    def rpdo(self, node: int, cw: int | None = None, target: int | None = None) -> list:
        if cw is not None:
            self.cw[node] = cw
        if target is not None:
            self.targets[node] = target
        return self.send(0x200 + node, struct.pack('<Hi', self.cw[node], self.targets[node]))

    def sync(self, advance_ms: float = PERIOD_MS) -> list:
        before = self.advance(advance_ms)
        return before + self.send(0x80, b'')

    def cycle(self, node: int, **kw) -> list:
        """One master period: RPDO then SYNC; returns every frame of the period."""
        out = self.advance(PERIOD_MS)
        out += self.rpdo(node, **kw)
        out += self.send(0x80, b'')
        return out


def ok_download(index: int, sub: int) -> bytes:
    return bytes([0x60]) + struct.pack('<HB', index, sub) + bytes(4)


def abort(index: int, sub: int, code: int) -> bytes:
    return bytes([0x80]) + struct.pack('<HBI', index, sub, code)


def tpdo1(frames: list, node: int) -> list[tuple[int, int]]:
    return [struct.unpack('<Hi', f[3]) for f in frames if f[1] == 0x180 + node]


def tpdo2(frames: list, node: int) -> list[int]:
    return [struct.unpack('<i', f[3])[0] for f in frames if f[1] == 0x280 + node]


def configure(m: Master, node: int, *, window: int = 1 << 30, timeout_ms: int = 4, qs_dec: int = 100_000,
              hb_ms: int = 100, consumer_ms: int = 0, abort_option: int = 3) -> None:
    """What the bridge writes in pre-operational (bridge._configure), and the PDO mapping as
    canopen's PdoMap.save() writes it."""
    m.nmt(0x81, node)
    for index, sub, value, size, signed in [
        (0x6060, 0, 8, 1, True), (0x60C2, 1, PERIOD_MS, 1, False), (0x60C2, 2, -3, 1, True),
        (0x1006, 0, PERIOD_MS * 1000, 4, False), (0x1019, 0, 240, 1, False), (0x6065, 0, window, 4, False),
        (0x6066, 0, timeout_ms, 2, False), (0x605A, 0, 6, 2, True), (0x6085, 0, qs_dec, 4, False),
        (0x1017, 0, hb_ms, 2, False), (0x1016, 1, (MASTER << 16) | consumer_ms, 4, False),
        (0x6007, 0, abort_option, 2, True),
    ]:
        assert m.write(node, index, sub, value, size, signed) == ok_download(index, sub)
    for com, mapping, cob, entries in [(0x1400, 0x1600, 0x200, [0x60400010, 0x607A0020]),
                                       (0x1800, 0x1A00, 0x180, [0x60410010, 0x60640020]),
                                       (0x1801, 0x1A01, 0x280, [0x606C0020])]:
        assert m.write(node, com, 1, cob + node | 0xC0000000, 4) == ok_download(com, 1)
        assert m.write(node, com, 2, 1, 1) == ok_download(com, 2)
        assert m.write(node, mapping, 0, 0, 1) == ok_download(mapping, 0)
        for k, e in enumerate(entries, 1):
            assert m.write(node, mapping, k, e, 4) == ok_download(mapping, k)
        assert m.write(node, mapping, 0, len(entries), 1) == ok_download(mapping, 0)
        assert m.write(node, com, 1, cob + node | 0x40000000, 4) == ok_download(com, 1)


def enable(m: Master, node: int, target: int = 0) -> None:
    """NMT start and the CiA 402 walk to Operation Enabled through the RPDO controlword."""
    m.nmt(0x01, node)
    for cw in (0x06, 0x07, 0x0F):
        m.cycle(node, cw=cw, target=target)
    assert state_bits(m.bus.drive(node).statusword) == OP_ENABLED


# ---- NMT ----------------------------------------------------------------------------------------
def test_reset_gives_bootup_then_heartbeat_at_the_producer_period():
    m = Master(1, 2)
    m.advance(1)
    assert m.nmt(0x81) == [(m.t, 0x701, 0, b'\x00'), (m.t, 0x702, 0, b'\x00')]
    assert m.bus.drive(1).nmt_state == 127
    assert m.advance(500) == []  # 0x1017 = 0 after a reset node: no heartbeat
    assert m.write(1, 0x1017, 0, 50, 2) == ok_download(0x1017, 0)
    beats = []
    for _ in range(200):  # 200 ms in 1 ms steps
        beats += [f for f in m.advance(1) if f[1] == 0x701]
    assert len(beats) == 4
    assert all(f[3] == b'\x7f' for f in beats)
    times = [f[0] for f in beats]
    assert [b - a for a, b in itertools.pairwise(times)] == [50 * MS] * 3
    m.nmt(0x01, 1)
    assert [f[3] for f in m.advance(50) if f[1] == 0x701] == [b'\x05']
    m.nmt(0x02, 1)
    assert [f[3] for f in m.advance(50) if f[1] == 0x701] == [b'\x04']
    assert m.bus.drive(1).nmt_state == 4
    m.nmt(0x80, 1)
    assert m.bus.drive(1).nmt_state == 127


def test_reset_node_restores_defaults_reset_comm_keeps_them():
    m = Master(3)
    m.nmt(0x81)
    assert m.write(3, 0x6085, 0, 1234, 4) == ok_download(0x6085, 0)
    assert m.nmt(0x82, 3) == [(m.t, 0x703, 0, b'\x00')]
    assert m.read(3, 0x6085) == bytes([0x43, 0x85, 0x60, 0]) + (1234).to_bytes(4, 'little')
    assert m.nmt(0x81, 3) == [(m.t, 0x703, 0, b'\x00')]
    assert m.read(3, 0x6085) == bytes([0x43, 0x85, 0x60, 0]) + (1000000).to_bytes(4, 'little')
    assert m.nmt(0x81, 4) == []  # another node's reset
    # $NODEID defaults resolved for this node
    assert m.read(3, 0x1400, 1)[4:] == (0x203).to_bytes(4, 'little')
    assert m.read(3, 0x1401, 1)[4:] == (0x80000303).to_bytes(4, 'little')


# ---- SDO ----------------------------------------------------------------------------------------
def test_sdo_uploads_and_downloads():
    m = Master(1)
    m.nmt(0x81)
    assert m.read(1, 0x6041) == bytes([0x4B, 0x41, 0x60, 0, 0x40, 0x02, 0, 0])  # SOD | remote
    assert m.read(1, 0x6060) == bytes([0x4F, 0x60, 0x60, 0, 0, 0, 0, 0])
    assert m.read(1, 0x60C2, 2) == bytes([0x4F, 0xC2, 0x60, 2, 0xFD, 0, 0, 0])  # -3
    assert m.read(1, 0x1000) == bytes([0x43, 0, 0x10, 0]) + (0x00020192).to_bytes(4, 'little')
    # download without the size indicated (0x22): the entry's size
    assert m.sdo(1, bytes([0x22, 0x60, 0x60, 0, 8, 0, 0, 0])) == ok_download(0x6060, 0)
    assert m.read(1, 0x6061)[4] == 8  # mode display follows 0x6060
    # a controlword download drives the state machine
    assert m.write(1, 0x6040, 0, 0x06, 2) == ok_download(0x6040, 0)
    assert state_bits(m.bus.drive(1).statusword) == READY
    assert m.read(1, 0x6041)[4:6] == struct.pack('<H', m.bus.drive(1).statusword)
    assert m.read(1, 0x6064)[4:] == bytes(4)


def test_every_sdo_abort():
    wo = [e for e in OD if e[0] != 0x6040] + [(0x6040, 0, 2, False, False, True, 0)]
    m = Master(1, od=wo)
    m.nmt(0x81)
    assert m.read(1, 0x2000) == abort(0x2000, 0, 0x06020000)
    assert m.read(1, 0x6041, 1) == abort(0x6041, 1, 0x06090011)
    assert m.read(1, 0x1018, 7) == abort(0x1018, 7, 0x06090011)
    assert m.write(1, 0x6041, 0, 1, 2) == abort(0x6041, 0, 0x06010002)
    assert m.write(1, 0x1400, 0, 1, 1) == abort(0x1400, 0, 0x06010002)  # highest subindex is ro
    assert m.read(1, 0x6040) == abort(0x6040, 0, 0x06010001)
    assert m.write(1, 0x6085, 0, 1, 2) == abort(0x6085, 0, 0x06070010)
    assert m.write(1, 0x6060, 0, 8, 4) == abort(0x6060, 0, 0x06070010)
    # segmented download initiate, upload segment, block download, invalid ccs
    assert m.sdo(1, bytes([0x21, 0x08, 0x10, 0, 20, 0, 0, 0])) == abort(0x1008, 0, 0x05040001)
    assert m.sdo(1, bytes([0x60, 0x85, 0x60, 0, 0, 0, 0, 0])) == abort(0x6085, 0, 0x05040001)
    assert m.sdo(1, bytes([0xC2, 0x85, 0x60, 0, 0, 0, 0, 0])) == abort(0x6085, 0, 0x05040001)
    assert m.sdo(1, bytes([0xE0, 0x85, 0x60, 0, 0, 0, 0, 0])) == abort(0x6085, 0, 0x05040001)
    # a client abort gets no answer
    assert m.send(0x601, bytes([0x80, 0x85, 0x60, 0, 0, 0, 0, 0x08])) == []


def test_sdo_not_served_when_stopped():
    m = Master(1)
    m.nmt(0x81)
    m.nmt(0x02)
    assert m.send(0x601, bytes([0x40, 0x41, 0x60, 0, 0, 0, 0, 0])) == []


class SimNetwork(canopen.Network):
    """canopen's own master (SDO client, PdoMap.save) straight onto the SimBus, synchronously."""

    def __init__(self, master: Master):
        super().__init__()
        self.master = master

    def send_message(self, can_id, data, remote=False):
        for t_ns, cob, _flags, payload in self.master.send(can_id, bytes(data)):
            self.notify(cob, bytearray(payload), t_ns * 1e-9)


def test_canopen_client_configures_the_drive():
    m = Master(2)
    m.nmt(0x81)
    net = SimNetwork(m)
    node = net.add_node(2, str(EDS))
    node.sdo[0x6060].raw = 8
    node.sdo[0x60C2][1].raw = 2
    node.sdo[0x60C2][2].raw = -3
    node.sdo[0x6065].raw = 5000
    node.sdo[0x6066].raw = 4
    node.sdo[0x1017].raw = 100
    node.sdo[0x1016][1].raw = (MASTER << 16) | 350
    node.sdo[0x6007].raw = 3
    assert node.sdo[0x6060].raw == 8
    assert node.sdo[0x60C2][2].raw == -3
    assert node.sdo[0x1016][1].raw == (MASTER << 16) | 350
    with pytest.raises(canopen.SdoAbortedError) as exc:
        node.sdo[0x6041].raw = 1
    assert exc.value.code == 0x06010002
    rp, tp1, tp2 = node.rpdo[1], node.tpdo[1], node.tpdo[2]
    rp.clear()
    rp.add_variable(0x6040)
    rp.add_variable(0x607A)
    tp1.clear()
    tp1.add_variable(0x6041)
    tp1.add_variable(0x6064)
    tp1.add_variable(0x60F4)  # beyond 8 bytes: left out by the drive
    tp2.clear()
    tp2.add_variable(0x606C)
    tp2.add_variable(0x6061)
    for pdo, cob in ((rp, 0x200), (tp1, 0x180), (tp2, 0x280)):
        pdo.cob_id = cob + 2
        pdo.trans_type = 1
        pdo.enabled = True
        pdo.save()
    assert node.sdo[0x1A01][0].raw == 2
    assert node.sdo[0x1A01][2].raw == 0x60610008
    m.nmt(0x01, 2)
    m.rpdo(2, cw=0x06, target=0)
    frames = m.sync()
    assert [f[1] for f in frames] == [0x182, 0x282]
    assert frames[1][3] == struct.pack('<ib', 0, 8)


# ---- PDOs and the state machine ------------------------------------------------------------------
def test_pdos_only_when_operational_and_the_state_walk():
    m = Master(1)
    configure(m, 1)
    assert m.sync() == []  # pre-operational: no cycle
    m.rpdo(1, cw=0x06)
    assert state_bits(m.bus.drive(1).statusword) == SOD  # RPDO ignored in pre-operational
    m.nmt(0x01, 1)
    frames = m.sync()
    assert tpdo1(frames, 1) == [(0x0240, 0)] and tpdo2(frames, 1) == [0]
    walk = []
    for cw in (0x06, 0x07, 0x0F, 0x07, 0x0F, 0x06, 0x00, 0x06, 0x07, 0x0F, 0x02, 0x0F, 0x02, 0x00):
        walk.append(tpdo1(m.cycle(1, cw=cw), 1)[0][0])
    assert [state_bits(sw) for sw in walk] == [
        READY, SWITCHED_ON, OP_ENABLED, SWITCHED_ON, OP_ENABLED, READY, SOD, READY, SWITCHED_ON, OP_ENABLED,
        QUICK_STOP, OP_ENABLED, QUICK_STOP, SOD]
    assert all(sw & 0x0200 for sw in walk)
    assert [bool(sw & 0x10) for sw in walk[:3]] == [True, True, True] and not walk[-1] & 0x10
    assert m.bus.drive(1).syncs == 15
    # fault reset outside Fault: no transition
    m.cycle(1, cw=0x86)
    assert state_bits(m.bus.drive(1).statusword) == SOD


def test_csp_follows_through_the_lag_and_wraps_int32():
    start = (1 << 31) - 200
    m = Master(1, lag_s=0.004, initial_counts=start)
    configure(m, 1)
    enable(m, 1, target=start)  # still below 2^31
    d = m.bus.drive(1)
    assert d.position_counts == pytest.approx(start)
    lag, dt = 0.004, 0.002
    e = math.exp(-dt / lag)
    target32 = start + 1000 - (1 << 32)  # 800 past +2^31: wraps to negative
    pos, goal0 = float(start), float(start)  # enable's last SYNC followed its target
    for _ in range(10):
        frames = m.cycle(1, target=target32)
        goal = pos + (start + 1000 - round(pos))  # as the drive: the wrapped difference from round(pos)
        # the lag's response to the target moving linearly from the last goal to this one
        r = (goal - goal0) / dt
        dev = pos - goal0 + r * lag
        pos, vel, goal0 = goal - r * lag + dev * e, r - dev * e / lag, goal
        (_sw, p32), = tpdo1(frames, 1)
        assert p32 == ((round(pos) + (1 << 31)) % (1 << 32)) - (1 << 31)
        assert tpdo2(frames, 1) == [round(vel)]
    assert d.position_counts == pytest.approx(pos)  # unwrapped: past 2^31
    assert d.position_counts > (1 << 31)
    assert p32 < 0
    assert d.velocity_counts == pytest.approx(vel)
    assert m.read(1, 0x60F4)[4:] == struct.pack('<i', round(goal - pos))


def test_quick_stop_ramps_down_at_0x6085_and_stays():
    m = Master(1, lag_s=0.0001)
    configure(m, 1, qs_dec=100_000)
    enable(m, 1)
    for k in range(1, 4):
        m.cycle(1, target=200 * k)  # 100 000 counts/s
    d = m.bus.drive(1)
    assert d.velocity_counts == pytest.approx(100_000, rel=1e-3)
    v = d.velocity_counts
    vels = []
    for _ in range(8):
        frames = m.cycle(1, cw=0x02)
        vels.append(tpdo2(frames, 1)[0])
        assert state_bits(tpdo1(frames, 1)[0][0]) == QUICK_STOP
    expected = []
    for _ in range(8):
        v = max(v - 200, 0.0)
        expected.append(round(v))
    assert vels == expected
    assert d.velocity_counts == pytest.approx(100_000 - 1600, abs=1)
    for _ in range(600):
        m.cycle(1, cw=0x02)
    assert d.velocity_counts == 0.0 and state_bits(d.statusword) == QUICK_STOP  # option code 6


def test_following_error_faults_with_emcy_8611_and_bit_13():
    m = Master(1, lag_s=0.004)
    configure(m, 1, window=100, timeout_ms=4, qs_dec=2_000_000_000)
    enable(m, 1)
    frames = m.cycle(1, target=10_000)
    sw = tpdo1(frames, 1)[0][0]
    assert sw & SW_FOLLOWING_ERROR and state_bits(sw) == OP_ENABLED
    emcys = []
    for _ in range(2):
        frames = m.cycle(1, target=10_000)
        emcys += [f[3] for f in frames if f[1] == 0x81]
    assert emcys == [bytes([0x11, 0x86, 0x01, 0, 0, 0, 0, 0])]
    sw = tpdo1(frames, 1)[0][0]
    assert state_bits(sw) == FAULT_REACTION and sw & SW_FOLLOWING_ERROR and sw & 0x08
    for _ in range(5):
        frames = m.cycle(1, cw=0x00)
    assert state_bits(m.bus.drive(1).statusword) == FAULT
    assert m.read(1, 0x1001)[4] == 0x01
    # the cause holds: a fault reset does not leave Fault (as the Python simulation)
    m.cycle(1, cw=0x80)
    assert state_bits(m.bus.drive(1).statusword) == FAULT
    # a reset node clears it all
    m.nmt(0x81, 1)
    assert m.bus.drive(1).statusword == 0x0240


def test_set_fault_with_and_without_emcy_and_the_rising_edge_reset():
    m = Master(1)
    configure(m, 1)
    enable(m, 1)
    d = m.bus.drive(1)
    d.set_fault(True)
    assert state_bits(d.statusword) == OP_ENABLED  # taken at the next frame or advance
    frames = m.advance(0.5)
    assert [f[3] for f in frames if f[1] == 0x81] == [bytes([0x00, 0x10, 0x01, 0, 0, 0, 0, 0])]
    m.cycle(1, cw=0x0F)  # velocity 0: the fault reaction is done at once
    assert state_bits(d.statusword) == FAULT
    m.cycle(1, cw=0x80)
    assert state_bits(d.statusword) == FAULT  # cause still active
    d.set_fault(False)
    frames = m.advance(0.5)
    assert [f[3] for f in frames if f[1] == 0x81] == [bytes(8)]  # EMCY reset
    assert state_bits(d.statusword) == FAULT  # the master still has to reset
    m.cycle(1, cw=0x80)  # bit 7 held: no rising edge
    assert state_bits(d.statusword) == FAULT
    m.cycle(1, cw=0x00)
    m.cycle(1, cw=0x80)
    assert state_bits(d.statusword) == SOD
    # without EMCY: the statusword bit alone
    d.set_fault(True, emcy=False)
    frames = m.cycle(1, cw=0x00)
    assert [f for f in frames if f[1] == 0x81] == []
    assert tpdo1(frames, 1)[0][0] & 0x08


# ---- injections ---------------------------------------------------------------------------------
def test_drop_heartbeat():
    m = Master(1)
    configure(m, 1, hb_ms=10)
    m.frames()
    assert len([f for f in m.advance(10) if f[1] == 0x701]) == 1
    m.bus.drive(1).drop_heartbeat(True)
    assert [f for _ in range(10) for f in m.advance(10) if f[1] == 0x701] == []
    m.bus.drive(1).drop_heartbeat(False)
    assert m.advance(5) == []
    assert [f[0] for f in m.advance(5) if f[1] == 0x701] == [m.t]


def test_delay_tpdo_and_silence_tpdo():
    m = Master(1, 2)
    configure(m, 1)
    configure(m, 2)
    m.nmt(0x01)
    d = m.bus.drive(1)
    d.delay_tpdo(0.003)
    frames = m.sync()
    assert sorted({f[1] for f in frames}) == [0x182, 0x282]  # drive 1 held back
    assert {f[1] for f in m.advance(2)} == set()
    late = m.advance(1)
    assert [f[1] for f in late] == [0x181, 0x281] and all(f[0] == m.t for f in late)
    d.delay_tpdo(0)
    d.silence_tpdo(True)
    frames = m.sync()
    assert sorted(f[1] for f in frames) == [0x182, 0x282]
    assert d.syncs == 2  # still runs its cycle
    d.silence_tpdo(False)
    assert sorted(f[1] for f in m.sync()) == [0x181, 0x182, 0x281, 0x282]


def test_lost_master_heartbeat_quick_stops_the_drives():
    """The master process dies: its heartbeat stops, and both drives quick-stop on their own."""
    m = Master(1, 2, lag_s=0.05)
    for n in (1, 2):
        configure(m, n, consumer_ms=50, qs_dec=1_000_000, hb_ms=0)
    m.nmt(0x01)
    for cw in (0x06, 0x07, 0x0F):
        for n in (1, 2):
            m.rpdo(n, cw=cw, target=0)
        m.sync()
    for k in range(1, 20):
        if k % 5 == 0:
            m.send(0x700 + MASTER, b'\x05')  # the master's heartbeat, every 10 ms
            t_last = m.t
        for n in (1, 2):
            m.rpdo(n, target=20_000)
        frames = m.sync()
        assert [f for f in frames if f[1] in (0x81, 0x82)] == []
    d1, d2 = m.bus.drive(1), m.bus.drive(2)
    assert d1.velocity_counts > 100_000
    # no more RPDOs nor heartbeats (the SYNC goes on: a test stand-in for the drives' own clock)
    emcys, syncs = [], 0
    while not emcys:
        emcys = [f for f in m.sync() if f[1] in (0x81, 0x82)]
        syncs += 1
        assert state_bits(d1.statusword) in (OP_ENABLED, QUICK_STOP)
    assert 50 * MS < m.t - t_last <= (50 + PERIOD_MS) * MS  # the first advance past 0x1016's time
    assert [(f[1], f[3]) for f in emcys] == [(0x81, bytes([0x30, 0x81, 0x10, 0, 0, 0, 0, 0])),
                                             (0x82, bytes([0x30, 0x81, 0x10, 0, 0, 0, 0, 0]))]
    assert state_bits(d1.statusword) == QUICK_STOP and state_bits(d2.statusword) == QUICK_STOP
    v = d1.velocity_counts
    assert v > 0
    while v > 0:
        m.sync()
        assert d1.velocity_counts == pytest.approx(max(v - 2000, 0.0))
        v = d1.velocity_counts
    assert d2.velocity_counts == 0.0 and state_bits(d1.statusword) == QUICK_STOP


@pytest.mark.parametrize('option, state', [(0, OP_ENABLED), (1, FAULT), (2, SOD), (3, QUICK_STOP)])
def test_abort_connection_options(option, state):
    m = Master(1, lag_s=0.0001)
    configure(m, 1, consumer_ms=20, abort_option=option, qs_dec=1_000)
    enable(m, 1)
    m.cycle(1, target=100)
    m.send(0x700 + MASTER, b'\x05')
    frames = []
    for _ in range(11):
        frames += m.sync()  # the master is gone: no RPDO (its enable would leave Quick Stop, transition 16)
    reg = 0x01 if option == 1 else 0x10
    assert [f[3] for f in frames if f[1] == 0x81] == [bytes([0x30, 0x81, reg, 0, 0, 0, 0, 0])]
    assert state_bits(m.bus.drive(1).statusword) == state


def test_error_frame_and_fail_sends():
    m = Master(1)
    m.bus.inject_error_frame()
    m.advance(1)
    assert m.bus.recv() is None  # taken at that advance, read out
    m.bus.inject_error_frame()
    assert m.bus.recv() == (m.t, 0x04, FLAG_ERROR, bytes(8))
    m.bus.fail_sends(2, 'no buffer space')
    assert m.bus.send(0, bytes([0x81, 0])) is False
    assert m.bus.error() == 'no buffer space'
    assert m.bus.send(0, bytes([0x81, 0])) is False
    assert m.bus.recv() is None  # nothing reached the drives
    assert m.bus.send(0, bytes([0x81, 0])) is True
    assert m.bus.recv() == (m.t, 0x701, 0, b'\x00')


def test_drive_lookup_and_frame_checks():
    m = Master(1, 2)
    assert m.bus.drive(2).node_id == 2
    with pytest.raises(KeyError, match='node id 9'):
        m.bus.drive(9)
    with pytest.raises(ValueError):
        m.bus.send(0x80, bytes(9))
    d = m.bus.drive(1)
    del m
    assert d.nmt_state == 0  # the drive keeps its bus alive


def test_simbus_is_a_bus():
    assert issubclass(mc.SimBus, mc.Bus)
