# Parameters of the sim_robot node, at their defaults (SI units). Generated from the node's
# declarations by `python -m dual_psd_calib.nodes.params_files`: edit the node, not this file.
#   ros2 run dual_psd_calib sim_robot --ros-args --params-file sim_robot.params.yaml
# Keyed /**/<node>: it applies under any namespace.
/**/sim_robot:
  ros__parameters:
    # sim cell YAML ('' = the packaged sim cell). Read-only (set at start-up).
    cell_file: ""
    # simulation and joint_states publish rate [Hz]. Range 10 .. 2000. Read-only (set at start-up).
    rate_hz: 250.0
    # which command topic to follow (one of: position, trajectory). Read-only (set at start-up).
    command_interface: "position"
    # acceleration limit of every joint [rad/s^2]. Range 0.1 .. 1000. Read-only (set at start-up).
    max_acceleration_rad_s2: 30.0
    # fraction of the model's rated joint speeds. Range 0.01 .. 1. Read-only (set at start-up).
    velocity_scale: 1.0
    # after each stop the arm rings down for this long, like a real servo (a damped 10 Hz oscillation from
    # the move's tracking lag, 0.2 ms at its peak speed), in the readings and the true positions [s]; 0 =
    # stops dead. Range 0 .. 5. Read-only (set at start-up).
    settle_time_s: 0.2
    # white noise std of each joint reading, per sample [rad]. Range 0 .. 0.01. Read-only (set at start-
    # up).
    encoder_noise_rad: 1.0e-05
    # std of the reading bias, redrawn each time the arm comes to rest [rad]. Range 0 .. 0.01. Read-only
    # (set at start-up).
    encoder_bias_rad: 1.7453292519943296e-05
    # reading quantisation step [rad] (0 = none). Range 0 .. 0.01. Read-only (set at start-up).
    encoder_resolution_rad: 0.0
    # start at this sim-cell placement's start pose ('' = the first placement). Read-only (set at start-
    # up).
    initial_placement: ""
    # six start joint readings [rad] (empty = the placement's start pose). Read-only (set at start-up).
    initial_positions: []
    # seed of the encoder noise generator. Read-only (set at start-up).
    seed: 0
    # strict mode, like a real driver: a position command farther than this from where the arm is is
    # rejected (ERROR in /diagnostics) [rad]; 0 = off, every set point is ramped to. Range 0 .. 10. Read-
    # only (set at start-up).
    max_command_step_rad: 0.0
