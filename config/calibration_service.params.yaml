# Parameters of the calibration_service node, at their defaults (SI units). Generated from the node's
# declarations by `python -m dual_psd_calib.nodes.params_files`: edit the node, not this file.
#   ros2 run dual_psd_calib calibration_service --ros-args --params-file calibration_service.params.yaml
# Keyed /**/<node>: it applies under any namespace.
/**/calibration_service:
  ros__parameters:
    # robot model YAML ('' = the packaged IRB120). Read-only (set at start-up).
    model_file: ""
    # also identify the laser mount (b2, oy, oz; b1 is absorbed by joint_6).
    estimate_mount: false
    # residual: symmetric line deviations, or the paper's ratios (one of: symmetric, paper).
    method: "symmetric"
    # encoder noise per joint [rad] (< 0: the model's). Range -1 .. 0.1.
    sigma_q_rad: -1.0
    # PSD spot noise [m]. Range 1e-09 .. 0.01.
    sigma_psd_m: 2.0e-06
    # PSD1 distance beyond the closest laser position [m]. Range 0.001 .. 10.
    psd1_clearance_m: 0.18
    # PSD1 to PSD2 distance of the device [m]. Range 0.001 .. 10.
    separation_m: 0.06
    # directory for the result YAML files, one new file per identification (~ expanded; created if
    # missing).
    output_dir: "~/.ros/dual_psd_calib/results"
    # robust loss of each joint set's whitened residual (huber/cauchy: one bad aim cannot spoil the fit)
    # (one of: linear, huber, cauchy).
    loss: "linear"
    # where the robust loss leaves the quadratic, in whitened units (1 = one noise sigma). Range 0.1 ..
    # 100.
    loss_scale: 3.0
    # offsets: the joint zero offsets; full: the identifiable base parameters of the geometric model and
    # the laser mount (one of: offsets, full).
    model_scope: "offsets"
    # identify refuses with fewer joint sets than this. Range 3 .. 1e+06.
    min_joint_sets: 3
    # frame id of calibration/markers (the robot's base frame, robot_description's root). Read-only (set
    # at start-up).
    base_frame: "base_link"
