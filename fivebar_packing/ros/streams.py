"""Setpoint streams told apart by the identity each one carries (can_bridge_node).

trajectory_node writes `<node's full name>#<session>` into every setpoint message's
header.frame_id (`stream_identity`); the session is drawn at its start, so a restarted node is a
new stream. rclpy's message info carries no publisher id, and message numbering cannot tell two
series apart that restart together; an identity in the message can. The core follows one stream
(its `stream` number, which the native feedback path draws from the identity: native/feedback.hpp)
and refuses every other while it does; a publisher that names no identity (an empty frame_id) is
a stream of its own too.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from rclpy.node import Node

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


def describe_identity(frame_id: str) -> str:
    node, sep, session = frame_id.rpartition('#')
    if sep and node.startswith('/') and session:
        return f'{node} (session {session})'
    return f'a publisher without an identity (frame_id {frame_id!r})'


def stream_namer(streams: list[tuple[int, str, int]]) -> Callable[[int], str]:
    """Names of stream numbers from the feedback path's table [(number, frame_id, windows
    refused)]; a number no longer in it by itself."""
    names = {number: describe_identity(frame_id) for number, frame_id, _ in streams}
    return lambda stream: names.get(stream, f'stream {stream:016x}')


def describe_streams(streams: list[tuple[int, str, int]], followed: int) -> str:
    """The followed stream and those refused while it was followed (the core numbers an
    identity; 0: none)."""
    name = stream_namer(streams)
    text = f'following {name(followed)}' if followed else 'following none yet'
    refused = sorted((number, n) for number, _, n in streams if n)
    if refused:
        text += '; refused: ' + ', '.join(f'{name(s)} ({n} windows)' for s, n in refused)
    return text
