# Parameters of the bag_replay node, at their defaults (SI units). Generated from the node's
# declarations by `python -m dual_psd_calib.nodes.params_files`: edit the node, not this file.
#   ros2 run dual_psd_calib bag_replay --ros-args --params-file bag_replay.params.yaml
# Keyed /**/<node>: it applies under any namespace.
/**/bag_replay:
  ros__parameters:
    # the bag to replay (a rosbag2 directory or a .mcap / .db3 file).
    bag: ""
    # replay speed, x real time. Range 0.01 .. 1000.
    rate: 1.0
    # replay again and again until stopped.
    loop: false
    # only these topics (['']: all).
    topics: [""]
    # exit when the bag has been played (false: keep latched topics up).
    exit_at_end: false
    # publish /clock (rosgraph_msgs/Clock) from the bag's time, at most every 25 ms of bag time and before
    # every message, for nodes with use_sim_time:=true.
    clock: false
    # wait this long before the first message, so subscribers are connected [s]. Range 0 .. 60.
    start_delay_s: 1.0
    # before the start delay, wait until every replayed topic has at least this many subscribers, /clock
    # too (0: do not wait): on a loaded machine discovery can take longer than any delay. Range 0 .. 100.
    wait_for_subscribers: 0
