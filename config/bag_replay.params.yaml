# Parameters of the bag_replay node, every one at its default.
# ros2 run dual_psd_calib bag_replay BAG [--rate R] [--loop]   (the command line wins over these)
/**/bag_replay:
  ros__parameters:
    # The bag to replay: a rosbag2 directory, or a .mcap / .db3 file.
    bag: ""
    # Replay speed, x real time (0.01 .. 1000).
    rate: 1.0
    # Replay again and again until stopped.
    loop: false
    # Only these topics ([""]: all of the bag's).
    topics: [""]
    # Exit when the bag has been played (false: keep the latched topics up until stopped).
    exit_at_end: false
    # Wait this long before the first message, so subscribers are connected [s] (0 .. 60).
    start_delay_s: 1.0
    # Publish /clock from the bag's time, for nodes with use_sim_time:=true.
    clock: false
