"""An IMU's yaw rate and a GPS's ground speed as the measured motion, with the wheel odometry as
the command (``traction.measured_motion=imu``; ctl_data/traction/measured.py): the pure parts,
then a generated bag through init-pipeline and extract, and the refusals."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from ctl_data.cli import data_app
from ctl_data.errors import ConfigError
from ctl_data.extract import extract_bag
from ctl_data.pipeline_file import load_pipeline
from ctl_data.traction.measured import EARTH_RADIUS_M, gps_ground_speed, step_means
from tests.test_init_pipeline import ODOM, T0, T, _header, _vec, odometry, write_bag

NS = 1_000_000_000
LAT0, LON0 = 42.0, -71.0
XI_X, XI_Z = 0.8, 0.6  # the ground's traction in the generated bag
runner = CliRunner()


def _fixes(t: np.ndarray, east: np.ndarray, north: np.ndarray) -> np.ndarray:
    lat = LAT0 + np.degrees(north / EARTH_RADIUS_M)
    lon = LON0 + np.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(LAT0))))
    return np.stack([lat, lon, np.full(len(t), 0.64), np.zeros(len(t))], axis=1)


def test_gps_ground_speed_fits_a_line_over_the_window() -> None:
    t = np.arange(0, 20, 0.4)
    rng = np.random.default_rng(1)
    east = 1.5 * t * math.cos(0.3) + rng.normal(0, 0.05, len(t))
    north = 1.5 * t * math.sin(0.3) + rng.normal(0, 0.05, len(t))
    fixes = _fixes(t, east, north)
    fixes[10, 3] = -1  # no fix: not used
    fixes[11, 2] = 100.0  # too uncertain: not used
    ns, speed = gps_ground_speed((t * NS).astype(np.int64), fixes, 2.0, 25.0)
    assert len(ns) == len(t) - 2
    assert abs(np.median(speed) - 1.5) < 0.02
    assert np.all(np.abs(speed - 1.5) < 0.25)
    none_ns, none = gps_ground_speed(np.zeros(2, np.int64), fixes[:2], 2.0, 25.0)
    assert len(none_ns) == len(none) == 0


def test_step_means_average_within_half_a_step() -> None:
    ns = np.array([0, 30, 60, 90, 120, 300], np.int64) * 1_000_000
    values = np.array([1.0, 2.0, 3.0, np.nan, 5.0, 7.0])
    mean, have = step_means(np.array([0, 100, 200], np.int64) * 1_000_000, ns, values,
                            100_000_000)
    np.testing.assert_allclose(mean[:2], [1.5, 4.0])  # (-50, 50] ms: 0, 30; (50, 150]: 60, 120
    assert have.tolist() == [True, True, False]


def imu(ns: int, rate: tuple[float, float, float]) -> Any:
    q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    return T["sensor_msgs/msg/Imu"](
        header=_header(ns, "imu_link"), orientation=q, orientation_covariance=np.zeros(9),
        angular_velocity=_vec(*rate), angular_velocity_covariance=np.zeros(9),
        linear_acceleration=_vec(z=9.81), linear_acceleration_covariance=np.zeros(9))


def navsat(ns: int, lat: float, lon: float) -> Any:
    return T["sensor_msgs/msg/NavSatFix"](
        header=_header(ns, "gps"), status=T["sensor_msgs/msg/NavSatStatus"](status=0, service=1),
        latitude=lat, longitude=lon, altitude=10.0,
        position_covariance=np.array([0.64, 0, 0, 0, 0.64, 0, 0, 0, 2.0]),
        position_covariance_type=2)


@pytest.fixture(scope="module")
def outdoor_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A skid-steer robot without commands: its wheel odometry says 1 m/s and 0.5 rad/s in
    turns; it really goes XI_X and turns XI_Z of that. The IMU (yaw on its -y axis: a rotated
    mount) and a GPS at 2.5 Hz see the true motion."""
    rng = np.random.default_rng(0)
    msgs: list[tuple[str, str, int, Any]] = []
    dt = 0.02
    pose_w = [0.0, 0.0, 0.0]  # the wheel odometry's integration
    pose_t = [0.0, 0.0, 0.0]  # the truth
    for k in range(int(30 / dt)):
        t = k * dt
        v, w = 1.0, (0.5 if (t % 10) > 5 else -0.5 if (t % 10) > 2.5 else 0.0)
        ns = T0 + int(round(t * NS))
        if k % 5 == 0:  # wheel odometry at 10 Hz
            msgs.append(("/wheel_controller/odom", ODOM, ns,
                         odometry(ns, "odom", "base_link", tuple(pose_w), (v, 0.0, w))))
        if k % 2 == 0:  # IMU at 25 Hz
            msgs.append(("/imu/data", "sensor_msgs/msg/Imu", ns + 1000,
                         imu(ns + 1000, (0.0, -(XI_Z * w + rng.normal(0, 0.02)), 0.0))))
        if k % 20 == 0:  # GPS at 2.5 Hz
            east, north = pose_t[0] + rng.normal(0, 0.05), pose_t[1] + rng.normal(0, 0.05)
            lat = LAT0 + math.degrees(north / EARTH_RADIUS_M)
            lon = LON0 + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(LAT0))))
            msgs.append(("/fix", "sensor_msgs/msg/NavSatFix", ns + 2000,
                         navsat(ns + 2000, lat, lon)))
        for p, vv, ww in ((pose_w, v, w), (pose_t, XI_X * v, XI_Z * w)):
            p[0] += vv * dt * math.cos(p[2])
            p[1] += vv * dt * math.sin(p[2])
            p[2] += ww * dt
    return write_bag(tmp_path_factory.mktemp("outdoor") / "outdoor", msgs)


