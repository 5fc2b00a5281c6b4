"""A short simulated bag: readable by rosbags and mcap, right types/rates, consistent physics,
geometry and truth, deterministic."""

from __future__ import annotations

import hashlib
from collections import defaultdict

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.typesys import Stores, get_typestore
from scipy.ndimage import map_coordinates

from ctl_data.bags import open_bag
from ctl_data.bags.decode import camera_info, pointcloud2, quaternion_to_matrix, tf_transforms
from ctl_data.sim import CAMERA_FRAME, EPOCH_NS, CameraSpec, RobotModel, SimOptions, record

DURATION = 4.0
SMALL = SimOptions(camera=CameraSpec(width=320, height=180), workers=1)

EXPECTED = {
    "/odom": ("nav_msgs/msg/Odometry", 50.0),
    "/cmd_vel": ("geometry_msgs/msg/Twist", 10.0),
    "/camera/color/image_raw/compressed": ("sensor_msgs/msg/CompressedImage", 10.0),
    "/camera/color/camera_info": ("sensor_msgs/msg/CameraInfo", 10.0),
    "/camera/depth/color/points": ("sensor_msgs/msg/PointCloud2", 10.0),
    "/tf_static": ("tf2_msgs/msg/TFMessage", None),
    "/sim/traction": ("geometry_msgs/msg/Vector3Stamped", 50.0),
    "/sim/pose": ("geometry_msgs/msg/PoseStamped", 50.0),
    "/sim/terrain": ("std_msgs/msg/String", 10.0),
}


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "forest.mcap"
    record("forest", out, DURATION, seed=3, options=SMALL)
    msgs = defaultdict(list)
    with open_bag(out) as b:
        topics = b.topics
        for topic, _, log_ns, msg in b.messages(list(topics)):
            msgs[topic].append((log_ns, msg))
    truth = dict(np.load(str(out) + ".truth.npz"))
    return out, topics, msgs, truth


def test_types_rates_and_stamps(bag):
    _, topics, msgs, _ = bag
    assert set(topics) == set(EXPECTED)
    for topic, (msgtype, rate) in EXPECTED.items():
        assert topics[topic].msgtype == msgtype
        stamps = np.array([ns for ns, _ in msgs[topic]])
        if rate is None:
            assert len(stamps) == 1
            assert stamps[0] == EPOCH_NS
            continue
        assert len(stamps) == int(DURATION * rate) + 1
        assert np.all(np.diff(stamps) > 0), topic
        assert np.allclose(np.diff(stamps), 1e9 / rate, atol=1e3), topic
        for ns, m in msgs[topic]:  # header stamp == log time
            if hasattr(m, "header"):
                assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == ns
    odom = msgs["/odom"][0][1]
    assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "base_link")
    for t in ("/camera/color/image_raw/compressed", "/camera/color/camera_info",
              "/camera/depth/color/points"):
        assert msgs[t][0][1].header.frame_id == CAMERA_FRAME


def test_mcap_reader_reads_every_topic(bag):
    """The mcap library alone: ros2 profile, ros2msg schemas with definitions, CDR payloads."""
    out = bag[0]
    ts = get_typestore(Stores.ROS2_HUMBLE)
    seen = defaultdict(int)
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        last = 0
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            assert schema.encoding == "ros2msg"
            assert len(schema.data) > 0
            assert channel.message_encoding == "cdr"
            assert message.log_time >= last
            last = message.log_time
            seen[channel.topic] += 1
            if channel.topic == "/sim/traction":
                decoded = ts.deserialize_cdr(message.data, schema.name)
                assert 0.0 < decoded.vector.x < 1.5
    assert set(seen) == set(EXPECTED)


