"""A recording session without ROS: the continuous file(s), the fault ring, decimation, flushing.

The recorder's writer thread feeds it the messages as received and the bridge's faults, and ticks
it with the time; it flushes every `flush_s` (at least once a second by default), so that a
SIGKILL loses no more. `also` gets every message kept (the Foxglove server's channels).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from .conventions import TopicSpec
from .ring import FaultRing
from .writer import Message, RotatingWriter

SETPOINTS = 'joint_trajectory'
# trajectory_node's copy of every n-th setpoint message, at its decimated_rate_hz (100 by default):
# a decimated recording at up to that rate is taken from it, under SETPOINTS' name
DECIMATED = 'joint_trajectory/decimated'
DECIMATED_HZ = 100.0
BRIDGE_STATE = 'can_bridge/state'
# (topic relative to the cell's namespace, or absolute; type): what a cell publishes and a
# recording keeps (docs/recording.md); the setpoint stream last
TOPICS: tuple[tuple[str, str], ...] = (
    ('joint_states', 'sensor_msgs/msg/JointState'),
    ('cycle_event', 'std_msgs/msg/String'),
    ('suction', 'std_msgs/msg/Bool'),
    ('cycle_state', 'std_msgs/msg/String'),
    (BRIDGE_STATE, 'std_msgs/msg/String'),
    ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray'),
    ('mechanism', 'std_msgs/msg/String'),
    ('crank_profile', 'trajectory_msgs/msg/JointTrajectory'),
    (SETPOINTS, 'trajectory_msgs/msg/JointTrajectory'),
)


def full_name(ns: str, topic: str) -> str:
    """topic in namespace ns (absolute topics as they are)."""
    return topic if topic.startswith('/') else f'{ns.rstrip("/")}/{topic}'


@dataclass
class Recording:
    writer: RotatingWriter | None
    ring: FaultRing | None = None
    flush_s: float = 1.0
    min_interval_s: dict[str, float] = field(default_factory=dict)  # topic -> decimation interval
    also: Callable[[Message], None] | None = None
    kept: int = 0
    dropped: int = 0  # decimated away
    _due: dict[str, int] = field(default_factory=dict)  # decimation: the next slot's start
    _last_flush: int | None = None

    def __post_init__(self) -> None:
        if not 0 < self.flush_s <= 1.0:
            raise ValueError(f'flush_s must be in (0, 1] s (a SIGKILL loses up to that), not {self.flush_s}')
        if self.writer is None and self.ring is None:
            raise ValueError('nothing to record to: give an output file, a fault folder or both')

    def add_topic(self, spec: TopicSpec) -> None:
        if self.writer is not None:
            self.writer.add_topic(spec)
        if self.ring is not None:
            self.ring.add_topic(spec)

    def handle(self, msg: Message) -> None:
        interval = self.min_interval_s.get(msg.topic)
        if interval is not None:
            # one message per slot of `interval`: the first at or after each slot's start, so the
            # kept rate is 1 / interval on average whatever the jitter of the arrivals
            step = int(interval * 1e9)
            due = self._due.get(msg.topic)
            if due is not None and msg.log_time < due:
                self.dropped += 1
                return
            self._due[msg.topic] = msg.log_time + step if due is None or msg.log_time - due >= step else due + step
        self.kept += 1
        if self.writer is not None:
            self.writer.write(msg)
        if self.ring is not None:
            self.ring.add(msg)
        if self.also is not None:
            self.also(msg)

    def fault(self, t_ns: int, reason: str) -> None:
        if self.ring is not None:
            self.ring.fault(t_ns, reason)

    def tick(self, now_ns: int) -> None:
        """Flush when flush_s has passed since the last flush; close a fault file whose window passed."""
        if self.ring is not None:
            self.ring.tick(now_ns)
        if self._last_flush is None:
            self._last_flush = now_ns
        elif now_ns - self._last_flush >= self.flush_s * 1e9:
            self._last_flush = now_ns
            if self.writer is not None:
                self.writer.flush()
            if self.ring is not None:
                self.ring.flush()

    def close(self) -> None:
        try:
            if self.ring is not None:
                self.ring.close()
        finally:
            if self.writer is not None:
                self.writer.close()

    def close_after_error(self) -> None:
        """Close what still can be closed; what cannot stays readable up to its last flush."""
        for part in (self.ring, self.writer):
            if part is None:
                continue
            try:
                part.close()
            except (OSError, ValueError):
                part.abandon()
