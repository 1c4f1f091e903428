"""ros/spin.PolledTakers on a thread of their own: messages taken with no executor spinning at all,
in order or newest only, topics added while the thread runs, and the tail taken at destroy."""

import os
import threading

from rclpy.duration import Duration
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from fivebar_packing.ros.spin import PolledTakers

from ..support.rclpy_harness import outside_client, wait_for

DEEP = QoSProfile(depth=200, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)


def test_threaded_takers_take_every_message_in_order_or_the_newest_without_an_executor():
    with outside_client(os.environ['ROS_DOMAIN_ID'], 'takers_test') as (node, _ex):
        pub = node.create_publisher(String, 'takers_test/all', DEEP)
        got_all: list[str] = []
        got_newest: list[str] = []
        threads: set[str] = set()

        def on_all(raw, info):
            threads.add(threading.current_thread().name)
            got_all.append(raw)

        takers = PolledTakers(node, 50.0, thread='test takes')
        try:
            takers.add(String, 'takers_test/all', lambda msg, _: on_all(msg.data, None), raw=False, qos=DEEP,
                       newest_only=False)
            wait_for(lambda: pub.get_subscription_count() >= 1, 30.0, 'the taker subscribed')
            for k in range(100):
                pub.publish(String(data=str(k)))
            wait_for(lambda: len(got_all) == 100, 30.0, f'100 messages taken, {len(got_all)} so far')
            assert got_all == [str(k) for k in range(100)] and threads == {'test takes'}
            # a topic added while the thread runs: newest only, each take passes one on
            pub2 = node.create_publisher(String, 'takers_test/newest', DEEP)
            takers.add(String, 'takers_test/newest', lambda msg, _: got_newest.append(msg.data), raw=False, qos=DEEP)
            wait_for(lambda: pub2.get_subscription_count() >= 1, 30.0, 'the second taker subscribed')
            for k in range(50):
                pub2.publish(String(data=str(k)))
            wait_for(lambda: got_newest and got_newest[-1] == '49', 30.0, f'the newest taken: {got_newest}')
            assert got_newest == sorted(got_newest, key=int) and len(got_newest) < 50
            # the thread ends; what comes after it is taken by destroy, before the subscriptions go
            takers.stop()
            pub.publish(String(data='tail'))
            assert pub.wait_for_all_acked(Duration(seconds=30)), 'the tail never reached the reader'
            assert got_all[-1] == '99'
        finally:
            takers.destroy()
        assert got_all[-1] == 'tail' and takers.takers == []
