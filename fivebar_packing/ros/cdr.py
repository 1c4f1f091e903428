"""CDR (XCDR1, little endian) of trajectory_msgs/JointTrajectory, without rclpy.

trajectory_node publishes its setpoint windows as pre-serialised bytes (`SetpointsCdr`: a template
patched with numpy), and both nodes read raw messages with `cdr_to_trajectory`; test_convert
checks both against rclpy's serializer.
"""

from __future__ import annotations

import struct
from typing import Any, NamedTuple

import numpy as np

from ..motion.trajectory import JOINTS


# -- trajectory_msgs/JointTrajectory as CDR, both ways ------------------------------------------
class CdrPoint(NamedTuple):
    positions: Any  # float64 sequences
    velocities: Any
    accelerations: Any
    effort: Any
    time_from_start: tuple[int, int]  # sec, nanosec


class CdrTrajectory(NamedTuple):
    stamp: tuple[int, int]  # header.stamp: sec, nanosec
    frame_id: str
    joint_names: list[str]
    points: list[CdrPoint]


def cdr_to_trajectory(raw: bytes) -> CdrTrajectory:
    """A serialized JointTrajectory as plain values; raises struct.error, ValueError or
    UnicodeDecodeError for bytes that are not one."""
    cdr = _CdrReader(raw)
    stamp = (cdr.i32(), cdr.u32())
    frame_id = cdr.string()
    names = [cdr.string() for _ in range(cdr.count(4))]
    points = []
    for _ in range(cdr.count(16)):
        pos, vel, acc, eff = cdr.doubles(), cdr.doubles(), cdr.doubles(), cdr.doubles()
        points.append(CdrPoint(pos, vel, acc, eff, (cdr.i32(), cdr.u32())))
    return CdrTrajectory(stamp, frame_id, names, points)


def cdr_first_point(raw: bytes) -> tuple[list[str], np.ndarray]:
    """joint_names and points[0].positions of a serialized JointTrajectory, the rest left unread
    (a view that plots the setpoint now); raises as cdr_to_trajectory does, and ValueError for a
    message with no points."""
    cdr = _CdrReader(raw)
    cdr.i32(), cdr.u32()
    cdr.string()
    names = [cdr.string() for _ in range(cdr.count(4))]
    if cdr.count(16) == 0:
        raise ValueError('a trajectory with no points')
    return names, cdr.doubles()


def cdr_joint_positions(raw: bytes) -> tuple[float, list[str], np.ndarray]:
    """header.stamp (s), name and position of a serialized sensor_msgs/JointState, the rest left
    unread (a view of the feedback); raises as cdr_to_trajectory does."""
    cdr = _CdrReader(raw)
    sec, nanosec = cdr.i32(), cdr.u32()
    cdr.string()
    names = [cdr.string() for _ in range(cdr.count(4))]
    return sec + nanosec * 1e-9, names, cdr.doubles()


def trajectory_to_cdr(msg: CdrTrajectory) -> bytes:
    """The CDR of a JointTrajectory as rclpy's serialize_message writes it, but with padding
    zeroed and without the unset bytes its buffer may carry on past the end."""
    return bytes(_trajectory_writer(msg)[0].buf)


def _trajectory_writer(msg: CdrTrajectory) -> tuple[_CdrWriter, list[list[int]]]:
    """The writer, and per point the offsets of its positions, velocities and accelerations."""
    w = _CdrWriter()
    w.i32(msg.stamp[0])
    w.u32(msg.stamp[1])
    w.string(msg.frame_id)
    w.u32(len(msg.joint_names))
    for name in msg.joint_names:
        w.string(name)
    w.u32(len(msg.points))
    offsets = []
    for p in msg.points:
        offsets.append([w.doubles(v) for v in (p.positions, p.velocities, p.accelerations)])
        w.doubles(p.effort)
        w.i32(p.time_from_start[0])
        w.u32(p.time_from_start[1])
    return w, offsets