def test_camera_info_and_tf_match_the_renderer(bag):
    _, _, msgs, truth = bag
    cam = camera_info(msgs["/camera/color/camera_info"][0][1])
    assert (cam.width, cam.height) == (320, 180)
    assert np.allclose(cam.k, truth["k"])
    (parent, child, m), = tf_transforms(msgs["/tf_static"][0][1])
    assert (parent, child) == ("base_link", CAMERA_FRAME)
    assert np.allclose(m, truth["base_T_camera"], atol=1e-9)
    assert np.allclose(m[:3, 3], (0.30, 0.0, 0.45))


def _surface_at(truth, x, y):
    c = (x - truth["origin"][0]) / truth["resolution"]
    r = (y - truth["origin"][1]) / truth["resolution"]
    return map_coordinates(truth["surface"], [r, c], order=1, mode="nearest")


def _pose(msg):
    m = np.eye(4)
    o = msg.pose.orientation
    m[:3, :3] = quaternion_to_matrix(np.array([o.x, o.y, o.z, o.w]))
    p = msg.pose.position
    m[:3, 3] = (p.x, p.y, p.z)
    return m


def test_cloud_lies_on_the_true_surface_within_the_noise_model(bag):
    _, _, msgs, truth = bag
    spec = SMALL.camera
    poses = dict(msgs["/sim/pose"])
    (_, _, base_T_cam), = tf_transforms(msgs["/tf_static"][0][1])
    gy, gx = np.gradient(truth["surface"].astype(np.float64), float(truth["resolution"]))
    frac = []
    for ns, msg in msgs["/camera/depth/color/points"][::10]:
        cloud = pointcloud2(msg)
        assert cloud.frame_id == CAMERA_FRAME
        assert len(cloud.xyz) > 2000
        assert cloud.rgb is not None
        assert cloud.rgb.max() > 0
        z = cloud.xyz[:, 2].astype(np.float64)
        assert z.min() > 0
        assert z.max() <= spec.cloud_max_range * 1.5
        w_T_c = _pose(poses[ns]) @ base_T_cam
        d = (w_T_c[:3, :3] @ (cloud.xyz / cloud.xyz[:, 2:3]).T).T  # ray per unit optical z
        pw = (w_T_c[:3, :3] @ cloud.xyz.T).T + w_T_c[:3, 3]
        resid = pw[:, 2] - _surface_at(truth, pw[:, 0], pw[:, 1])
        c = (pw[:, 0] - truth["origin"][0]) / truth["resolution"]
        r = (pw[:, 1] - truth["origin"][1]) / truth["resolution"]
        sx = map_coordinates(gx, [r, c], order=1, mode="nearest")
        sy = map_coordinates(gy, [r, c], order=1, mode="nearest")
        sigma = spec.depth_noise_0 + spec.depth_noise_c * z**2
        # depth error n along the ray moves the residual by n * (d_z - grad . d_xy)
        bound = 4 * sigma * (np.abs(d[:, 2]) + np.abs(sx * d[:, 0] + sy * d[:, 1])) + 0.02
        frac.append(np.mean(np.abs(resid) <= bound))
    assert np.mean(frac) > 0.97, frac


