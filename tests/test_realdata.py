"""Real recordings end to end (../shared/realdata, see its README): the five ROS 2 Neato drives
through extract (traction, elevation from the world-frame laser cloud placed through /tf,
contacts on geo_trav) and build-dataset; the Husky stereo bag's slip label with the wheel
odometry as the command; the Jackal and the outdoor Husky bags' missing-topic errors.

Skipped, with the path, only where the folder is absent. Each bag is extracted once per module.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from ctl_data.bags import open_bag
from ctl_data.bags.decode import pointcloud2
from ctl_data.cli import data_app
from ctl_data.datasets import build_dataset
from ctl_data.errors import DatasetError, TopicError
from ctl_data.extract import extract_bag
from ctl_data.extract.run import ExtractResult
from ctl_data.pipeline_file import load_pipeline
from tests.conftest import SHARED

REAL = SHARED / "realdata"
NEATO = REAL / "neato"
NEATO_BAGS = ("drive_square", "finite-state-controller", "obstacle-avoider", "person_follower",
              "test-bag")
runner = CliRunner()


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real recording not found at {path}")
    return path


@pytest.fixture(scope="module")
def neato(tmp_path_factory: pytest.TempPathFactory) -> dict[str, ExtractResult]:
    """The five Neato drives extracted with pipelines/neato.yaml and no --set or --stages."""
    _need(NEATO)
    cfg = load_pipeline("neato")
    root = tmp_path_factory.mktemp("neato")
    return {b: extract_bag(_need(NEATO / b), cfg, root / b) for b in NEATO_BAGS}


def _grids(out: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """elevation, geo_trav, is_valid of every snapshot: (snapshots, rows, cols) each."""
    t = pq.read_table(out / "gridmaps.parquet")
    n = t.column("rows")[0].as_py()
    return tuple(np.stack([np.asarray(v, dtype=np.float64).reshape(n, n)
                           for v in t.column(name).to_pylist()])
                 for name in ("elevation", "geo_trav", "is_valid"))  # type: ignore[return-value]


def _laser_height(bag: Path) -> float:
    """The height the bag's registered scan lies at (its clouds' z, one value per bag)."""
    with open_bag(bag) as b:
        for _, _, log_ns, msg in b.messages(["/projected_stable_scan"]):
            z = pointcloud2(msg, log_ns).xyz[:, 2]
            if len(z):
                assert np.ptp(z) < 1e-6  # a planar scan
                return float(z[0])
    raise AssertionError(f"{bag}: no cloud")


@pytest.mark.parametrize("name", NEATO_BAGS)
def test_neato_extracts_every_product(neato: dict[str, ExtractResult], name: str) -> None:
    res = neato[name]
    assert res.ran == ["traction", "gridmaps", "contacts"]
    assert res.skipped == {"visual": "topics.image is not set: feature layers are absent"}
    products = res.manifest["products"]
    # frames from the odometry messages and the bag's tree; the cloud placed through it
    frames = products["gridmaps"]["frames"]
    assert (frames["world"], frames["robot"]) == ("odom", "base_footprint")
    assert frames["tf"] == "/tf"
    assert "base_laser_link" in frames["tree"]
    assert frames["dropped_tf_samples"]["/tf base_footprint"] > 100  # the odometry owns it
    gstats = products["gridmaps"]["stats"]
    assert frames["clouds_in_world_frame"] == gstats["clouds"] - gstats["clouds_before_odom"]
    assert frames["clouds_outside_tf"] == 0
    # traction: finite labels over the whole drive
    states = pq.read_table(res.out_dir / "states.parquet")
    xi = np.asarray(states.column("xi_x"))
    assert len(xi) > 100
    assert np.isfinite(xi).all()
    # elevation: the floor (where the robot stood) flat, the walls at the scan's height
    h, geo, valid = _grids(res.out_dir)
    wall_h = _laser_height(NEATO / name)
    ok = valid > 0
    floor = ok & (h < wall_h / 2)
    wall = ok & ~floor
    assert floor.sum() > 1000
    assert wall.sum() > 0
    assert np.abs(h[floor]).max() <= 0.03
    assert np.abs(h[wall] - wall_h).max() <= 0.01
    # a window spanning floor and wall is a step of wall_h: geo_trav at most 1 - w_t * t
    g = load_pipeline("neato").elevation.geo_trav
    bound = 1 - g.weights[1] / sum(g.weights) * wall_h / g.step_crit
    spans = _spanning(np.where(ok, h, np.nan), wall_h / 2) & ok
    assert spans.sum() > 0
    assert np.nanmax(geo[spans]) <= bound + 1e-6
    # contacts on geo_trav only (no camera), at least a thousand of them
    samples = pq.read_table(res.out_dir / "samples.parquet")
    phi = [c for c in samples.column_names if c.startswith("phi_")]
    assert phi == [f"phi_{w}_geo_trav" for w in ("fl", "fr", "rl", "rr")]
    assert samples.num_rows > 1000
    assert np.isfinite(np.asarray(samples.column("phi_fl_geo_trav"))).all()


def _spanning(h: np.ndarray, split: float) -> np.ndarray:
    """Cells whose 3x3 window holds a cell below ``split`` and one above (NaN: neither)."""
    low = np.nan_to_num(h < split).astype(bool)
    high = np.nan_to_num(h >= split).astype(bool)
    pad = ((0, 0), (1, 1), (1, 1))
    lo, hi = np.pad(low, pad), np.pad(high, pad)
    n_r, n_c = h.shape[1:]
    any_lo = np.zeros_like(low)
    any_hi = np.zeros_like(high)
    for dr in range(3):
        for dc in range(3):
            any_lo |= lo[:, dr:dr + n_r, dc:dc + n_c]
            any_hi |= hi[:, dr:dr + n_r, dc:dc + n_c]
    return any_lo & any_hi


def test_neato_walls_stay_where_the_scan_put_them(neato: dict[str, ExtractResult]) -> None:
    """The cloud is registered in odom: placed into the robot frame through /tf and back with
    the odometry, every wall cell of the map holds a point of the raw cloud."""
    res = neato["drive_square"]
    res_m = load_pipeline("neato").elevation.resolution
    cells = set()
    with open_bag(NEATO / "drive_square") as b:
        for _, _, log_ns, msg in b.messages(["/projected_stable_scan"]):
            xy = np.floor(pointcloud2(msg, log_ns).xyz[:, :2] / res_m).astype(int)
            cells.update(map(tuple, xy.tolist()))
    t = pq.read_table(res.out_dir / "gridmaps.parquet").to_pydict()
    wall_h = _laser_height(NEATO / "drive_square")
    n = t["rows"][0]
    walls = set()
    for cx, cy, elev, valid in zip(t["center_x"], t["center_y"], t["elevation"], t["is_valid"],
                                   strict=True):
        e = np.asarray(elev).reshape(n, n)
        v = np.asarray(valid).reshape(n, n) > 0
        rows, cols = np.nonzero(v & (e > wall_h / 2))
        ix = np.round((cx + (cols - (n - 1) / 2) * res_m) / res_m - 0.5).astype(int)
        iy = np.round((cy + (rows - (n - 1) / 2) * res_m) / res_m - 0.5).astype(int)
        walls.update(zip(ix.tolist(), iy.tolist(), strict=True))
    assert len(walls) > 20
    assert walls <= cells


def test_neato_dataset_of_five_environments(neato: dict[str, ExtractResult],
                                            tmp_path: Path) -> None:
    envs = {f"d{i + 1}": [str(neato[b].out_dir)] for i, b in enumerate(NEATO_BAGS)}
    card = build_dataset(tmp_path / "neato", envs, load_pipeline("neato"))
    assert list(card["envs"]) == list(envs)
    assert card["layers"] == ["geo_trav"]
    assert card["pipeline_name"] == "neato"
    for i, b in enumerate(NEATO_BAGS):
        env = card["envs"][f"d{i + 1}"]
        assert [x["bag_id"] for x in env["bags"]] == [b]
        rows = neato[b].manifest["products"]["contacts"]["rows"]
        assert 0 < env["bags"][0]["samples"] <= rows
    parts = sorted((tmp_path / "neato").glob("env=*/split=*/part-0.parquet"))
    assert {p.parent.parent.name for p in parts} == {f"env={e}" for e in envs}


def test_neato_with_the_jackal_pipeline_and_sets(tmp_path: Path) -> None:
    """The command of issue 13 (it used to stop at the missing base_link -> odom transform)."""
    bag = _need(NEATO / "drive_square")
    out = tmp_path / "ex"
    r = runner.invoke(data_app, [
        "extract", str(bag), "--pipeline", "jackal", "--out", str(out), "-q",
        "--set", "topics.odom=/odom", "--set", "topics.cmd=/cmd_vel",
        "--set", "topics.cloud=/projected_stable_scan", "--set", "contacts.layers=[geo_trav]"])
    assert r.exit_code == 0, r.output
    assert f"{out}: ran traction, gridmaps, contacts" in r.output
    manifest = json.loads((out / "manifest.json").read_text())
    gm = manifest["products"]["gridmaps"]
    assert gm["frames"]["robot"] == "base_footprint"  # from the odometry, not frames.base
    # the laser never sees the floor: without elevation.footprint_radius no wheel stands on an
    # observed cell (pipelines/neato.yaml sets it)
    contacts = manifest["products"]["contacts"]["stats"]
    assert contacts["samples"] == 0
    assert contacts["invalid_cell"] == contacts["pairs"] > 0


def test_husky_stereo_wheel_odometry_as_the_command(tmp_path: Path) -> None:
    bag = _need(REAL / "husky_stereo_2013.bag")
    cfg = load_pipeline("jackal", ["topics.odom=/stereo_odometer/odometry",
                                   "topics.cmd=/wheel_odometry",
                                   "odometry.cmd_twist_frame=parent"])
    res = extract_bag(bag, cfg, tmp_path / "husky", ["traction"])
    s = pq.read_table(res.out_dir / "states.parquet").to_pandas()
    assert len(s) > 1000
    assert np.isfinite(s[["xi_x", "xi_z", "v_cmd", "vx"]].to_numpy()).all()
    # the wheel odometry's twist is in its parent frame: rotated, it is a forward speed
    assert (s.v_cmd >= 0).mean() > 0.99
    moving = s.v_cmd > 0.5
    ratio = s.vx[moving] / s.v_cmd[moving]  # what the two odometries say, state by state
    lo, hi = np.percentile(ratio, [5, 95])
    assert lo <= s.xi_x[moving].median() <= hi
    assert s.xi_x[moving].median() < 0.95  # a skid-steer robot slips: visual < wheel speed


@pytest.mark.parametrize(("name", "odom"), [
    ("jackal_2015.bag", "/jackal_velocity_controller/odom"),
    ("husky_outdoor_2015.bag", "/husky_velocity_controller/odom"),
])
def test_bags_without_commands_name_the_missing_topic(name: str, odom: str,
                                                      tmp_path: Path) -> None:
    bag = _need(REAL / name)
    cfg = load_pipeline("jackal", [f"topics.odom={odom}"])
    with pytest.raises(TopicError, match=rf"{name}: topics\.cmd '/cmd_vel' is not in the bag; "
                       rf"the bag has: .*{odom} \[nav_msgs/msg/Odometry\].*"
                       r"Use --set topics\.cmd=/your/topic"):
        extract_bag(bag, cfg, tmp_path / "ex", None)
    assert not (tmp_path / "ex").exists()
    # and the cloud: --stages elevation asks for it
    with pytest.raises(TopicError, match=rf"{name}: topics\.cloud '/zed2i/.*' is not in the bag"):
        extract_bag(bag, cfg, tmp_path / "ex", ["elevation"])


# -- measured motion, clocks and labels-only bags (issue 27) ---------------------------------

def _imu_states(tmp_path: Path, name: str, odom: str, axis: str,
                gps: str | None) -> tuple[Any, dict[str, Any]]:
    bag = _need(REAL / name)
    cfg = load_pipeline("jackal", [f"topics.odom={odom}", f"topics.cmd={odom}",
                                   "traction.measured_motion=imu", "topics.imu=/imu/data",
                                   f"traction.imu_yaw_axis={axis}",
                                   f"topics.gps={gps if gps else 'null'}"])
    res = extract_bag(bag, cfg, tmp_path / name, ["traction"])
    return (pq.read_table(res.out_dir / "states.parquet").to_pandas(),
            res.manifest["products"]["traction"]["stats"]["measured"])


def test_husky_outdoor_imu_and_gps_labels(tmp_path: Path) -> None:
    """The wheel odometry as the command, the IMU's yaw rate (its y axis: a rotated mount) and
    the GPS's ground speed as the measured motion (docs/traction.md: 0.99 and 1.03 measured)."""
    s, measured = _imu_states(tmp_path, "husky_outdoor_2015.bag",
                              "/husky_velocity_controller/odom", "y", "/fix")
    assert len(s) > 3900
    assert (measured["imu_samples"], measured["gps_fixes"]) == (11865, 989)
    assert s.observable_x.mean() > 0.9  # the GPS covers the drive
    assert 0.9 <= s.xi_x[s.observable_x].median() <= 1.1
    turning = s.observable_z & (s.w_cmd.abs() > 0.3)
    assert turning.sum() > 50
    assert 0.85 <= s.xi_z[turning].median() <= 1.2


