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
