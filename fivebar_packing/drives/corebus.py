"""The motor core as python-can sees it: its frames as Messages, a bus for the canopen library's
bring-up (`CoreBus`), and the CAN log: candump `.log` written by the core itself (`CandumpLog`),
the other formats with python-can's own writers (`FrameLog`)."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from .native import mc


def message(frame: tuple[int, int, int, bytes], wall_offset: float, channel: str) -> can.Message:
    """A frame of the core's (t_ns, id, flags, data) as python-can's Message, in wall-clock time."""
    t_ns, can_id, flags, data = frame
    return can.Message(timestamp=t_ns * 1e-9 + wall_offset, arbitration_id=can_id, data=data,
                       is_extended_id=bool(flags & mc.FLAG_EXTENDED), is_error_frame=bool(flags & mc.FLAG_ERROR),
                       is_remote_frame=bool(flags & mc.FLAG_RTR), is_rx=not flags & mc.FLAG_TX, channel=channel)


class CoreBus(can.BusABC):
    """python-can's face of the core, for the canopen library: frames it sends are queued for the
    core's next period; it receives the frames the core does not use itself (SDO answers, NMT,
    heartbeats, EMCY, unknown ids)."""

    def __init__(self, core: Any, channel: str, wall_offset: float, dispatch: Callable[[], None] | None = None):
        self._core = core
        self._wall_offset = wall_offset
        self._pending: deque[can.Message] = deque()
        self._dispatch = dispatch  # stepped clock: hand answers to the listeners at once
        self.channel_info = f'fivebar motor core ({channel})'
        super().__init__(channel=channel)
        self.channel = channel

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        flags = (mc.FLAG_EXTENDED if msg.is_extended_id else 0) | (mc.FLAG_RTR if msg.is_remote_frame else 0)
        if not self._core.send_frame(msg.arbitration_id, bytes(msg.data), flags):
            raise can.CanOperationError("the motor core's transmit queue is full")
        if self._dispatch is not None:
            self._dispatch()

    def take(self) -> list[can.Message]:
        return [message(f, self._wall_offset, self.channel) for f in self._core.recv_frames()]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not self._pending:
            self._pending.extend(self.take())
        if not self._pending and timeout != 0.0:
            self._core.wait_event(1.0 if timeout is None else timeout)
            self._pending.extend(self.take())
        return (self._pending.popleft() if self._pending else None), False


class FrameLog:
    """python-can's own writer (.asc, .blf, ... by extension) for every frame through the core,
    drained by a Python thread (`native` False)."""

    native = False

    def __init__(self, core: Any, path: str, wall_offset: float, channel: str):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._core = core
        self._writer = can.Logger(path)
        self._wall_offset, self._channel = wall_offset, channel
        self._lost = 0

    def drain(self) -> None:
        """The core's log ring into the writer, and the frames it had no room for as lost."""
        self.write(self._core.pop_log(), self._core.snapshot(False).log_dropped)

    def write(self, frames: list[tuple[int, int, int, bytes]], lost: int) -> None:
        for f in frames:
            self._writer.on_message_received(message(f, self._wall_offset, self._channel))
        if lost > self._lost:
            text = f'fivebar motor core: {lost - self._lost} frames lost from this log (ring full)'
            self._lost = lost
            # In the log's own time base (a stepped clock's is not the wall clock): the ring keeps
            # the oldest frames, so the lost ones came after the last frame written.
            stamp = frames[-1][0] * 1e-9 + self._wall_offset if frames else time.time()
            log_event = getattr(self._writer, 'log_event', None)
            if log_event is not None:  # ASC and BLF carry text events
                log_event(text, stamp)
            else:  # candump .log has no comments: a note beside it
                with open(self.path + '.lost', 'a') as note:
                    note.write(f'{stamp:.6f} {text}\n')

    def stop(self) -> None:
        self._writer.stop()


class CandumpLog:
    """The candump log (.log) the core writes itself, on a native thread of its own that drains
    the log ring every `drain_s` (0: at each `drain`, a stepped clock), in python-can's
    CanutilsLogWriter's lines byte for byte (native/canlog.hpp): no Python, no GIL per frame."""

    native = True

    def __init__(self, core: Any, path: str, wall_offset: float, channel: str, drain_s: float):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._core = core
        core.open_log(path, wall_offset, channel, drain_s)

    def drain(self) -> None:
        """Everything in the ring written out now."""
        self._core.flush_log()

    def stop(self) -> None:
        self._core.close_log()


def open_frame_log(core: Any, path: str, wall_offset: float, channel: str, drain_s: float) -> FrameLog | CandumpLog:
    """The log of every frame through `core`, by the file's extension: `.log` written natively,
    any other format python-can writes (.asc, .blf; ValueError for one it does not) by python-can."""
    if Path(path).suffix.lower() == '.log':  # as python-can picks its writer; '.log.gz' stays python-can's
        return CandumpLog(core, path, wall_offset, channel, drain_s)
    return FrameLog(core, path, wall_offset, channel)