def test_jackal_imu_labels_say_the_wheels_overstate_the_turns(tmp_path: Path) -> None:
    """The Jackal's wheel odometry turns 35.6 rad in 61 s, its gyro 4.8 rad (the IMU's own
    orientation agrees): xi_z about 0.08 (docs/traction.md); no GPS, so no xi_x label."""
    s, _ = _imu_states(tmp_path, "jackal_2015.bag", "/jackal_velocity_controller/odom", "z",
                       None)
    assert len(s) > 600
    assert not s.observable_x.any()
    turning = s.observable_z & (s.w_cmd.abs() > 0.3)
    assert turning.sum() > 300
    assert 0.03 <= s.xi_z[turning].median() <= 0.2


def test_neato2022_boot_clock_odometry_meets_its_commands(tmp_path: Path) -> None:
    """The odometry's headers run on the robot's boot clock, the Twist commands on the
    recorder's: the measured offset puts them on one clock (it used to be refused)."""
    bag = _need(REAL / "neato2022" / "person_follower_demo")
    # neato.yaml's drive is the 2024 robot's (0.5 s dead time, wheel cap): not this one's
    cfg = load_pipeline("neato", {"traction.actuator_delay_v": 0, "traction.actuator_delay_w": 0,
                                  "traction.actuator_tau_v": 0, "traction.actuator_tau_w": 0,
                                  "traction.reachable_v": None, "traction.reachable_w": None})
    res = extract_bag(bag, cfg, tmp_path / "pf", ["traction"])
    clocks = res.manifest["products"]["traction"]["clocks"]
    odom = clocks["topics"]["/odom"]
    assert odom["placed"] == "shifted"
    assert abs(odom["shift_s"] + 1663553667.75) < 0.05
    assert odom["spread_s"] < 0.1
    assert clocks["line"].startswith("/odom: header stamps 1663553667.7")
    s = pq.read_table(res.out_dir / "states.parquet").to_pandas()
    assert len(s) > 150
    assert s.cmd_stale.mean() < 0.3
    assert 0.9 <= s.xi_x[s.observable_x].median() <= 1.05  # a flat floor


def test_husky_stereo_in_a_dataset_says_what_is_missing(tmp_path: Path) -> None:
    bag = _need(REAL / "husky_stereo_2013.bag")
    cfg = load_pipeline("jackal", ["topics.odom=/stereo_odometer/odometry",
                                   "topics.cmd=/wheel_odometry",
                                   "odometry.cmd_twist_frame=parent", "topics.cloud=null"])
    res = extract_bag(bag, cfg, tmp_path / "husky")
    with pytest.raises(DatasetError, match=r"husky: no wheel-contact samples: .*"
                       r"husky_stereo_2013\.bag has traction labels only \(skipped contacts, "
                       r"elevation, snapshots, visual: topics\.cloud is not set .*leave this bag "
                       r"out of the dataset, or, if it has a cloud on another topic, extract it "
                       r"again with --set topics\.cloud=/your/cloud$"):
        build_dataset(tmp_path / "ds", {"d1": [str(res.out_dir)]}, cfg)
