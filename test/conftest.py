"""Test session set-up: every DDS participant stays on loopback, in a domain of its own."""

import os

# Set before anything imports rclpy: no DDS traffic may leave loopback, and parallel or
# concurrent test runs must not see each other's nodes.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(1 + os.getpid() % 100))
os.environ.setdefault('MPLBACKEND', 'Agg')
