# The calibration cell on a real ABB IRB120 behind PickNikRobotics/abb_ros2 (RWS + EGM).
#   ros2 launch dual_psd_calib real_cell.launch.py params_file:=<this file>
# or per node: ros2 run dual_psd_calib aimer --ros-args --params-file abb_ros2.params.yaml
# abb_ros2 publishes /joint_states (joint_state_broadcaster, joint_1 .. joint_6) and takes set points on
# forward_command_controller_position (EGM passes each one straight on: the aimer streams limited ones)
# or trajectories on joint_trajectory_controller. Keys /**/<node>: they apply under any namespace.
/**/aimer:
  ros__parameters:
    command_interface: position
    position_command_topic: forward_command_controller_position/commands
    trajectory_command_topic: joint_trajectory_controller/joint_trajectory
    velocity_scale: 0.1             # start slow on a real arm; raise once the cell is known
    acceleration_scale: 0.5
    command_rate_hz: 250.0          # EGM's rate
    move_timeout_s: 30.0            # a slow arm: give a move time to arrive
    min_poses_per_placement: 5
/**/recorder:
  ros__parameters:
    position_command_topic: forward_command_controller_position/commands
    trajectory_command_topic: joint_trajectory_controller/joint_trajectory
/**/psd_driver:
  ros__parameters:
    mode: serial
    port: /dev/serial/by-id/usb-PSD-if00-port0   # your device's stable name (see the README's udev rule)
    baudrate: 115200
    frame_format: psd2
