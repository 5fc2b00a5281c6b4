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

traction:
  # Tuned on `ctl-data simulate` bags of the five environments (bench/bench_traction.py; numbers
  # in bench/results/traction.json). Released defaults (Q_xi = 0.3, R = 0.05) follow the
  # odometry noise too closely for a useful smoother and ignore the actuator lag.
  rate_hz: 10.0
  # R ~ the simulator's odometry noise (pos 5 mm, yaw 2 mrad, vx 1 cm/s, wz 5 mrad/s) inflated
  # to 1e-4 (interpolation, 0.1 s discretisation of Eq. 1).
  r: [1.0e-4, 1.0e-4, 1.0e-4, 1.0e-4, 1.0e-4]
  # Q: small on the pose; vx/wz 1e-2 absorbs what Eq. 1 + lag does not model; traction 0.03 per
  # step: the simulated traction moves quickly (terrain patches, wheel noise with 0.4 s memory).
  q: [1.0e-4, 1.0e-4, 1.0e-4, 1.0e-2, 1.0e-2, 0.03, 0.03]
  p0: [0.01, 0.01, 0.01, 0.01, 0.01, 1.0, 1.0]
  r_xi: 10.0
  deadband: 0.05
  # The simulated robot's actuator: first-order lags of 0.25 s (speed) and 0.15 s (yaw rate)
  # (ctl_data/sim/robot.py). Without them the labels read acceleration as slip (RMSE ~0.1).
  actuator_tau_v: 0.25
  actuator_tau_w: 0.15

contacts:
  # The paper's phi (geo_trav and the latents) plus each wheel's height relative to the four
  # wheels' mean (elevation_rel: the slope along the heading and the roll). The simulator's
  # traction falls with the signed slope along the heading, which geo_trav cannot carry: with it,
  # held-out test NLL on world 0's park drives 1.51 -> 1.20 (docs/train.md, issue 26).
  layers: [geo_trav, elevation_rel, feat_0, feat_1, feat_2]
