# Pipeline for the paper's robot: Clearpath Jackal, ZED-class stereo camera, Ouster lidar with
# DLIO lidar-inertial odometry (Lee et al., RA-L 2025, and its authors' released code).
# Adjust topics and frames to your recording; every key is documented in ctl_data/config.py.
name: jackal

robot:
  wheel_offsets: [[0.15, 0.20], [0.15, -0.20], [-0.15, 0.20], [-0.15, -0.20]]
  v_limits: [0.0, 1.0]
  w_limits: [-0.5, 0.5]
  height: 0.5

frames:
  odom: odom
  base: base_link

topics:
  odom: /dlio/odom_node/odom
  cmd: /cmd_vel
  image: /zed2i/zed_node/rgb/image_rect_color/compressed
  camera_info: /zed2i/zed_node/rgb/camera_info
  cloud: /zed2i/zed_node/point_cloud/cloud_registered
  tf_static: /tf_static

odometry:
  twist_frame: body

visual:
  backbone: dinov2_vits14_reg
  weights: null        # set to a local folder: --set visual.weights=/path/to/dinov2-with-registers-small
  encoder: null        # set to a folder written by `ctl-train encoder`

traction:
  # The released code's values (method.md section 1), tuned by its authors on this robot. Set the
  # actuator lag of your robot if you know it (time constant of the speed / yaw-rate response to
  # a step command, s): without it, acceleration phases are labelled as slip.
  rate_hz: 10.0
  q: [0.05, 0.05, 0.05, 0.05, 0.05, 0.3, 0.3]
  r: [0.05, 0.05, 0.05, 0.05, 0.05]
  p0: [0.01, 0.01, 0.01, 0.01, 0.01, 1.0, 1.0]
  r_xi: 10.0
  deadband: 0.05
  actuator_tau_v: 0.0
  actuator_tau_w: 0.0
