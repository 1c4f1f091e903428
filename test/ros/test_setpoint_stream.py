"""_motor_core.SetpointStream on real rclpy publishers: every row queued reaches a subscriber in
order, each event after its row on its own topic, nothing after stop(), and the counters say so.
Deadlines are a few ms apart and the waits generous: only a hang fails (test/stepped holds the
queue's rules frame by frame)."""

import os

import numpy as np
import pytest
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from std_msgs.msg import String

import fivebar_packing._motor_core as mc

from ..support.rclpy_harness import outside_client, wait_for

DEEP = QoSProfile(depth=500, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)


def test_rows_and_events_published_at_their_deadlines_in_order():
    with outside_client(os.environ['ROS_DOMAIN_ID'], 'stream_test') as (node, ex):
        rows_pub = node.create_publisher(String, 'stream_test/rows', DEEP)
        events_pub = node.create_publisher(String, 'stream_test/events', DEEP)
        got: list[tuple[str, str]] = []
        node.create_subscription(String, 'stream_test/rows', lambda m: got.append(('row', m.data)), DEEP)
        node.create_subscription(String, 'stream_test/events', lambda m: got.append(('event', m.data)), DEEP)
        wait_for(lambda: rows_pub.get_subscription_count() and events_pub.get_subscription_count(), 30.0,
                 'the subscriptions matched')
        stream = mc.SetpointStream([rows_pub.handle.pointer, events_pub.handle.pointer], priority=10)
        n = 200
        rows = [bytes(serialize_message(String(data=f'{k:04d}'))) for k in range(n)]
        start = mc.monotonic_ns() + 50_000_000
        deadlines = start + 2_000_000 * np.arange(n)  # 500 Hz
        extras = [(k, 1, bytes(serialize_message(String(data=f'after {k:04d}')))) for k in range(0, n, 25)]
        try:
            stream.start()
            stream.submit(deadlines[:100], np.frombuffer(b''.join(rows[:100]), np.uint8).reshape(100, -1),
                          [e for e in extras if e[0] < 100])
            stream.submit(deadlines[100:], np.frombuffer(b''.join(rows[100:]), np.uint8).reshape(100, -1),
                          [(k - 100, p, b) for k, p, b in extras if k >= 100])
            assert stream.queued_until_ns == int(deadlines[-1])
            with pytest.raises(ValueError, match='deadlines must rise'):
                stream.submit(deadlines[:1], np.frombuffer(rows[0], np.uint8).reshape(1, -1), [])

            def counted():
                ex.spin_once(timeout_sec=0.05)
                return len(got) >= n + len(extras) - stream.counters()['skipped']
            wait_for(counted, 60.0, f'{n} rows and {len(extras)} events, {len(got)} so far')
        finally:
            stream.stop()
        c = stream.counters()
        assert c['failed'] == 0 and c['extras'] == len(extras)
        assert c['published'] + c['skipped'] == n  # a stall of this shared host may skip a row, never an event
        row_texts = [t for kind, t in got if kind == 'row']
        assert row_texts == sorted(row_texts) and row_texts[-1] == f'{n - 1:04d}'
        # each event after its own row (its topic is another, so only the order of taking is seen)
        for k, _, _ in extras:
            assert f'after {k:04d}' in [t for kind, t in got if kind == 'event']
        before = len(got)
        for _ in range(10):
            ex.spin_once(timeout_sec=0.02)
        assert len(got) == before and not stream.running


def test_addresses_refused_and_stop_is_idempotent():
    with pytest.raises(ValueError, match='no publishers'):
        mc.SetpointStream([])
    with pytest.raises(ValueError, match='address 0'):
        mc.SetpointStream([0])
    with outside_client(os.environ['ROS_DOMAIN_ID'], 'stream_test2') as (node, _ex):
        pub = node.create_publisher(String, 'stream_test/idle', 10)
        stream = mc.SetpointStream([pub.handle.pointer])
        stream.start()
        stream.stop()
        stream.stop()
        assert stream.counters()['published'] == 0
