# Parameters of the fake_psd_device node (the dual-PSD device simulated on a pty), every one at its default.
# ros2 run dual_psd_calib fake_psd_device --ros-args --params-file fake_psd_device.params.yaml
# (or: dual-psd-calib fake-device --link /tmp/psd_port); then psd_driver mode:=serial port:=/tmp/psd_port
/**/fake_psd_device:
  ros__parameters:
    frame_format: "psd2"      # psd2 | quadrant
    corrupt_fraction: 0.0     # fraction of the lines damaged on purpose, 0..1 (run-time changeable)
    corruption_seed: 7
    intensity: 1000.0         # sum signal of a lit PSD (0 when the spot is off it)
    link: ""                  # also make this symlink point at the pty ("" = none; the path is printed)
    # quadrant model per PSD (frame_format quadrant), the same names and defaults as psd_driver's
    psd1_spot_radius_m: 1.0e-3
    psd1_gap_m: 0.0
    psd1_gains: [1.0, 1.0, 1.0, 1.0]
    psd1_half_width_m: 5.0e-3
    psd2_spot_radius_m: 1.0e-3
    psd2_gap_m: 0.0
    psd2_gains: [1.0, 1.0, 1.0, 1.0]
    psd2_half_width_m: 5.0e-3
    # the virtual device, as psd_driver mode sim
    rate_hz: 500.0            # frames per second (run-time changeable)
    stale_timeout_s: 0.5      # a joint state older than this: frames with no light [s]
    cell_file: ""             # sim cell YAML; "" = the packaged config/sim_cell.yaml
    saturation_m: 0.0
    placement: ""             # device placement label of the cell; "" = the first (run-time changeable)
    noise_m: -1.0             # PSD noise [m]; < 0 = the cell's
    joint_states_topic: sim/true_joint_states
    joint_names: [joint_1, joint_2, joint_3, joint_4, joint_5, joint_6]
    seed: -1
