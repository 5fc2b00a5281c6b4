"""Elevation map: filters, fusion, outliers, rolling window, geo_trav, accuracy on a box scene."""

from __future__ import annotations

import numpy as np
import pytest

from ctl_data.config import ElevationConfig, GeoTravConfig, PipelineConfig
from ctl_data.errors import ConfigError
from ctl_data.maps.elevation import (
    ElevationMap,
    geo_traversability,
    point_variance,
    snap_center,
    terrain_terms,
    voxel_downsample,
)
from ctl_data.pipeline_file import pipeline_from_dict

# Optical frame (z forward, x right, y down) -> base (x forward, y left, z up).
OPTICAL_IN_BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def pose(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    m = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = (x, y, z)
    return m


def camera_mount(height: float = 0.5, pitch: float = 0.35) -> np.ndarray:
    """base_T_sensor of a forward camera (optical frame) pitched down by ``pitch`` rad."""
    c, s = np.cos(pitch), np.sin(pitch)
    pitch_down = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    m = np.eye(4)
    m[:3, :3] = pitch_down @ OPTICAL_IN_BASE
    m[:3, 3] = (0.1, 0.0, height)
    return m


class BoxScene:
    """Flat ground z = 0 with a raised box (0.3 m) in the odometry frame."""

    def __init__(self, x0: float, x1: float, y0: float, y1: float, top: float = 0.3) -> None:
        self.x0, self.x1, self.y0, self.y1, self.top = x0, x1, y0, y1, top

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        inside = (x >= self.x0) & (x < self.x1) & (y >= self.y0) & (y < self.y1)
        return np.where(inside, self.top, 0.0)

    def cloud(self, rng: np.random.Generator, odom_T_base: np.ndarray,
              base_T_sensor: np.ndarray, n: int = 20000, a: float = 1e-4,
              b: float = 4e-4) -> np.ndarray:
        """Sensor-frame points of the ground and box ahead of the robot, with range noise."""
        fx = rng.uniform(0.6, 6.0, n)
        fy = rng.uniform(-0.7, 0.7, n) * fx
        base_pts = np.stack([fx, fy, np.zeros(n), np.ones(n)], 1)
        p = (odom_T_base @ base_pts.T).T[:, :3]
        p[:, 2] = self.height(p[:, 0], p[:, 1])
        # box walls (vertical faces), as a depth camera sees them
        m = n // 10
        t = rng.uniform(0, 1, m)
        zw = rng.uniform(0, self.top, m)
        face = rng.integers(0, 4, m)
        wx = np.select([face == 0, face == 1], [self.x0, self.x1],
                       self.x0 + t * (self.x1 - self.x0))
        wy = np.select([face == 2, face == 3], [self.y0, self.y1],
                       self.y0 + t * (self.y1 - self.y0))
        odom_T_sensor = odom_T_base @ base_T_sensor
        origin = odom_T_sensor[:3, 3]
        facing = np.array([origin[0] < self.x0, origin[0] > self.x1,
                           origin[1] < self.y0, origin[1] > self.y1])[face]
        p = np.concatenate([p, np.stack([wx, wy, zw], 1)[facing]])
        d = p - origin
        r = np.linalg.norm(d, axis=1)
        sigma = np.sqrt(a + b * r**2)
        p = origin + d * (1.0 + rng.normal(0.0, 1.0, len(r)) * sigma / r)[:, None]
        inv = np.linalg.inv(odom_T_sensor)
        return (p @ inv[:3, :3].T + inv[:3, 3]).astype(np.float32)


def cell_centres(m: ElevationMap) -> tuple[np.ndarray, np.ndarray]:
    xs = (np.arange(m.n) + m.ix0 + 0.5) * m.res
    ys = (np.arange(m.n) + m.iy0 + 0.5) * m.res
    return np.meshgrid(xs, ys)


def test_box_scene_flat_and_box_cells_within_3cm() -> None:
    rng = np.random.default_rng(1)
    robot = pose(10.3, -4.2, 0.4)
    ahead = robot[:2, :2] @ np.array([2.6, 0.0]) + robot[:2, 3]
    scene = BoxScene(ahead[0] - 0.5, ahead[0] + 0.5, ahead[1] - 0.5, ahead[1] + 0.5)
    mount = camera_mount()
    m = ElevationMap(ElevationConfig())
    for i in range(8):
        m.integrate(scene.cloud(rng, robot, mount), robot, mount, i * 100_000_000)
    X, Y = cell_centres(m)
    truth = scene.height(X, Y)
    valid = m.valid()
    margin = 0.3  # keep away from the box edges (cells straddling the wall)
    box = ((scene.x0 + margin < X) & (scene.x1 - margin > X)
           & (scene.y0 + margin < Y) & (scene.y1 - margin > Y))
    near_box = ((scene.x0 - margin < X) & (scene.x1 + margin > X)
                & (scene.y0 - margin < Y) & (scene.y1 + margin > Y))
    base_xy = np.linalg.inv(robot) @ np.stack([X.ravel(), Y.ravel(), 0 * X.ravel(),
                                               1 + 0 * X.ravel()])
    bx, by = base_xy[0].reshape(X.shape), base_xy[1].reshape(X.shape)
    fov = (bx > 1.2) & (bx < 5.0) & (np.abs(by) < 0.5 * bx)
    flat = fov & ~near_box
    assert valid[box].sum() >= 4
    assert valid[flat].sum() >= 100
    err = np.abs(m.h - truth)
    assert err[box & valid].max() < 0.03
    assert err[flat & valid].max() < 0.03
    assert m.stats["points_kept"] > 0


def test_range_and_height_band_filters_counted() -> None:
    cfg = ElevationConfig(min_range=1.0, max_range=5.0, height_band=(-1.0, 0.5), voxel_size=0)
    m = ElevationMap(cfg)
    pts = np.array([[0.5, 0, 0], [2, 0, 0], [6, 0, 0], [2, 0, 0.9], [3, 1, -0.2]], np.float32)
    m.integrate(pts, np.eye(4), np.eye(4), 0)
    assert m.stats["points_in"] == 5
    assert m.stats["points_range"] == 2
    assert m.stats["points_band"] == 1
    assert m.stats["points_kept"] == 2


def test_point_variance_models() -> None:
    r2 = np.array([0.0, 4.0])
    stereo = ElevationConfig(noise_a=1e-4, noise_b=1e-3)
    lidar = ElevationConfig(noise_model="lidar", noise_a=1e-4, noise_b=1e-3)
    np.testing.assert_allclose(point_variance(r2, stereo), [1e-4, 1e-4 + 4e-3])
    np.testing.assert_allclose(point_variance(r2, lidar), [1e-4, 1e-4 + 2e-3])


def test_voxel_downsampling_only_for_dense_clouds_and_deterministic() -> None:
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(1, 4, (5000, 2)), rng.normal(0, 0.005, 5000)].astype(np.float32)
    a = voxel_downsample(pts, 0.1)
    b = voxel_downsample(pts, 0.1)
    np.testing.assert_array_equal(a, b)
    assert len(a) < len(pts)
    sparse = ElevationMap(ElevationConfig(voxel_min_points=10000, voxel_size=0.1))
    sparse.integrate(pts, np.eye(4), np.eye(4), 0)
    assert sparse.stats["points_voxel_removed"] == 0
    dense = ElevationMap(ElevationConfig(voxel_min_points=1000, voxel_size=0.1))
    dense.integrate(pts, np.eye(4), np.eye(4), 0)
    assert dense.stats["points_voxel_removed"] == len(pts) - len(a)
    again = ElevationMap(ElevationConfig(voxel_min_points=1000, voxel_size=0.1))
    again.integrate(pts, np.eye(4), np.eye(4), 0)
    np.testing.assert_array_equal(np.nan_to_num(dense.h), np.nan_to_num(again.h))