def test_init_pipeline_picks_the_imu_and_extract_labels_the_ground(outdoor_bag: Path,
                                                                   tmp_path: Path) -> None:
    out = tmp_path / "p.yaml"
    r = runner.invoke(data_app, ["init-pipeline", str(outdoor_bag), "--out", str(out), "-q"])
    assert r.exit_code == 0, r.output
    assert "topics.cmd" not in r.stderr
    cfg = load_pipeline(out)
    assert cfg.topics.cmd == cfg.topics.odom == "/wheel_controller/odom"
    assert (cfg.topics.imu, cfg.topics.gps) == ("/imu/data", "/fix")
    assert cfg.traction.measured_motion == "imu"
    assert cfg.traction.imu_yaw_axis == "-y"
    text = " ".join(out.read_text().replace("#", " ").split())  # the comments, unwrapped
    assert re.search(r"correlation per axis x [+-]0\.\d\d, y -1\.00, .* in turns the gyro reads "
                     r"0\.(59|60|61) x the odometry's yaw rate", text)
    res = extract_bag(outdoor_bag, cfg, tmp_path / "ex", ["traction"])
    s = pq.read_table(res.out_dir / "states.parquet").to_pandas()
    turning = s.observable_z & (s.w_cmd.abs() > 0.4)
    assert turning.sum() > 100
    assert abs(s.xi_z[turning].median() - XI_Z) < 0.05
    assert s.observable_x.mean() > 0.9  # the GPS covers the drive
    assert abs(s.xi_x[s.observable_x].median() - XI_X) < 0.05
    measured = res.manifest["products"]["traction"]["stats"]["measured"]
    assert measured["imu_yaw_axis"] == "-y"
    assert measured["states_with_imu"] == len(s)
    # without the GPS: xi_x is not observed (pulled to 1, flagged), xi_z still measured
    res = extract_bag(outdoor_bag, load_pipeline(out, ["topics.gps=null"]), tmp_path / "nogps",
                      ["traction"])
    s = pq.read_table(res.out_dir / "states.parquet").to_pandas()
    assert not s.observable_x.any()
    assert abs(s.xi_z[s.observable_z & (s.w_cmd.abs() > 0.4)].median() - XI_Z) < 0.05


def test_one_topic_as_command_and_measurement_is_refused_with_the_why(outdoor_bag: Path,
                                                                     tmp_path: Path) -> None:
    odom = "/wheel_controller/odom"
    cfg = load_pipeline("jackal", [f"topics.odom={odom}", f"topics.cmd={odom}"])
    with pytest.raises(ConfigError, match=rf"topics\.cmd and topics\.odom are both {odom}: the "
                       r"command and the measured motion would be one series .*"
                       r"--set traction\.measured_motion=imu --set topics\.imu="):
        extract_bag(outdoor_bag, cfg, tmp_path / "x", ["traction"])
    cfg = load_pipeline("jackal", [f"topics.odom={odom}", f"topics.cmd={odom}",
                                   "traction.measured_motion=imu"])
    with pytest.raises(ConfigError, match=r"traction\.measured_motion=imu needs topics\.imu"):
        extract_bag(outdoor_bag, cfg, tmp_path / "x", ["traction"])
    assert not (tmp_path / "x").exists()
