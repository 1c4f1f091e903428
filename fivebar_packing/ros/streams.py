"""Setpoint streams told apart by the identity each one carries (can_bridge_node).

trajectory_node writes `<node's full name>#<session>` into every setpoint message's
header.frame_id (`stream_identity`); the session is drawn at its start, so a restarted node is a
new stream. rclpy's message info carries no publisher id, and message numbering cannot tell two
series apart that restart together; an identity in the message can. The core follows one stream
(its `stream` number) and refuses every other while it does; a publisher that names no identity
(an empty frame_id) is a stream of its own too.
"""

from __future__ import annotations

import hashlib
import time
from collections import OrderedDict

from rclpy.node import Node

from .cdr import peek_frame_id
from .spin import StartRefusedError

# How long the one-commander check looks for another setpoint publisher before a node may
# stream: longer than Fast DDS's participant announcement period (3 s), so that a first burst of
# announcements lost on a busy host is sent again within it (1 s was seen to miss the other node
# under load). It ends at once when one is found; the cell's first start waits longer anyway.
CLAIM_SETTLE_S = 3.5
UNNAMED = '_NODE_NAME_UNKNOWN_'  # rmw's name for a node whose endpoint is known before its name


def publisher_nodes(node: Node, topic: str) -> list[str]:
    """The full names of the nodes with a publisher on topic, as the graph knows them, sorted."""
    return sorted(f'{i.node_namespace.rstrip("/")}/{i.node_name}' for i in node.get_publishers_info_by_topic(topic))


def claim_stream(node: Node, topic: str) -> None:
    """One commander: return only if no node but `node` publishes on topic within CLAIM_SETTLE_S
    (discovery's time); else StartRefusedError names the other (exit code 4). Called before
    anything that could start a motion exists (subscriptions, services, the stream)."""
    me = node.get_fully_qualified_name()

    def others() -> list[str]:
        names = publisher_nodes(node, topic)
        if me in names:
            names.remove(me)  # this node's own publisher; a second node of the same name stays in
        return names
    end = time.monotonic() + CLAIM_SETTLE_S  # in the constructor: no executor runs the node yet
    found = others()
    # an endpoint is often discovered before its node's name (ROS's own discovery topic): wait
    # for the name too, to say who it is
    while (not found or any(UNNAMED in o for o in found)) and time.monotonic() < end:
        time.sleep(0.1)
        found = others()
    if found:
        raise StartRefusedError(
            f'another setpoint publisher is on {topic}: {", ".join(found)}; '
            'this node does not stream (one commander for the drives). Stop that one first.')


def stream_identity(node_name: str, session: int) -> str:
    """What trajectory_node writes into header.frame_id: `/fivebar/trajectory_node#<16 hex>`."""
    return f'{node_name}#{session:016x}'


def stream_number(frame_id: str) -> int:
    """The core's 64-bit number for an identity: the same for every message of one stream, never
    0 (which the core reports as 'no stream')."""
    return int.from_bytes(hashlib.blake2b(frame_id.encode(), digest_size=8).digest(), 'little') or 1


def describe_identity(frame_id: str) -> str:
    node, sep, session = frame_id.rpartition('#')
    if sep and node.startswith('/') and session:
        return f'{node} (session {session})'
    return f'a publisher without an identity (frame_id {frame_id!r})'


class SetpointStreams:
    """The streams seen on the setpoint topic: their numbers, names and refused windows."""

    KEEP = 16  # identities remembered (a stream long gone is forgotten)

    def __init__(self) -> None:
        self._names: OrderedDict[int, str] = OrderedDict()
        self.refused: dict[int, int] = {}  # windows refused per stream, while another was followed
        self.followed = 0  # the stream the core follows (0: none)
        self._last_followed = 0

    def identify(self, raw: bytes) -> int:
        """The stream number of a serialized setpoint message (from its header.frame_id)."""
        frame_id = peek_frame_id(raw)
        key = stream_number(frame_id or '')
        if key not in self._names:
            self._names[key] = describe_identity(frame_id or '')
            while len(self._names) > self.KEEP:
                self._names.popitem(last=False)
        return key

    def name(self, stream: int) -> str:
        return self._names.get(stream, f'stream {stream:016x}')

    def to_submit(self, newest: dict[int, bytes], last: int) -> list[tuple[int, bytes]]:
        """Which of this take's newest messages (by stream) go to the core, in order. While one
        stream is followed: its own first, then each other one, for the core to refuse. Else
        just one, as the core's mailbox holds one window: the stream followed last if it is
        there, otherwise the stream that sent the last message (`last`)."""
        if self.followed:
            return sorted(newest.items(), key=lambda kv: kv[0] != self.followed)
        pick = self._last_followed if self._last_followed in newest else last
        return [(pick, newest[pick])]

    def follow(self, stream: int) -> None:
        self.followed = stream
        if stream:
            self._last_followed = stream

    def refuse(self, stream: int) -> None:
        self.refused[stream] = self.refused.get(stream, 0) + 1
        if len(self.refused) > self.KEEP:
            self.refused.pop(next(iter(self.refused)))

    def describe(self) -> str:
        """The followed stream, and those refused while it was followed."""
        text = f'following {self.name(self.followed)}' if self.followed else 'following none yet'
        if self.refused:
            text += '; refused: ' + ', '.join(f'{self.name(s)} ({n} windows)' for s, n in sorted(self.refused.items()))
        return text
