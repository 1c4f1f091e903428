"""Simulated CiA 402 hybrid servo drives on python-can's virtual bus (same process as the bridge).

Each `SimulatedDrive` is a canopen LocalNode loaded from the same EDS as the real drive. It
serves SDO, follows NMT (boot-up after a reset, heartbeat from 0x1017), runs the CiA 402 state
machine, and in CSP takes the target of its RPDO at each SYNC through a first-order lag
(`lag_s`). After each SYNC it sends its TPDOs, packed from the mapping the master wrote into
0x1A00.. . Quick stop and the fault reaction ramp down at 0x6085. A following error beyond the
0x6065 window for longer than 0x6066 faults the drive (EMCY 0x8611).

Fault injection for tests and the sim services: `set_fault` (with or without EMCY), `set_lag`,
`drop_heartbeat`, `delay_tpdo`, `silence_tpdo`, and `SimulatedDrives.send_error_frame`.
"""

from __future__ import annotations

import math
import threading
from pathlib import Path
from typing import Any

import can
import canopen

from ..core.cia402 import MODE_CSP, SW_FOLLOWING_ERROR, DriveState, StateMachine
from ..core.drive import INT32_SPAN, JointCalibration
from .polled import poll, take_over_notifier

EMCY_GENERIC = 0x1000
EMCY_FOLLOWING_ERROR = 0x8611
NMT_START, NMT_STOP, NMT_PREOP, NMT_RESET_NODE, NMT_RESET_COMM = 1, 2, 128, 129, 130


def _wrap32(c: int) -> int:
    return (c + (1 << 31)) % INT32_SPAN - (1 << 31)


