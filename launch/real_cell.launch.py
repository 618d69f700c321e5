"""The calibration cell on a real robot: ros2 launch dual_psd_calib real_cell.launch.py [args]

Starts psd_driver, recorder, calibration_service and aimer (your robot driver, e.g. abb_ros2, runs
apart and publishes /joint_states). Arguments (``ros2 launch ... --show-args``):

  psd_mode:=serial|sim   port:=/dev/serial/by-id/...   command_interface:=position|trajectory
  namespace:=<ns>        params_file:=<yaml>  (default: share/dual_psd_calib/config/abb_ros2.params.yaml)
  velocity_scale:=0.1

The params file is applied after each node's own packaged file; its keys are /**/<node>, so it applies
under the namespace too. Launch arguments that become parameters are typed (ParameterValue), so
``port:=1234`` stays a string and ``velocity_scale:=1`` a double.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, GroupAction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node, PushRosNamespace
from launch_ros.parameter_descriptions import ParameterValue

NODES = ("psd_driver", "recorder", "calibration_service", "aimer")


def generate_launch_description():
    config = os.path.join(get_package_share_directory("dual_psd_calib"), "config")
    arg = LaunchConfiguration
    typed = {
        "psd_driver": {"mode": ParameterValue(arg("psd_mode"), value_type=str),
                       "port": ParameterValue(arg("port"), value_type=str)},
        "aimer": {"command_interface": ParameterValue(arg("command_interface"), value_type=str),
                  "velocity_scale": ParameterValue(arg("velocity_scale"), value_type=float)},
    }
    nodes = [Node(package="dual_psd_calib", executable=name, name=name, output="screen",
                  parameters=[os.path.join(config, f"{name}.params.yaml"), arg("params_file"),
                              typed.get(name, {})])
             for name in NODES]
    return LaunchDescription([
        DeclareLaunchArgument("psd_mode", default_value="serial", choices=["serial", "sim"],
                              description="psd_driver mode: the real device on a serial port, or the virtual one"),
        DeclareLaunchArgument("port", default_value="/dev/ttyUSB0",
                              description="the PSD device's serial port (prefer /dev/serial/by-id/...)"),
        DeclareLaunchArgument("command_interface", default_value="position", choices=["position", "trajectory"],
                              description="aimer: stream position set points, or send joint trajectories"),
        DeclareLaunchArgument("velocity_scale", default_value="0.1",
                              description="aimer: fraction of the rated joint speeds (0.001 .. 1)"),
        DeclareLaunchArgument("namespace", default_value="", description="namespace of every node"),
        DeclareLaunchArgument("params_file", default_value=os.path.join(config, "abb_ros2.params.yaml"),
                              description="parameters for the real cell, applied after the packaged ones"),
        GroupAction([PushRosNamespace(arg("namespace")), *nodes]),
    ])
