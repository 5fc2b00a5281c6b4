"""Several drives of one simulated world (``record(..., route=K)``, ``simulate --routes N``)."""

from __future__ import annotations

import numpy as np
import pytest

from ctl_data.errors import BagError, ConfigError
from ctl_data.sim import CameraSpec, RobotModel, SimOptions, build_world, record, truth_path
from ctl_data.sim.recording import record_all, route_name
from ctl_data.sim.robot import drive_start, simulate_motion

SMALL = SimOptions(camera=CameraSpec(width=160, height=90), workers=1)


def test_other_drives_start_elsewhere_in_the_same_world():
    park, gravel = build_world("park", 0), build_world("gravel", 0)
    x, y, _ = drive_start(park, np.random.default_rng(1))
    assert park.route is not None
    assert np.hypot(park.route[:, 0] - x, park.route[:, 1] - y).min() < 1e-9  # on the loop
    assert np.hypot(x - park.start[0], y - park.start[1]) > 1.0
    x, y, _ = drive_start(gravel, np.random.default_rng(1))  # no route: an allowed cell
    assert gravel.allowed_at(x, y)
    start = drive_start(park, np.random.default_rng(2))
    a = simulate_motion(park, RobotModel(), 3.0, (0, 1), start=start)
    b = simulate_motion(park, RobotModel(), 3.0, (0, 1), start=start)
    own = simulate_motion(park, RobotModel(), 3.0, 0)
    np.testing.assert_array_equal(a.x, b.x)  # deterministic
    assert (a.x[0], a.y[0]) == start[:2]
    assert (own.x[0], own.y[0]) == park.start[:2]  # route 0: the world's own drive


def test_record_route_same_world_another_drive(tmp_path):
    own = record("gravel", tmp_path / "r0.mcap", 1.0, seed=4, options=SMALL)
    other = record("gravel", tmp_path / "r1.mcap", 1.0, seed=4, options=SMALL, route=1)
    t0, t1 = np.load(truth_path(own)), np.load(truth_path(other))
    np.testing.assert_array_equal(t0["surface"], t1["surface"])  # one world
    assert int(t1["route"]) == 1
    assert np.hypot(t0["traj_x"][0] - t1["traj_x"][0], t0["traj_y"][0] - t1["traj_y"][0]) > 1.0


def test_record_all_names_the_drives(tmp_path):
    assert route_name("park", 0, 1) == "park"
    assert route_name("park", 2, 3) == "park-r2"
    (tmp_path / "sand-r1.mcap").write_bytes(b"")  # every output is checked before any is written
    with pytest.raises(BagError, match=r"sand-r1\.mcap"):
        record_all(tmp_path, 1.0, seed=0, options=SMALL, routes=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sand-r1.mcap"]
    with pytest.raises(ConfigError, match=r"--routes 0: at least 1 drive"):
        record_all(tmp_path, 1.0, routes=0)
