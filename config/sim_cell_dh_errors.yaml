# A simulated cell whose robot is not its nominal DH table: link lengths off by ~0.1 mm, twists by
# ~0.01 deg, a Hayati angle of 0.01 deg between the parallel axes 2 and 3 (truth.dh_errors, added to the
# nominal model; hidden from the estimator, which starts from config/irb120.yaml). With the paper's
# offsets-only model the fit is biased and fails its adequacy test (exit 3); with --model-scope full it
# is not. The design is the full scope's: 5 placements x 5 s x 5 roll (delta_2 1-sigma 0.004 deg).
robot_model: irb120.yaml
truth:
  # True joint zero offsets delta_1..delta_6 [rad]: (0, 1.2, 0.8, -1.4, -0.6, -1.0) deg, the paper's Table 3.
  offsets_rad: [0.0, 0.020943951023931952, 0.013962634015954637, -0.024434609527920613, -0.010471975511965976, -0.017453292519943295]
  dh_errors:
    a_m:       [0.0001, 0.0, -0.0001, 0.00008, -0.00006, 0.0]
    alpha_rad: [0.000175, -0.000175, 0.00012, 0.000175, -0.00015, 0.0]
    d_m:       [0.0, 0.00005, 0.0, 0.0001, 0.00008, -0.0001]
    beta_rad:  [0.0, 0.000175, 0.0, 0.0, 0.0, 0.0]
  laser:
    origin_m: [0.0, 0.0, 0.0]
    direction: [1.0, 0.0, 0.0]
device:
  separation_m: 0.06        # PSD1 centre to PSD2 centre
  incidence_rad: 0.5235987755982988   # 30 deg angle of incidence on PSD1
  half_width_m: 0.005       # 10 mm square active areas
placements:
  # Three stands of the device on the table; each one gives one unknown line.
  # Chosen so the whole 3x3 design can be walked continuously (one IK branch)
  # within the joint limits.
  - label: left
    psd1_position_m: [0.231, 0.242, 0.226]
    incident_direction: [0.19, 0.54, -1.0]
    roll_rad: -2.26
    standoff_m: 0.30        # laser to PSD1 at the pose the operator jogs to
  - label: right
    psd1_position_m: [0.274, -0.149, 0.218]
    incident_direction: [0.13, -0.18, -1.0]
    roll_rad: -2.04
    standoff_m: 0.30
  - label: front
    psd1_position_m: [0.364, 0.143, 0.28]
    incident_direction: [0.33, 0.25, -1.0]
    roll_rad: -2.98
    standoff_m: 0.30
  # Two more stands: the full scope needs more data than the offsets for the same delta_2 precision.
  - label: far
    psd1_position_m: [0.42, -0.05, 0.24]
    incident_direction: [0.3, -0.2, -1.0]
    roll_rad: -2.3
    standoff_m: 0.30
  - label: side
    psd1_position_m: [0.20, -0.25, 0.25]
    incident_direction: [0.1, -0.4, -1.0]
    roll_rad: -2.0
    standoff_m: 0.30
design:
  s_m: [-0.12, -0.06, 0.0, 0.06, 0.12]        # slide along the beam [m], + towards the device
  phi_rad: [-1.5707963267948966, -0.7853981633974483, 0.0, 0.7853981633974483, 1.5707963267948966]
noise:
  encoder_noise_rad: 1.7453292519943295e-05   # 0.001 deg
  encoder_resolution_rad: 0.0
  psd_noise_m: 2.0e-06
seed: 7
