"""Re-identify a recorded experiment: ros2 launch dual_psd_calib replay.launch.py bag:=/path/to/bag

Starts bag_replay (the bag's topics, joint sets latched) and a fresh
calibration_service with their params files; then call
/calibration/identify as in the live cell.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

NODES = ("bag_replay", "calibration_service")


def generate_launch_description():
    config = os.path.join(get_package_share_directory("dual_psd_calib"), "config")
    overrides = {"bag_replay": [{"bag": LaunchConfiguration("bag"), "rate": LaunchConfiguration("rate")}]}
    return LaunchDescription([
        DeclareLaunchArgument("bag", description="the bag to replay"),
        DeclareLaunchArgument("rate", default_value="1.0", description="replay speed, x real time"),
        *(Node(package="dual_psd_calib", executable=name, name=name, output="screen",
               parameters=[os.path.join(config, f"{name}.params.yaml"), *overrides.get(name, [])])
          for name in NODES),
    ])