def _one_cell_map(**kw: float) -> ElevationMap:
    return ElevationMap(ElevationConfig(resolution=1.0, size=3.0, **kw))


def test_cloud_aggregate_equals_sequential_kalman_without_outliers() -> None:
    m = _one_cell_map(outlier_sigma=100.0)
    rng = np.random.default_rng(3)
    h, s = 0.2, 0.01
    m.fuse(np.array([4]), np.array([h]), np.array([s]), 0)
    z = rng.normal(0.2, 0.05, 30)
    s2p = rng.uniform(1e-3, 5e-3, 30)
    m.fuse(np.full(30, 4), z, s2p, 1)
    for zi, si in zip(z, s2p, strict=True):  # MEM: one Kalman step per point
        h, s = (si * h + s * zi) / (s + si), s * si / (s + si)
    assert m.h.reshape(-1)[4] == pytest.approx(h, abs=1e-12)
    assert m.s2.reshape(-1)[4] == pytest.approx(s, rel=1e-9)
    assert m.count.reshape(-1)[4] == 31


def test_outliers_rejected_and_counted() -> None:
    m = _one_cell_map()
    m.fuse(np.full(50, 4), np.zeros(50), np.full(50, 1e-4), 0)
    h0, s0 = m.h.reshape(-1)[4], m.s2.reshape(-1)[4]
    z = np.r_[np.zeros(20), np.full(3, 1.0)]  # three points 1 m above: outliers
    m.fuse(np.full(23, 4), z, np.full(23, 1e-4), 1)
    assert m.stats["points_outliers"] == 3
    assert abs(m.h.reshape(-1)[4] - h0) < 1e-9
    assert m.s2.reshape(-1)[4] < s0  # inliers still fused, no inflation (minority)
    assert m.stats["cells_inflated"] == 0


def test_new_cell_is_seeded_by_its_median_not_by_a_stray_point() -> None:
    m = _one_cell_map()
    z = np.r_[np.full(10, 0.1), [2.0]]
    m.fuse(np.full(11, 4), z, np.full(11, 1e-4), 0)
    assert m.h.reshape(-1)[4] == pytest.approx(0.1)
    assert m.stats["points_outliers"] == 1


