# Parameters of the recorder node, every one at its default.
# ros2 run dual_psd_calib recorder --ros-args --params-file recorder.params.yaml
/**/recorder:
  ros__parameters:
    # Directory for the bags: each run (start, or after a clear) is a new rosbag2 bag
    # <bag_prefix>_<UTC time>[_n] (never overwritten). ~ is expanded; created if missing.
    output_dir: "~/.ros/dual_psd_calib/bags"
    # rosbag2 storage: sqlite3 or mcap.
    storage: "sqlite3"
    # Also record the raw /joint_states, /psd1/spot, /psd2/spot and command streams (for bag_replay).
    record_streams: true
    # The raw streams are committed to disk this often; a killed recorder loses at most this much
    # of them. Joint sets are committed before record answers [s] (0.05 .. 1).
    flush_period_s: 0.5
    # Subscription queue of each stream: messages that may arrive while the recorder is busy
    # committing to disk (2000: 100 ms at 20 kHz) (10 .. 1000000).
    queue_depth: 2000
    # Bag directory names are <bag_prefix>_<UTC time>[_n].
    bag_prefix: "calib"
    # Robot model YAML stored in the bag's custom data ("" = the packaged IRB120).
    model_file: ""
    # Cell / campaign design YAML stored in the bag's custom data ("" = none).
    cell_file: ""
    # Placement labels are <prefix>_1, <prefix>_2, ... (header.frame_id of each joint set).
    placement_prefix: "placement"
    # Each spot, averaged over the settle window, must be within this of its PSD centre [m] (1e-7 .. 1e-3).
    spot_tolerance_m: 5.0e-6
    # Still: no joint moves more than this within the settle window [rad] (spread of the window's
    # thirds' averages, so encoder reading noise is not taken for motion) (1e-7 .. 1e-2).
    still_tolerance_rad: 2.0e-5
    # Readings are averaged over this window, in which the arm must be still [s] (0.02 .. 5).
    settle_window_s: 0.3
    # Spots older than this are stale: record refuses [s] (0.005 .. 10).
    spot_max_age_s: 0.2
    # joint_states older than this are stale: record refuses [s] (0.005 .. 10).
    joint_states_max_age_s: 0.2
    # If > 0 and joint_states carry velocities, every joint's RMS velocity over the settle window
    # must be below this [rad/s]; 0 = velocities not checked (0 .. 10).
    still_velocity_tolerance_rad_s: 0.0
    # The arm's six joint names in the model's order (the order of every joint set).
    joint_names: ["joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6"]
    # Command topics recorded into the bag (abb_ros2: forward_command_controller_position/commands).
    position_command_topic: forward_position_controller/commands
    trajectory_command_topic: joint_trajectory_controller/joint_trajectory