class SetpointsCdr:
    """/fivebar/joint_trajectory messages (as setpoints_to_msg builds them) serialised for many
    periods at once: the fixed parts (frame_id, joint names, lengths, time_from_start) once, in a
    template; per message only header.stamp and the doubles are patched in, with numpy."""

    def __init__(self, n_points: int, step: float, joint_names: tuple[str, ...] = JOINTS, n_joints: int = 2,
                 frame_id: str = ''):
        zeros = np.zeros(n_joints)
        pts = []
        for k in range(n_points):
            ns = round(k * step * 1e9)
            pts.append(CdrPoint(zeros, zeros, zeros, (), (ns // 1_000_000_000, ns % 1_000_000_000)))
        w, offsets = _trajectory_writer(CdrTrajectory((0, 0), frame_id, list(joint_names), pts))
        self.key = (n_points, step, tuple(joint_names), n_joints, frame_id)
        self.template = np.frombuffer(bytes(w.buf), dtype=np.uint8)
        # the byte offset of every double, in the order (point, field, joint, byte) of the values
        starts = np.asarray(offsets, dtype=np.intp).reshape(n_points, 3, 1, 1)
        self._index = (starts + 8 * np.arange(n_joints).reshape(1, 1, n_joints, 1)
                       + np.arange(8).reshape(1, 1, 1, 8)).ravel()

    def encode(self, stamp_ns: np.ndarray, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray) -> np.ndarray:
        """(K, message size) uint8: row i is the message stamped stamp_ns[i] (ns since the epoch)
        with the points pos/vel/acc[i], each (K, n_points, n_joints)."""
        ns = np.asarray(stamp_ns, dtype=np.int64).ravel()
        out = np.tile(self.template, (ns.size, 1))
        stamp = np.empty((ns.size, 2), dtype='<u4')
        stamp[:, 0] = (ns // 1_000_000_000).astype('<i4').view('<u4')
        stamp[:, 1] = ns % 1_000_000_000
        out[:, 4:12] = stamp.view(np.uint8).reshape(ns.size, 8)
        values = np.ascontiguousarray(np.stack([pos, vel, acc], axis=2), dtype='<f8')  # (K, points, 3, joints)
        out[:, self._index] = values.view(np.uint8).reshape(ns.size, -1)
        return out


# -- sensor_msgs/JointState, written from a template ----------------------------------------------
class JointStateCdr:
    """sensor_msgs/JointState with these joint names and no effort, serialised by patching the
    stamp and the doubles into a template: the bridge publishes joint_states at 125 Hz, and
    building the Python message for rclpy to convert cost it several times the publish itself."""

    def __init__(self, names: tuple[str, ...]):
        w = _CdrWriter()
        w.i32(0)
        w.u32(0)
        w.string('')  # frame_id
        w.u32(len(names))
        for name in names:
            w.string(name)
        zeros = np.zeros(len(names))
        self.pos_at, self.vel_at = w.doubles(zeros), w.doubles(zeros)  # offsets of the doubles
        w.doubles(())  # effort
        self.names = tuple(names)
        self.template = bytes(w.buf)  # the native feedback path patches it as encode does
        self._fmt = f'<{len(names)}d'

    def encode(self, stamp_ns: int, pos: Any, vel: Any) -> bytes:
        buf = bytearray(self.template)
        struct.pack_into('<iI', buf, 4, stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
        struct.pack_into(self._fmt, buf, self.pos_at, *pos)
        struct.pack_into(self._fmt, buf, self.vel_at, *vel)
        return bytes(buf)


class _CdrReader:
    """Little-endian CDR (the ROS 2 default), aligned from the end of the 4-byte encapsulation."""

    def __init__(self, raw: bytes):
        if len(raw) < 4 or raw[:2] != b'\x00\x01':
            raise ValueError('not little-endian CDR')
        self.raw, self.at = raw, 4

    def _align(self, n: int) -> None:
        self.at += -(self.at - 4) % n

    def u32(self) -> int:
        self._align(4)
        (v,) = struct.unpack_from('<I', self.raw, self.at)
        self.at += 4
        return int(v)

    def i32(self) -> int:
        self._align(4)
        (v,) = struct.unpack_from('<i', self.raw, self.at)
        self.at += 4
        return int(v)

    def count(self, min_size: int) -> int:
        """A sequence length, refused if the rest of the message cannot hold that many."""
        n = self.u32()
        if n * min_size > len(self.raw) - self.at:
            raise ValueError(f'sequence of {n} does not fit the message')
        return n

    def string(self) -> str:
        n = self.count(1)
        s = self.raw[self.at:self.at + max(n - 1, 0)].decode()  # n counts the terminating NUL
        self.at += n
        return s

    def doubles(self) -> np.ndarray:
        n = self.count(8)
        if n:
            self._align(8)
        a = np.frombuffer(self.raw, dtype='<f8', count=n, offset=self.at)
        self.at += 8 * n
        return a


class _CdrWriter:
    """The encoder beside _CdrReader. Padding is zeros, and where it lies is kept: rclpy leaves
    padding bytes unset, so two encodings of one message agree everywhere else."""

    def __init__(self) -> None:
        self.buf = bytearray(b'\x00\x01\x00\x00')
        self.padding: list[int] = []

    def align(self, n: int) -> None:
        pad = -(len(self.buf) - 4) % n
        self.padding += range(len(self.buf), len(self.buf) + pad)
        self.buf += bytes(pad)

    def u32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack('<I', v)

    def i32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack('<i', v)

    def string(self, s: str) -> None:
        b = s.encode()
        self.u32(len(b) + 1)
        self.buf += b + b'\x00'

    def doubles(self, values: Any) -> int:
        """A sequence of float64; returns the offset of its first element."""
        a = np.asarray(values, dtype='<f8').ravel()
        self.u32(a.size)
        if a.size:
            self.align(8)
        at = len(self.buf)
        self.buf += a.tobytes()
        return at


def peek_stamp(raw: bytes) -> float | None:
    """header.stamp (s) of a serialized message that starts with a std_msgs/Header, read without
    unpacking the rest; None unless it is little-endian CDR."""
    if len(raw) < 12 or raw[:2] != b'\x00\x01':
        return None
    sec, nanosec = struct.unpack_from('<iI', raw, 4)
    return sec + nanosec * 1e-9