def test_real_height_change_is_followed_through_variance_inflation() -> None:
    m = _one_cell_map()
    for t in range(5):
        m.fuse(np.full(50, 4), np.zeros(50), np.full(50, 1e-3), t)
    for t in range(5, 12):  # something 0.4 m high now stands there
        m.fuse(np.full(50, 4), np.full(50, 0.4), np.full(50, 1e-3), t)
    assert m.stats["cells_inflated"] >= 1
    assert m.h.reshape(-1)[4] == pytest.approx(0.4, abs=0.02)
    assert m.valid().reshape(-1)[4]


def test_drift_variance_grows_with_time() -> None:
    m = ElevationMap(ElevationConfig(resolution=1.0, size=3.0, drift_variance=1e-3))
    pts = np.array([[0.5, 0.5, 0.0]], np.float32)
    m.integrate(pts, pose(0, 0, 0, z=0), np.eye(4), 0)
    s_before = np.nanmax(m.s2)
    m.integrate(np.array([[5.0, 5.0, 0.0]], np.float32), np.eye(4), np.eye(4), 2_000_000_000)
    assert np.nanmax(m.s2) == pytest.approx(s_before + 2e-3)


def test_rolling_window_keeps_global_cells_and_clears_those_leaving() -> None:
    cfg = ElevationConfig(resolution=1.0, size=5.0, min_range=0.0)
    m = ElevationMap(cfg)
    m.integrate(np.array([[1.5, 0.5, 0.7]], np.float32), np.eye(4), np.eye(4), 0)  # cell (1, 0)
    r, c = np.argwhere(m.count > 0)[0]
    assert (c + m.ix0, r + m.iy0) == (1, 0)
    m.recenter(2.2, 0.0)  # robot moved two cells in +x
    r, c = np.argwhere(m.count > 0)[0]
    assert (c + m.ix0, r + m.iy0) == (1, 0)
    assert m.h[r, c] == pytest.approx(0.7)
    m.recenter(6.5, 0.0)  # cell x=1 now outside the 5-cell window [4, 8]
    assert not (m.count > 0).any()
    assert np.isnan(m.h).all()


def test_geo_trav_flat_slope_step() -> None:
    cfg = GeoTravConfig()
    res = 0.25
    _yy, xx = np.mgrid[0:7, 0:7] * res
    valid = np.ones((7, 7), bool)
    flat = geo_traversability(np.zeros((7, 7)), valid, res, cfg)
    assert np.allclose(flat, 1.0)
    slope, _step, rough = terrain_terms(np.tan(0.3) * xx, valid, res, 3)
    assert np.allclose(slope[1:-1, 1:-1], 0.3)
    assert np.allclose(rough, 0, atol=1e-12)
    gt = geo_traversability(np.tan(0.3) * xx, valid, res, cfg)
    expected = 1 - (0.4 * 0.3 / 0.6 + 0.3 * (2 * res * np.tan(0.3)) / 0.25)
    assert gt[3, 3] == pytest.approx(expected, rel=1e-6)
    steps = np.where(xx >= 3 * res, 0.3, 0.0)
    gs = geo_traversability(steps, valid, res, cfg)
    assert gs[3, 3] == 0.0
    assert gs[3, 2] == 0.0
    assert gs[3, 0] == pytest.approx(1.0)
    holes = valid.copy()
    holes[3, 3] = False
    assert np.isnan(geo_traversability(np.zeros((7, 7)), holes, res, cfg)[3, 3])
    assert ((flat >= 0) & (flat <= 1)).all()


def test_snap_center_even_and_odd() -> None:
    assert snap_center(1.13, 0.25, 12) == pytest.approx(1.25)
    assert snap_center(1.13, 0.25, 11) == pytest.approx(1.125)
    assert snap_center(-0.1, 0.25, 12) == pytest.approx(0.0)


def test_submap_layers_and_outside_window() -> None:
    m = ElevationMap(ElevationConfig(resolution=0.5, size=4.0, min_range=0.0))
    m.integrate(np.array([[0.25, 0.25, 0.1]], np.float32), np.eye(4), np.eye(4), 0)
    sub = m.submap(0.0, 0.0, 4, 4)
    assert sub["elevation"][2, 2] == pytest.approx(0.1)
    assert sub["is_valid"][2, 2] == 1.0
    assert sub["is_valid"].sum() == 1
    assert np.isnan(sub["elevation"][0, 0])
    assert np.isnan(sub["variance"][0, 0])
    far = m.submap(100.0, 100.0, 4, 4)
    assert np.isnan(far["elevation"]).all()
    assert (far["is_valid"] == 0).all()


def test_geo_trav_window_must_be_odd() -> None:
    with pytest.raises(ConfigError, match=r"elevation\.geo_trav\.window"):
        pipeline_from_dict({"elevation": {"geo_trav": {"window": 4}}})
    with pytest.raises(ConfigError, match="weights"):
        pipeline_from_dict({"elevation": {"geo_trav": {"weights": [0, 0, 0]}}})
    assert PipelineConfig().elevation.outlier_variance > 0