class SimulatedDrive:
    """One simulated drive; its callbacks run on the simulation network's notifier thread, or on the
    CAN loop's thread once that steps the drives (SimulatedDrives.step)."""

    def __init__(self, network: canopen.Network, node_id: int, eds: Path, lag_s: float = 0.004,
                 initial_counts: int = 0):
        self.node = canopen.LocalNode(node_id, str(eds))
        network.add_node(self.node)
        self.network = network
        self.lag_s = lag_s
        self.sm = StateMachine(state=DriveState.NOT_READY_TO_SWITCH_ON)
        self.pos = float(initial_counts)  # counts, unwrapped (the motor's real position)
        self.vel = 0.0  # counts/s
        self.target: int | None = None
        self.following_error = 0.0
        self._ferr_since: float | None = None
        self._t = 0.0  # simulated time, s (advances by the interpolation period per SYNC)
        self._rpdo: list[tuple[int, list[Any]]] = []
        self._tpdo: list[tuple[int, list[Any]]] = []
        self._lock = threading.RLock()
        self.tpdo_delay_s = 0.0
        self.tpdo_silent = False
        self.heartbeat_dropped = False
        self.syncs = 0
        # Configuration read once at NMT start (interpolation period, mode, quick stop ramp, window).
        self._dt, self._mode_op, self._qs_dec = 0.002, 0, 0.0
        self._ferr_window, self._ferr_timeout = float(1 << 32), 0.0
        network.subscribe(0, self._on_nmt)  # after the LocalNode's own NMT handler
        network.subscribe(0x80, self._on_sync)
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)

    # -- object dictionary --------------------------------------------------------------------
    def _value(self, index: int, subindex: int = 0) -> int:
        """An integer object of this drive's dictionary (read callbacks, stored data, EDS default)."""
        obj = self.node.object_dictionary[index]
        var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[subindex]
        return int(var.decode_raw(self.node.get_data(index, subindex)))

    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        with self._lock:
            live = {0x6041: self.statusword, 0x6064: _wrap32(round(self.pos)), 0x606C: round(self.vel),
                    0x60F4: round(self.following_error), 0x6061: self._mode()}
        return live.get(index)

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        if index == 0x6040:
            with self._lock:
                self.sm.controlword(od.decode_raw(data))

    def _mode(self) -> int:
        try:
            return int(self.node.data_store[0x6060][0][0])
        except (KeyError, IndexError):
            return 0

    @property
    def statusword(self) -> int:
        sw = self.sm.statusword
        if self._ferr_since is not None:
            sw |= SW_FOLLOWING_ERROR
        return sw

    def _read_pdo_maps(self, com_base: int, map_base: int) -> list[tuple[int, list[Any]]]:
        """Enabled PDOs from the communication and mapping records: (cob id, [od entries])."""
        maps = []
        for n in range(2):
            cob = self._value(com_base + n, 1)
            if cob & 0x80000000:
                continue
            entries = []
            for k in range(1, self._value(map_base + n, 0) + 1):
                m = self._value(map_base + n, k)
                obj = self.node.object_dictionary[m >> 16]
                sub = (m >> 8) & 0xFF
                entries.append(obj[sub] if sub and not isinstance(obj, canopen.objectdictionary.ODVariable) else obj)
            maps.append((cob & 0x7FF, entries))
        return maps

    # -- NMT ----------------------------------------------------------------------------------
    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        cmd, node_id = data[0], data[1]
        if node_id not in (0, self.node.id):
            return
        if cmd in (NMT_RESET_NODE, NMT_RESET_COMM):
            with self._lock:
                for cob, _ in self._rpdo:
                    self.network.unsubscribe(cob, self._on_rpdo)
                self._rpdo, self._tpdo = [], []
                if cmd == NMT_RESET_NODE:
                    self.node.data_store.clear()
                    self.sm = StateMachine(state=DriveState.SWITCH_ON_DISABLED)
                self.target = None
            self.node.nmt.send_command(NMT_RESET_NODE)  # boot-up message
            self.node.nmt.send_command(NMT_PREOP)  # and on to pre-operational (heartbeat from 0x1017)
        elif cmd == NMT_START:
            with self._lock:
                self._rpdo = self._read_pdo_maps(0x1400, 0x1600)
                self._tpdo = self._read_pdo_maps(0x1800, 0x1A00)
                # Configuration written in pre-operational, read once for the cycle.
                self._dt = self._period()
                self._mode_op = self._mode()
                self._qs_dec = float(self._value(0x6085))
                self._ferr_window = float(self._value(0x6065))
                self._ferr_timeout = self._value(0x6066) * 1e-3
                for cob, _ in self._rpdo:
                    self.network.subscribe(cob, self._on_rpdo)

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.node.nmt.state != 'OPERATIONAL':
            return
        with self._lock:
            for cob, entries in self._rpdo:
                if cob != can_id:
                    continue
                offset = 0
                for od in entries:
                    n = len(od) // 8
                    value = od.decode_raw(bytes(data[offset:offset + n]))
                    offset += n
                    if od.index == 0x6040:
                        self.sm.controlword(value)
                    elif od.index == 0x607A:
                        self.target = int(value)

    # -- the cycle ----------------------------------------------------------------------------
    def _period(self) -> float:
        try:
            value = self._value(0x60C2, 1)
            index = self._value(0x60C2, 2)
            return value * 10.0**index
        except Exception:
            return 0.002

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.node.nmt.state != 'OPERATIONAL':
            return
        dt = self._dt
        with self._lock:
            self.syncs += 1
            self._t += dt
            prev = self.pos
            if self.sm.follows_target and self._mode_op == MODE_CSP and self.target is not None:
                goal = self.pos + _wrap32(self.target - round(self.pos))
                gain = 1.0 - math.exp(-dt / self.lag_s) if self.lag_s > 0 else 1.0
                self.pos += (goal - self.pos) * gain
                self.vel = (self.pos - prev) / dt
                self.following_error = goal - self.pos
                self._check_following_error()
            elif self.sm.braking:
                dec = self._qs_dec * dt
                self.vel = math.copysign(max(abs(self.vel) - dec, 0.0), self.vel)
                self.pos += self.vel * dt
                self.following_error = 0.0
                if self.vel == 0.0:
                    self.sm.fault_reaction_done()
            else:
                self.vel = 0.0
                self.following_error = 0.0
            frames = [(cob, b''.join(od.encode_raw(self._pdo_value(od.index)) for od in entries))
                      for cob, entries in self._tpdo]
            silent, delay = self.tpdo_silent, self.tpdo_delay_s
        if silent:
            return
        if delay > 0:
            threading.Timer(delay, self._send_frames, args=(frames,)).start()
        else:
            self._send_frames(frames)

    def _pdo_value(self, index: int) -> int:
        return {0x6041: self.statusword, 0x6064: _wrap32(round(self.pos)), 0x606C: round(self.vel),
                0x60F4: round(self.following_error), 0x6061: self._mode_op, 0x603F: 0}.get(index, 0)

    def _send_frames(self, frames: list[tuple[int, bytes]]) -> None:
        try:
            for cob, data in frames:
                self.network.send_message(cob, data)
        except (can.CanError, RuntimeError):
            pass  # the bus closed under a delayed send

    def _check_following_error(self) -> None:
        if abs(self.following_error) <= self._ferr_window:
            self._ferr_since = None
            return
        if self._ferr_since is None:
            self._ferr_since = self._t
        if self._t - self._ferr_since >= self._ferr_timeout:
            self._raise(EMCY_FOLLOWING_ERROR)

    def _raise(self, code: int, emcy: bool = True) -> None:
        self.sm.fault()
        self.node.data_store.setdefault(0x1001, {})[0] = bytes([0x01])
        if emcy:
            self.node.emcy.send(code, 0x01)

    # -- fault injection ----------------------------------------------------------------------
    def set_fault(self, on: bool, emcy: bool = True) -> None:
        """Raise (EMCY 0x1000 and the fault bit; with emcy=False the statusword fault bit
        alone, as a drive whose EMCY is lost) or clear a drive fault; clearing still needs a
        fault reset from the master."""
        with self._lock:
            if on:
                self._raise(EMCY_GENERIC, emcy)
            else:
                self.sm.fault_active = False
                self._ferr_since = None
                self.node.data_store.setdefault(0x1001, {})[0] = bytes([0])
                self.node.emcy.reset()

    def drop_heartbeat(self, on: bool) -> None:
        self.heartbeat_dropped = on
        if on:
            self.node.nmt.stop_heartbeat()
        else:
            self.node.nmt.start_heartbeat(self._value(0x1017))

    def set_lag(self, seconds: float) -> None:
        """The motor's first-order lag, s: a large one and it no longer keeps up (following error)."""
        self.lag_s = max(1e-4, float(seconds))

    def delay_tpdo(self, seconds: float) -> None:
        self.tpdo_delay_s = max(0.0, float(seconds))

    def silence_tpdo(self, on: bool) -> None:
        self.tpdo_silent = on

    def position_rad(self, cal: JointCalibration) -> float:
        with self._lock:
            return (self.pos - cal.zero_offset) / cal.counts_per_rad


