# ABB IRB120, paper Table 1 (standard Denavit-Hartenberg), SI units.
# theta_i = q_i + theta_home_i + delta_i  (q_i: the controller's reading).
name: ABB IRB120
joint_names: [joint_1, joint_2, joint_3, joint_4, joint_5, joint_6]
dh:
  a_m:            [0.0, 0.270, -0.070, 0.0, 0.0, 0.0]
  alpha_rad:      [-1.5707963267948966, 0.0, 1.5707963267948966, -1.5707963267948966, 1.5707963267948966, 0.0]
  d_m:            [0.290, 0.0, 0.0, 0.302, 0.0, 0.075]
  theta_home_rad: [0.0, -1.5707963267948966, 3.141592653589793, 0.0, 0.0, 0.0]
# Joint reading limits: +-165, +-110, -90..70, +-160, +-120, +-400 deg.
lower_rad: [-2.8797932657906435, -1.9198621771937625, -1.5707963267948966, -2.792526803190927, -2.0943951023931953, -6.981317007977318]
upper_rad: [2.8797932657906435, 1.9198621771937625, 1.2217304763960306, 2.792526803190927, 2.0943951023931953, 6.981317007977318]
# Rated axis speeds 250, 250, 250, 320, 320, 420 deg/s.
max_velocity_rad_s: [4.363323129985824, 4.363323129985824, 4.363323129985824, 5.585053606381854, 5.585053606381854, 7.330382858376184]
# 1-sigma reading noise of one joint (0.001 deg); used to weight the fit.
encoder_noise_rad: 1.7453292519943295e-05
# Nominal laser mount in the flange frame {E}: beam along +X from the flange centre.
laser:
  origin_m: [0.0, 0.0, 0.0]
  direction: [1.0, 0.0, 0.0]
# Joint acceleration limits [rad/s^2]. ABB's product specification gives none: an assumed,
# conservative figure; the aimer commands acceleration_scale times these.
max_acceleration_rad_s2: [30.0, 30.0, 30.0, 30.0, 30.0, 30.0]
