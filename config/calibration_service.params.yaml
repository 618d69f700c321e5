# Parameters of the calibration_service node, every one at its default.
# ros2 run dual_psd_calib calibration_service --ros-args --params-file calibration_service.params.yaml
/**/calibration_service:
  ros__parameters:
    # Robot model YAML; "" = the packaged IRB120 (config/irb120.yaml).
    model_file: ""
    # Also identify the laser mount (b2, oy, oz; b1 is absorbed by joint_6).
    estimate_mount: false
    # Residual: "symmetric" (line deviations, default) or "paper" (the paper's ratio residuals).
    method: "symmetric"
    # Encoder noise per joint [rad]; < 0 = the model's encoder_noise_rad (-1 .. 0.1).
    sigma_q_rad: -1.0
    # PSD spot noise [m] (1e-9 .. 1e-2).
    sigma_psd_m: 2.0e-6
    # PSD1 distance beyond the closest laser position [m] (0.001 .. 10).
    psd1_clearance_m: 0.18
    # PSD1 to PSD2 distance of the device [m] (0.001 .. 10).
    separation_m: 0.06
    # Directory for the result YAML files, a new calibration_<UTC time>_<n>.yaml per identification
    # (never overwritten). ~ is expanded; created if missing.
    output_dir: "~/.ros/dual_psd_calib/results"
    # identify refuses with fewer joint sets than this (>= 3).
    min_joint_sets: 3
    # Robust loss of each joint set's whitened residual: linear (least squares), huber or cauchy
    # (one bad aim cannot spoil the fit; the joint sets that do not fit are named either way).
    loss: "linear"
    # Where the robust loss leaves the quadratic, in whitened units (noise sigmas) (0.1 .. 100).
    loss_scale: 3.0
    # Frame id of calibration/markers: the robot's base frame (the URDF on robot_description's root).
    base_frame: "base_link"
