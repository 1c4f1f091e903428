"""The packing cell on a full ROS 2 install: the three nodes as processes, one parameters file.

    ros2 launch fivebar_packing packing_cell.launch.py [namespace:=/cell2] [params_file:=...]
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory('fivebar_packing'), 'config', 'packing_cell.yaml')
    params = LaunchConfiguration('params_file')
    namespace = LaunchConfiguration('namespace')
    nodes = [Node(package='fivebar_packing', executable=name, namespace=namespace, parameters=[params],
                  output='screen', emulate_tty=True)
             for name in ('synthesis_node', 'trajectory_node', 'can_bridge_node')]
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default_params, description='all nodes\' parameters'),
        DeclareLaunchArgument('namespace', default_value='fivebar', description='the cell\'s namespace'),
        *nodes,
    ])
