"""elevation.footprint_radius: the ground under the robot, for a sensor that never sees it."""

from __future__ import annotations

import numpy as np

from ctl_data.config import ElevationConfig
from ctl_data.maps.elevation import ElevationMap
from tests.maps.test_elevation import pose


def test_the_disc_under_the_robot_is_floor_and_an_obstacle_rejects_it() -> None:
    cfg = ElevationConfig(resolution=0.05, size=4.0, footprint_radius=0.15, noise_a=1e-4)
    m = ElevationMap(cfg)
    # a wall point (sensor = base here) at 1 m, then the robot's disc, at z = 0.02 of the pose
    robot = pose(0.0, 0.0, 0.0, z=0.02)
    m.integrate(np.array([[1.0, 0.0, 0.09]], np.float32), robot, np.eye(4), 1)
    m.integrate_ground(robot, 1)
    valid = m.valid()
    cx = (np.arange(m.n) + m.ix0 + 0.5) * m.res
    cy = (np.arange(m.n) + m.iy0 + 0.5) * m.res
    xx, yy = np.meshgrid(cx, cy)
    near = np.hypot(xx, yy) <= 0.15 - m.res  # cells wholly inside the disc
    assert valid[near].all()
    np.testing.assert_allclose(m.h[near], 0.02, atol=1e-9)
    assert valid[np.hypot(xx, yy) > 0.15 + m.res].sum() == 1  # the wall's cell only
    st = m.stats
    assert st["points_kept"] == 1  # the wall's point; the disc is counted apart
    assert st["ground_points"] >= near.sum()
    # the robot drives into the wall's cell: its floor points are outliers there
    at_wall = pose(1.0, 0.0, 0.0)
    wall = (-m.iy0, 20 - m.ix0)  # global cell (20, 0): x = 1.0 m
    h_wall = float(m.h[wall])
    assert h_wall > 0.1
    m.integrate_ground(at_wall, 2)
    assert m.stats["ground_rejected"] >= 1
    assert float(m.h[wall]) == h_wall


def test_off_by_default() -> None:
    assert ElevationConfig().footprint_radius == 0.0