def test_physics_reproduces_the_true_pose(bag):
    """Eq. 1 with commands, the actuator lag and /sim/traction gives /sim/pose."""
    _, _, msgs, _ = bag
    rb = RobotModel()
    dt = 0.02
    cmd = np.array([(m.linear.x, m.angular.z) for _, m in msgs["/cmd_vel"]])
    xi = np.array([(m.vector.x, m.vector.y) for _, m in msgs["/sim/traction"]])
    poses = [_pose(m) for _, m in msgs["/sim/pose"]]
    xyz = np.array([p[:3, 3] for p in poses])
    yaw = np.unwrap([np.arctan2(p[1, 0], p[0, 0]) for p in poses])
    x, y, th = xyz[0, 0], xyz[0, 1], yaw[0]
    av = aw = 0.0
    a_v, a_w = 1 - np.exp(-dt / rb.tau_v), 1 - np.exp(-dt / rb.tau_w)
    err = []
    for k in range(len(xi) - 1):
        u = cmd[k // 5]
        av += a_v * (u[0] - av)
        aw += a_w * (u[1] - aw)
        x += dt * xi[k, 0] * av * np.cos(th)
        y += dt * xi[k, 0] * av * np.sin(th)
        th += dt * xi[k, 1] * aw
        err.append((np.hypot(x - xyz[k + 1, 0], y - xyz[k + 1, 1]), abs(th - yaw[k + 1])))
    err = np.array(err)
    assert err[:, 0].max() < 1e-4
    assert err[:, 1].max() < 1e-4
    assert np.hypot(*(xyz[-1, :2] - xyz[0, :2])) > 0.3  # it did move
    # The paper's Eq. 1 at 10 Hz (no lag model) stays within the lag's effect over 1 s windows.
    for s in range(0, len(xi) - 50, 50):
        x, y, th = xyz[s, 0], xyz[s, 1], yaw[s]
        for j in range(5):
            k = s + 5 * j
            u = cmd[k // 5]
            x += 0.1 * xi[k, 0] * u[0] * np.cos(th)
            y += 0.1 * xi[k, 0] * u[0] * np.sin(th)
            th += 0.1 * xi[k, 1] * u[1]
        e = np.hypot(x - xyz[s + 25, 0], y - xyz[s + 25, 1])
        assert e < rb.tau_v * rb.accel * 0.5 + rb.tau_v * 1.0 * 0.5 * 0.2 + 0.05


def test_odometry_measures_the_true_motion_with_small_noise(bag):
    _, _, msgs, _ = bag
    od = np.array([(m.pose.pose.position.x, m.pose.pose.position.y, m.twist.twist.linear.x,
                    m.twist.twist.angular.z) for _, m in msgs["/odom"]])
    tru = np.array([_pose(m)[:2, 3] for _, m in msgs["/sim/pose"]])
    assert np.abs(od[:, :2] - tru).max() < 0.05
    assert 0.001 < np.std(od[:, 0] - tru[:, 0]) < 0.02


def test_truth_sidecar(bag):
    _, _, msgs, truth = bag
    names = list(truth["class_names"])
    assert truth["classes"].shape == truth["surface"].shape == truth["ground"].shape
    assert float(truth["resolution"]) == pytest.approx(0.05)
    for _, m in msgs["/sim/terrain"]:
        assert m.data in names


def test_same_arguments_same_bytes(tmp_path):
    opts = SimOptions(camera=CameraSpec(width=160, height=90), workers=1)
    a = record("sand", tmp_path / "a.mcap", 4.0, seed=5, options=opts)
    b = record("sand", tmp_path / "b.mcap", 4.0, seed=5,
               options=SimOptions(camera=opts.camera, workers=2))
    c = record("sand", tmp_path / "c.mcap", 4.0, seed=6, options=opts)
    h = [hashlib.sha256(p.read_bytes()).hexdigest() for p in (a, b, c)]
    assert h[0] == h[1] != h[2]


def test_cloud_is_registered_to_the_image(bag):
    """Cloud points project (CameraInfo) onto pixels of the same-stamp image with their colour."""
    from ctl_data.bags.decode import image_rgb

    _, _, msgs, _ = bag
    cam = camera_info(msgs["/camera/color/camera_info"][0][1])
    images = dict(msgs["/camera/color/image_raw/compressed"])
    for ns, msg in msgs["/camera/depth/color/points"][::20]:
        cloud = pointcloud2(msg)
        img = image_rgb(images[ns], "sensor_msgs/msg/CompressedImage")
        u, v, ok = cam.project(cloud.xyz.astype(np.float64))
        assert ok.mean() > 0.99
        px = img[np.rint(v[ok]).astype(int), np.rint(u[ok]).astype(int)].astype(int)
        diff = np.abs(px - cloud.rgb[ok].astype(int)).mean(axis=1)
        assert np.median(diff) < 12, np.median(diff)
