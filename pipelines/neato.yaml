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
