# Parameters of the aimer node, at their defaults (SI units). Generated from the node's
# declarations by `python -m dual_psd_calib.nodes.params_files`: edit the node, not this file.
#   ros2 run dual_psd_calib aimer --ros-args --params-file aimer.params.yaml
# Keyed /**/<node>: it applies under any namespace.
/**/aimer:
  ros__parameters:
    # robot model YAML ('' = the packaged IRB120). Read-only (set at start-up).
    model_file: ""
    # command topic to drive (one of: position, trajectory). Read-only (set at start-up).
    command_interface: "position"
    # std_msgs/Float64MultiArray set points, command_interface position (abb_ros2:
    # forward_command_controller_position/commands). Read-only (set at start-up).
    position_command_topic: "forward_position_controller/commands"
    # trajectory_msgs/JointTrajectory, command_interface trajectory. Read-only (set at start-up).
    trajectory_command_topic: "joint_trajectory_controller/joint_trajectory"
    # servo gain lambda. Range 0.05 .. 1.5.
    gain: 1.0
    # damped least squares mu [m/rad]. Range 0 .. 1.
    damping_m_per_rad: 0.001
    # aimed when every spot coordinate is within this [m]. Range 1e-07 .. 0.001.
    tolerance_m: 2.0e-06
    # servo budget of one aim. Range 1 .. 100.
    max_iterations: 10
    # cap of one servo step per joint [rad]. Range 1e-05 .. 0.2.
    max_step_rad: 0.008726646259971648
    # probing move of each joint to measure the image Jacobian [rad]. Range 1e-06 .. 0.01.
    probe_step_rad: 0.0008726646259971648
    # largest joint step of a move along/about the beam [rad]. Range 0.001 .. 0.5.
    move_step_rad: 0.2617993877991494
    # moves shorten their steps when the spots drift further [m]. Range 1e-05 .. 0.004.
    drift_limit_m: 0.001
    # keep this far from every joint limit [rad]. Range 0 .. 0.5.
    limit_margin_rad: 0.017453292519943295
    # campaign: slides along the beam from the first aimed pose [m].
    design_s_m: [-0.12, 0.0, 0.12]
    # campaign: rolls about the beam from the first aimed pose [rad].
    design_phi_rad: [-1.5707963267948966, 0.0, 1.5707963267948966]
    # campaign: choose the (s, phi) extents from the first aimed pose that minimise the predicted std
    # (reachable within the limits; as many levels as design_s_m / design_phi_rad have).
    design_optimise: false
    # design_optimise: A (sum of variances) or D (determinant) (one of: A, D).
    design_criterion: "A"
    # spot pairs averaged per measurement. Range 1 .. 1000.
    spot_samples: 10
    # two consecutive spot averages agree within this: settled [m]. Range 1e-08 .. 0.001.
    stable_tolerance_m: 4.0e-06
    # the arm has arrived when every reading is this close [rad]. Range 1e-06 .. 0.05.
    arrive_tolerance_rad: 0.0001
    # and every joint velocity below this [rad/s]. Range 1e-06 .. 1.
    still_velocity_rad_s: 0.002
    # give up when the arm does not arrive [s]. Range 0.1 .. 120.
    move_timeout_s: 10.0
    # give up without fresh spots [s]. Range 0.05 .. 60.
    spot_timeout_s: 2.0
    # service that records a joint set (std_srvs/Trigger). Read-only (set at start-up).
    record_service: "recorder/record"
    # wait this long still before asking to record [s]. Range 0 .. 10.
    record_settle_s: 0.4
    # fraction of the model's rated joint speeds the moves use. Range 0.001 .. 1.
    velocity_scale: 0.1
    # fraction of the model's joint acceleration limits the moves use. Range 0.001 .. 1.
    acceleration_scale: 0.5
    # position set points per second while moving (EGM's rate); trajectory points are 10 times sparser.
    # Range 10 .. 1000. Read-only (set at start-up).
    command_rate_hz: 250.0
    # a campaign fails when it records fewer poses than this. Range 1 .. 1000.
    min_poses_per_placement: 5
    # campaign: go to each design point in one move predicted from the poses recorded so far (an offsets
    # fit, kept across run_campaign calls, each a new placement) and reuse the last placement's device
    # sensitivity when the beam is near its line, else probe it by 4 moves (aim, acquire and campaign);
    # false: walk every move in drift-measuring steps and probe every joint, 13 moves (the step-wise
    # walk).
    predict_moves: true
    # run_campaign acquires first when the spots are not valid at its start, and also when its first aim
    # finds one missing.
    auto_acquire: true
    # acquire: the beam is within this of PSD1 at the start [m]. Range 0.001 .. 0.2.
    acquire_radius_m: 0.03
    # acquire: and its direction within this of the line [rad]. Range 0.001 .. 0.35.
    acquire_angle_rad: 0.05235987755982989
    # acquire: roughly how far PSD1 is ahead of the laser [m]. Range 0.05 .. 2.
    acquire_standoff_m: 0.3
