# Parameters of the fake_psd_device node, at their defaults (SI units). Generated from the node's
# declarations by `python -m dual_psd_calib.nodes.params_files`: edit the node, not this file.
#   ros2 run dual_psd_calib fake_psd_device --ros-args --params-file fake_psd_device.params.yaml
# Keyed /**/<node>: it applies under any namespace.
/**/fake_psd_device:
  ros__parameters:
    # frames to write (one of: psd2, quadrant). Read-only (set at start-up).
    frame_format: "psd2"
    # fraction of the lines damaged on purpose (run-time changeable). Range 0 .. 1.
    corrupt_fraction: 0.0
    # sum signal of a lit PSD (0 when the spot is off it). Range 0 .. 1e+09. Read-only (set at start-up).
    intensity: 1000.0
    # also make this symlink point at the pty ('' = none). Read-only (set at start-up).
    link: ""
    # quadrant model of PSD1: 1/e^2 spot radius [m] (frame_format quadrant). Range 1e-06 .. 0.05. Read-
    # only (set at start-up).
    psd1_spot_radius_m: 0.001
    # quadrant model of PSD1: gap between quadrants [m]. Range 0 .. 0.01. Read-only (set at start-up).
    psd1_gap_m: 0.0
    # quadrant model of PSD1: relative gains of quadrants A, B, C, D. Read-only (set at start-up).
    psd1_gains: [1.0, 1.0, 1.0, 1.0]
    # quadrant model of PSD1: half side of the active area [m]. Range 1e-05 .. 0.1. Read-only (set at
    # start-up).
    psd1_half_width_m: 0.005
    # quadrant model of PSD2: 1/e^2 spot radius [m] (frame_format quadrant). Range 1e-06 .. 0.05. Read-
    # only (set at start-up).
    psd2_spot_radius_m: 0.001
    # quadrant model of PSD2: gap between quadrants [m]. Range 0 .. 0.01. Read-only (set at start-up).
    psd2_gap_m: 0.0
    # quadrant model of PSD2: relative gains of quadrants A, B, C, D. Read-only (set at start-up).
    psd2_gains: [1.0, 1.0, 1.0, 1.0]
    # quadrant model of PSD2: half side of the active area [m]. Range 1e-05 .. 0.1. Read-only (set at
    # start-up).
    psd2_half_width_m: 0.005
    # seed of the damage. Range 0 .. 2.14748e+09. Read-only (set at start-up).
    corruption_seed: 7
    # sim cell YAML ('' = the packaged config/sim_cell.yaml). Read-only (set at start-up).
    cell_file: ""
    # device placement label of the sim cell ('' = the first; may be changed at run time).
    placement: ""
    # PSD reading noise, 1-sigma per axis [m] (< 0 = the cell's psd_noise_m). Range -1 .. 0.001.
    noise_m: -1.0
    # spot publish rate [Hz]. Range 1 .. 5000.
    rate_hz: 500.0
    # a joint state older than this gives NaN spots [s]. Range 0.001 .. 60.
    stale_timeout_s: 0.5
    # joint states the virtual PSD sees (sim: the arm's true, noise-free positions). Read-only (set at
    # start-up).
    joint_states_topic: "sim/true_joint_states"
    # seed of the PSD noise (-1 = from the cell's seed). Range -1 .. 2.14748e+09. Read-only (set at start-
    # up).
    seed: -1
    # readings clip at +-this [m] (0 = no saturation). Range 0 .. 0.1. Read-only (set at start-up).
    saturation_m: 0.0
    # the six joint names, in model order. Read-only (set at start-up).
    joint_names: ["joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6"]
