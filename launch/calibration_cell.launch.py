"""The simulated calibration cell on a real ROS 2 install: ros2 launch dual_psd_calib calibration_cell.launch.py

Starts sim_robot, psd_driver (mode sim), recorder, calibration_service and
aimer with their params files from share/dual_psd_calib/config. For a real
cell, drop sim_robot (your robot driver publishes /joint_states and takes
/forward_position_controller/commands) and set psd_driver's mode to serial.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch_ros.actions import Node

NODES = ("sim_robot", "psd_driver", "recorder", "calibration_service", "aimer")


def generate_launch_description():
    config = os.path.join(get_package_share_directory("dual_psd_calib"), "config")
    return LaunchDescription([
        Node(package="dual_psd_calib", executable=name, name=name, output="screen",
             parameters=[os.path.join(config, f"{name}.params.yaml")])
        for name in NODES
    ])
