# Parameters of the recorder node, at their defaults (SI units). Generated from the node's
# declarations by `python -m dual_psd_calib.nodes.params_files`: edit the node, not this file.
#   ros2 run dual_psd_calib recorder --ros-args --params-file recorder.params.yaml
# Keyed /**/<node>: it applies under any namespace.
/**/recorder:
  ros__parameters:
    # directory for the bags, one new bag per run, never overwritten (~ expanded; created if missing).
    output_dir: "~/.ros/dual_psd_calib/bags"
    # rosbag2 storage of the bags (one of: sqlite3, mcap).
    storage: "sqlite3"
    # also record the raw joint_states, spot and command streams (for replay).
    record_streams: true
    # the raw streams are committed to disk this often: at most this much of them is lost if the recorder
    # is killed [s] (joint sets are committed at once). Range 0.05 .. 1.
    flush_period_s: 0.5
    # subscription queue of each stream: messages that may arrive while the recorder is busy committing to
    # disk (2000: 100 ms at 20 kHz). Range 10 .. 1e+06.
    queue_depth: 2000
    # bag directory names are <prefix>_<UTC time>[_n] (a plain name, no '/').
    bag_prefix: "calib"
    # robot model YAML stored in the bag's custom data ('' = the packaged IRB120).
    model_file: ""
    # cell / campaign design YAML stored in the bag's custom data ('' = none).
    cell_file: ""
    # placement labels are <prefix>_1, <prefix>_2, ... (header.frame_id of each joint set).
    placement_prefix: "placement"
    # each spot, averaged over the settle window, must be within this of its PSD centre [m]. Range 1e-07
    # .. 0.001.
    spot_tolerance_m: 5.0e-06
    # the arm is still when no joint moves more than this within the settle window [rad] (spread of the
    # window's thirds' averages, so reading noise is not motion). Range 1e-07 .. 0.01.
    still_tolerance_rad: 2.0e-05
    # readings are averaged over this window, in which the arm must be still [s]. Range 0.02 .. 5.
    settle_window_s: 0.3
    # spots older than this are stale and refuse a record [s]. Range 0.005 .. 10.
    spot_max_age_s: 0.2
    # joint_states older than this are stale and refuse a record [s]. Range 0.005 .. 10.
    joint_states_max_age_s: 0.2
    # if > 0 and joint_states carry velocities: the RMS velocity of every joint over the settle window
    # must be below this [rad/s] (0: velocities are not checked). Range 0 .. 10.
    still_velocity_tolerance_rad_s: 0.0
    # position command topic recorded (abb_ros2: forward_command_controller_position/commands). Read-only
    # (set at start-up).
    position_command_topic: "forward_position_controller/commands"
    # joint trajectory topic recorded. Read-only (set at start-up).
    trajectory_command_topic: "joint_trajectory_controller/joint_trajectory"
    # the six joint names of the arm, in the model's order (the order of every joint set).
    joint_names: ["joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6"]