class SimulatedDrives:
    """Both simulated drives on their own canopen network, on the bridge's virtual channel."""

    def __init__(self, channel: str, eds: Path, joints: tuple[JointCalibration, ...], lag_s: float = 0.004,
                 initial_rad: tuple[float, ...] = (0.0, 0.0), bitrate: int = 1_000_000):
        self.network = canopen.Network()
        self.network.connect(interface='virtual', channel=channel, bitrate=bitrate)
        self._polled: list[can.Listener] | None = None  # set once step() reads the bus itself
        self.joints = {cal.name: cal for cal in joints}
        self.drives = {cal.name: SimulatedDrive(self.network, cal.node_id, eds, lag_s, cal.to_counts(q0))
                       for cal, q0 in zip(joints, initial_rad, strict=True)}

    def __getitem__(self, name: str) -> SimulatedDrive:
        return self.drives[name]

    def take_over(self) -> None:
        """Take the network off its notifier thread for good; from now on `step` reads the bus.

        Stopping the notifier waits for its read (up to canopen's 1 s timeout), so this is called
        before the CAN loop starts (CanBridge.before_loop), never on the loop thread.
        """
        if self._polled is None:
            self._polled = take_over_notifier(self.network)

    def step(self) -> None:
        """Handle every frame that has arrived (SYNC, RPDOs, SDO, NMT) on the caller's thread.

        The CAN loop calls this right after each SYNC (CanBridge.after_sync), so the drives
        answer each SYNC at once and a busy machine cannot starve them into TPDO silence (a
        hardware drive answers in microseconds whatever the host's load). Bring-up runs before,
        on the notifier.
        """
        self.take_over()
        assert self.network.bus is not None
        poll(self.network.bus, self._polled or [])

    def send_error_frame(self) -> None:
        assert self.network.bus is not None
        self.network.bus.send(can.Message(arbitration_id=0x20000004, is_error_frame=True, is_extended_id=True,
                                          data=bytes(8)))

    def close(self) -> None:
        for d in self.drives.values():
            d.node.nmt.stop_heartbeat()
        try:
            self.network.disconnect()
        except Exception:
            pass
