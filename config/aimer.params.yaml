# Parameters of the aimer node, with their defaults (SI units).
#   ros2 run dual_psd_calib aimer --ros-args --params-file aimer.params.yaml
/**/aimer:
  ros__parameters:
    model_file: ""                  # robot model YAML; "" = the packaged IRB120
    command_interface: position     # position | trajectory
    position_command_topic: forward_position_controller/commands          # Float64MultiArray set points
    trajectory_command_topic: joint_trajectory_controller/joint_trajectory # JointTrajectory
    gain: 1.0                       # servo gain lambda, 0.05..1.5
    damping_m_per_rad: 0.001        # damped least squares mu [m/rad]
    tolerance_m: 2.0e-06            # aimed when every spot coordinate is within this [m]
    max_iterations: 10              # servo budget of one aim
    max_step_rad: 0.008726646259971648     # cap of one servo step per joint (0.5 deg)
    probe_step_rad: 0.0008726646259971648  # probing move per joint (0.05 deg)
    move_step_rad: 0.2617993877991494      # largest joint step of a move along/about the beam (15 deg)
    drift_limit_m: 0.001            # moves shorten their steps when the spots drift further [m]
    limit_margin_rad: 0.017453292519943295 # keep 1 deg from every joint limit
    design_s_m: [-0.12, 0.0, 0.12]  # campaign: slides along the beam [m]
    design_phi_rad: [-1.5707963267948966, 0.0, 1.5707963267948966]   # campaign: rolls about the beam [rad]
    design_optimise: false    # campaign: choose the (s, phi) extents from the first aimed pose (min predicted std, reachable)
    design_criterion: A       # design_optimise: A (sum of variances) or D (determinant)
    spot_samples: 10                # spot pairs per measurement block
    stable_tolerance_m: 4.0e-06     # two consecutive blocks agree within this: settled [m]
    arrive_tolerance_rad: 0.0001    # the arm has arrived when every reading is this close [rad]
    still_velocity_rad_s: 0.002     # and every joint velocity below this [rad/s]
    move_timeout_s: 10.0            # give up when the arm does not arrive [s]
    spot_timeout_s: 2.0             # give up without settled spots [s]
    record_service: recorder/record # service that records a joint set
    record_settle_s: 0.4            # wait this long still before asking to record [s]
    velocity_scale: 0.1             # fraction of the model's rated joint speeds the moves use, 0.001..1
    acceleration_scale: 0.5         # fraction of the model's joint acceleration limits, 0.001..1
    command_rate_hz: 250.0          # position set points per second while moving (EGM's rate), 10..1000
    min_poses_per_placement: 5      # a campaign that records fewer poses than this fails
