# psd_driver: every parameter with its default.
#   ros2 run dual_psd_calib psd_driver --ros-args --params-file config/psd_driver.params.yaml
/**/psd_driver:
  ros__parameters:
    mode: sim                 # spot source: sim (virtual dual-PSD of the sim cell) | serial (the device)
    rate_hz: 500.0            # sim: spot publish rate [Hz], 1..5000 (run-time changeable)
    stale_timeout_s: 0.5      # sim: a joint state older than this gives NaN spots [s] (run-time changeable)
    # --- sim ---
    cell_file: ""             # sim cell YAML; "" = the packaged config/sim_cell.yaml
    saturation_m: 0.0         # sim: readings clip at +-this [m]; 0 = no saturation
    placement: ""             # device placement label of the cell; "" = the first (run-time changeable)
    noise_m: -1.0             # PSD noise, 1-sigma per axis [m]; < 0 = the cell's psd_noise_m (run-time changeable)
    joint_states_topic: sim/true_joint_states   # the arm's true, noise-free joint positions (from sim_robot)
    joint_names: [joint_1, joint_2, joint_3, joint_4, joint_5, joint_6]   # model order
    seed: -1                  # seed of the PSD noise; -1 = from the cell's seed
    # --- serial (the contract's $PSD2 / $PSQ frames) ---
    port: /dev/ttyUSB0        # serial device path (a /dev/serial/by-id/... link survives replugging)
    baudrate: 115200
    frame_format: psd2        # psd2 | quadrant
    min_intensity: 1.0        # a spot whose sum signal (quadrant: sum of currents) is below this is NaN (run-time changeable)
    reconnect_period_s: 0.5   # retry opening a lost or missing port this often [s], 0.05..1
    silence_timeout_s: 0.5    # port open but no valid frame for this long: ERROR in /diagnostics [s] (run-time changeable)
    # quadrant model per PSD (frame_format quadrant): 1/e^2 spot radius, gap, gains of A B C D, half side
    psd1_spot_radius_m: 1.0e-3
    psd1_gap_m: 0.0
    psd1_gains: [1.0, 1.0, 1.0, 1.0]
    psd1_half_width_m: 5.0e-3
    psd2_spot_radius_m: 1.0e-3
    psd2_gap_m: 0.0
    psd2_gains: [1.0, 1.0, 1.0, 1.0]
    psd2_half_width_m: 5.0e-3
