# Parameters of the sim_robot node, with their defaults (SI units).
#   ros2 run dual_psd_calib sim_robot --ros-args --params-file sim_robot.params.yaml
# All are read at start-up (read-only afterwards).
/**/sim_robot:
  ros__parameters:
    cell_file: ""                    # sim cell YAML; "" = the packaged config/sim_cell.yaml
    rate_hz: 250.0                   # simulation and joint_states rate [Hz], 10..2000
    command_interface: position      # position: forward_position_controller/commands
                                     # trajectory: joint_trajectory_controller/joint_trajectory
    max_acceleration_rad_s2: 30.0    # per-joint acceleration limit [rad/s^2], 0.1..1000
    velocity_scale: 1.0              # fraction of the model's rated joint speeds, 0.01..1
    encoder_noise_rad: 1.0e-05       # white reading noise std per sample [rad], 0..0.01
    encoder_bias_rad: 1.7453292519943295e-05   # reading bias std, redrawn at each rest (0.001 deg) [rad], 0..0.01
    encoder_resolution_rad: 0.0      # reading quantisation step [rad]; 0 = none
    initial_placement: ""            # start at this placement's start pose; "" = the cell's first placement
    initial_positions: []            # six start readings [rad]; empty = the placement's start pose
    seed: 0                          # seed of the encoder noise generator
    max_command_step_rad: 0.0        # strict mode, like a real driver: reject a position command farther than
                                     # this from the arm (ERROR in /diagnostics) [rad]; 0 = off
