"""The renderer agrees with CameraInfo + tf_static: a bright marker at a known world point is
drawn at the pixel the published camera model projects it to; depth matches the surface."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ctl_data.bags.decode import camera_info, tf_transforms
from ctl_data.bags.writer import McapBagWriter
from ctl_data.sim import CAMERA_FRAME, CameraSpec, Renderer, World
from ctl_data.sim.camera import pose_matrix
from ctl_data.sim.messages import MessageFactory
from ctl_data.sim.terrain import cls
from ctl_data.sim.world import Lighting

REPO = Path(__file__).resolve().parents[2]

RES = 0.05


def _world(marker_xy, slope=(0.0, 0.0), marker_h=0.0, radius=0.08):
    n = 400  # 20 m x 20 m
    ax = np.arange(n) * RES - 10.0
    x, y = np.meshgrid(ax, ax)
    ground = (slope[0] * x + slope[1] * y).astype(np.float32)
    albedo = np.full((n, n, 3), 0.35, np.float32)
    r = np.hypot(x - marker_xy[0], y - marker_xy[1])
    albedo[r < radius] = (1.0, 0.0, 0.0)
    surface = ground + np.where(r < radius, np.float32(marker_h), np.float32(0.0))
    return World(env="test", resolution=RES, origin=(-10.0, -10.0), ground=ground,
                 surface=surface.astype(np.float32),
                 classes=np.full((n, n), cls("asphalt"), np.uint8), albedo=albedo,
                 allowed=np.ones((n, n), bool), lighting=Lighting(ambient_rgb=(0.6, 0.6, 0.6)),
                 start=(0.0, 0.0, 0.0))


def _published_camera(spec, tmp_path):
    """K and base_T_camera as a consumer reads them from the messages."""
    with McapBagWriter(tmp_path / "cam.mcap") as bag:
        mf = MessageFactory(bag.types)
        info = mf.camera_info(0, CAMERA_FRAME, spec)
        tf = mf.tf_static(0, "base_link", CAMERA_FRAME, spec.base_T_camera)
        bag.add_topic("/i", "sensor_msgs/msg/CameraInfo")
        bag.add_topic("/t", "tf2_msgs/msg/TFMessage")
        info = bag.typestore.deserialize_cdr(
            bag.typestore.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"),
            "sensor_msgs/msg/CameraInfo")
        tf = bag.typestore.deserialize_cdr(
            bag.typestore.serialize_cdr(tf, "tf2_msgs/msg/TFMessage"), "tf2_msgs/msg/TFMessage")
    (_, child, base_T_cam), = tf_transforms(tf)
    assert child == CAMERA_FRAME
    return camera_info(info), base_T_cam


@pytest.mark.parametrize(
    ("marker", "pose", "slope", "radius"),
    [
        ((2.5, 0.4), (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (0.0, 0.0), 0.08),
        ((3.0, -1.0), (0.5, 0.3, 0.0, 0.05, -0.04, -0.2), (0.05, 0.02), 0.08),
        ((1.0, 2.0), (-0.5, 0.0, 0.1, -0.03, 0.06, 1.2), (-0.03, 0.08), 0.08),
        ((6.0, 1.5), (0.0, 0.0, 0.0, 0.0, -0.12, 0.1), (0.12, 0.0), 0.3),
    ],
)
@pytest.mark.parametrize("scale", [1, 2])
def test_marker_projects_to_where_it_is_drawn(tmp_path, marker, pose, slope, radius, scale):
    spec = CameraSpec(width=320, height=180, render_scale=scale)
    world = _world(marker, slope, radius=radius)
    x, y, yaw, roll, pitch = pose[0], pose[1], pose[5], pose[3], pose[4]
    z = pose[2] + slope[0] * x + slope[1] * y
    w_T_base = pose_matrix(x, y, z, roll, pitch, yaw)
    frame = Renderer(world, spec).render(w_T_base @ spec.base_T_camera, noise=False)
    cam, base_T_cam = _published_camera(spec, tmp_path)
    p_world = np.array([*marker, slope[0] * marker[0] + slope[1] * marker[1], 1.0])
    p_cam = np.linalg.inv(w_T_base @ base_T_cam) @ p_world
    u, v, ok = cam.project(p_cam[None, :3])
    assert ok[0]
    img = frame.rgb.astype(float)
    red = (img[..., 0] - img[..., 1]) > 60
    assert red.sum() >= 2
    vv, uu = np.nonzero(red)
    wgt = img[vv, uu, 0] - img[vv, uu, 1]
    cu, cv = np.average(uu, weights=wgt), np.average(vv, weights=wgt)
    assert abs(cu - u[0]) < 1.0, (cu, u[0])
    assert abs(cv - v[0]) < 1.0, (cv, v[0])


def test_depth_is_the_optical_z_of_the_surface():
    spec = CameraSpec(width=320, height=180)
    world = _world((100.0, 100.0), slope=(0.04, -0.02))
    w_T_cam = pose_matrix(0.0, 0.0, 0.0, 0.02, -0.03, 0.4) @ spec.base_T_camera
    frame = Renderer(world, spec).render(w_T_cam, noise=False)
    pw = (w_T_cam[:3, :3] @ frame.points.T).T + w_T_cam[:3, 3]
    h = world.sample(world.surface, pw[:, 0], pw[:, 1])
    assert len(pw) > 1000
    assert np.percentile(np.abs(pw[:, 2] - h), 99) < 0.005


def test_depth_noise_follows_the_stereo_model():
    spec = CameraSpec(width=320, height=180)
    world = _world((100.0, 100.0))
    w_T_cam = pose_matrix(0.0, 0.0, 0.0, 0.0, 0.0, 0.0) @ spec.base_T_camera
    r = Renderer(world, spec)
    clean = r.render(w_T_cam, noise=False).points[:, 2]
    noisy = r.render(w_T_cam, np.random.default_rng(1)).points[:, 2]
    sigma = spec.depth_noise_0 + spec.depth_noise_c * clean**2
    zs = (noisy - clean) / sigma
    assert abs(zs.mean()) < 0.05
    assert 0.9 < zs.std() < 1.1


def test_docs_carry_the_traction_law_table():

    from ctl_data.sim.terrain import law_table_markdown

    doc = (REPO / "docs" / "simulator.md").read_text()
    assert law_table_markdown() in doc


def test_cloud_alone_is_the_cloud_of_the_rendered_frame():
    """Renderer.cloud marches and shades only the cloud's rays: the same points and colours as
    render(), bit for bit, with the same noise drawn (thinned and not thinned)."""
    spec = CameraSpec(width=320, height=180, cloud_max_points=6000)
    world = _world((2.0, 0.5), slope=(0.05, -0.03), marker_h=0.3, radius=0.4)
    r = Renderer(world, spec)
    counts = []
    for k, (yaw, pitch) in enumerate([(0.3, 0.0), (-1.1, 0.04), (2.5, -0.35), (0.0, -0.5)]):
        w_T_cam = pose_matrix(0.5, -0.2, 0.02, 0.03, pitch, yaw) @ spec.base_T_camera
        frame = r.render(w_T_cam, np.random.default_rng(k))
        pts, cols = r.cloud(w_T_cam, np.random.default_rng(k))
        assert pts.dtype == frame.points.dtype
        assert cols.dtype == frame.colors.dtype
        np.testing.assert_array_equal(pts.view(np.uint32), frame.points.view(np.uint32))
        np.testing.assert_array_equal(cols, frame.colors)
        counts.append(len(pts))
    assert max(counts) == spec.cloud_max_points
    assert min(counts) < spec.cloud_max_points
