# Pipeline for bags written by `ctl-data simulate` (a Jackal-like skid-steer robot with a
# stereo RGB-D camera and lidar-inertial-quality odometry). Every key is documented in
# ctl_data/config.py; anything not set here takes its default there.
name: sim

robot:
  # Wheel contact points (x forward, y left) in base_link, m: FL, FR, RL, RR.
  wheel_offsets: [[0.15, 0.20], [0.15, -0.20], [-0.15, 0.20], [-0.15, -0.20]]
  v_limits: [0.0, 1.0]     # m/s
  w_limits: [-0.5, 0.5]    # rad/s
  height: 0.5              # m

frames:
  odom: odom
  base: base_link

topics:
  odom: /odom
  cmd: /cmd_vel
  image: /camera/color/image_raw/compressed
  camera_info: /camera/color/camera_info
  cloud: /camera/depth/color/points
  tf_static: /tf_static

odometry:
  twist_frame: body

visual:
  # No DINOv2 weights can be downloaded here: the simulated chain uses a seeded random-init
  # ViT-S/14 (same architecture and FLOPs); every output says so in its metadata.
  backbone: random-vit
  weights: null
  encoder: null
