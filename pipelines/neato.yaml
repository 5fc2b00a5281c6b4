# Pipeline for a Neato vacuum robot recorded with ROS 2 (the five real drives in
# ../shared/realdata/neato/, comprobo24 warm-up project): differential drive, a planar laser at
# 0.09 m whose scan the driver publishes already placed in the world frame (/projected_stable_scan
# in `odom`), no camera. Every key is documented in ctl_data/config.py.
name: neato

robot:
  # FL, FR: the drive wheels (tf_static: wheel_left/right_link at y = +-0.124 m under
  # base_footprint); RL, RR: the rear casters (x = -0.11 m, y = +-0.09 m).
  wheel_offsets: [[0.0, 0.124], [0.0, -0.124], [-0.11, 0.09], [-0.11, -0.09]]
  v_limits: [0.0, 0.3]
  w_limits: [-1.0, 1.0]
  height: 0.1

frames:
  # used only where the odometry messages leave their frame ids empty (these bags fill them:
  # odom -> base_footprint); the laser and the rest come from /tf and /tf_static
  odom: odom
  base: base_footprint

topics:
  odom: /odom
  cmd: /cmd_vel
  image: null
  camera_info: null
  cloud: /projected_stable_scan
  tf_static: /tf_static

traction:
  rate_hz: 5.0        # the odometry comes at ~5 Hz
  deadband: 0.03      # commands go up to 0.3 m/s
  # The drive, measured on the five drives by init-pipeline (ctl_data/traction/quality.py;
  # experiments/real_labels.py): the wheels follow the command 0.44-0.48 s late (v) and
  # 0.38-0.46 s late (w), then with time constants of 0.05 s and 0.1 s (fit error 4-5x lower
  # than with no lag on drive_square and finite-state-controller).
  actuator_delay_v: 0.46
  actuator_tau_v: 0.05
  actuator_delay_w: 0.42
  actuator_tau_w: 0.1
  # The driver caps the wheel speeds at 0.3 m/s (drive_square reaches 0.298 m/s at 0.3) and
  # scales both wheels together: with half-track 0.124 m (tf_static) the reachable set is
  # |v| / 0.3 + |w| / 2.42 <= 1. obstacle-avoider (v 0.5 with w 2.5) reaches 0.19 m/s and
  # 0.87 rad/s, this model 0.185 and 0.93; person_follower (0.5, 3.14): 0.175 and 0.97 against
  # 0.168 and 1.06. init-pipeline fits 0.26-0.30 m/s and 1.75-2.88 rad/s per bag.
  reachable_v: 0.3
  reachable_w: 2.42
  reachable_shape: wheels
  saturation: limit
  # The driver executes its last command until the next one (test-bag: the robot keeps backing
  # up through 0.7 s without a command); the teleop node only publishes while a key is held.
  stale_cmd_hold: true

elevation:
  resolution: 0.05
  size: 10.0
  min_range: 0.1
  max_range: 5.0
  height_band: [-0.5, 0.5]
  noise_model: lidar
  noise_a: 1.0e-4
  noise_b: 1.0e-4
  # the laser never sees the floor: the disc the robot stands on is the floor's evidence
  footprint_radius: 0.15

snapshots:
  size: 1.5

contacts:
  layers: [geo_trav]
