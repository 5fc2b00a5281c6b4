"""sensor_msgs/LaserScan as the cloud source: its ranges as points in the scan's frame
(ctl_data/bags/decode.py ``laserscan``), and a generated indoor bag (a corridor seen by a planar
laser) through init-pipeline and extract to a map whose walls are where the laser saw them."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from ctl_data.bags import decode as dec
from ctl_data.cli import data_app
from ctl_data.errors import MessageError
from ctl_data.pipeline_file import load_pipeline
from tests.test_init_pipeline import ODOM, T0, TF, TWIST, T, _header, odometry, tf, twist, write_bag

SCAN = "sensor_msgs/msg/LaserScan"
LASER_Z, HALF_WIDTH, RANGE_MAX = 0.2, 1.0, 5.0
runner = CliRunner()


def scan(ns: int, ranges: list[float], a0: float = 0.0, da: float = math.pi / 2,
         lo: float = 0.1, hi: float = RANGE_MAX) -> Any:
    return T[SCAN](header=_header(ns, "laser"), angle_min=a0, angle_max=a0 + da * len(ranges),
                   angle_increment=da, time_increment=0.0, scan_time=0.1, range_min=lo,
                   range_max=hi, ranges=np.asarray(ranges, np.float32),
                   intensities=np.zeros(0, np.float32))


def test_ranges_become_points_and_invalid_ones_are_dropped() -> None:
    c = dec.cloud(scan(5, [1.0, float("nan"), 2.0, float("inf"), 0.05, 6.0, 0.0]), SCAN)
    assert (c.frame_id, c.stamp_ns) == ("laser", 5)
    # beams 0 and 2 (at 0 and pi): NaN, inf, below range_min, above range_max and 0 dropped
    np.testing.assert_allclose(c.xyz, [[1.0, 0.0, 0.0], [-2.0, 0.0, 0.0]], atol=1e-6)
    assert c.n_nonfinite == 5
    assert c.xyz.dtype == np.float32
    with pytest.raises(MessageError, match=r"laser scan at stamp 5 ns \(frame 'laser'\): "
                       r"angle_increment is 0 with 2 ranges"):
        dec.laserscan(scan(5, [1.0, 1.0], da=0.0))


def corridor_ranges(n: int = 360) -> list[float]:
    """A laser at the corridor's centre line, facing along it: the walls at y = +-HALF_WIDTH."""
    out = []
    for i in range(n):
        s = math.sin(2 * math.pi * i / n)
        r = HALF_WIDTH / abs(s) if abs(s) > 1e-9 else float("inf")
        out.append(r if r <= RANGE_MAX else float("inf"))  # no return: out of range
    return out


@pytest.fixture(scope="module")
def indoor_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A robot driving 6 s along a corridor at 0.2 m/s, a 1-degree laser 0.2 m up."""
    msgs: list[tuple[str, str, int, Any]] = [
        ("/tf_static", TF, T0, tf(T0, ("base_link", "laser", 0.1, 0.0)))]
    tf_z = msgs[0][3].transforms[0].transform.translation
    tf_z.z = LASER_Z
    ranges = corridor_ranges()
    for k in range(60):
        ns = T0 + k * 100_000_000
        x = 0.02 * k
        msgs.append(("/odom", ODOM, ns, odometry(ns, "odom", "base_link", (x, 0.0, 0.0),
                                                 (0.2, 0.0, 0.0))))
        msgs.append(("/cmd_vel", TWIST, ns, twist(0.2, 0.0)))
        if k % 2 == 0:
            msgs.append(("/scan", SCAN, ns + 1000,
                         scan(ns + 1000, ranges, 0.0, 2 * math.pi / 360, 0.1, RANGE_MAX)))
    return write_bag(tmp_path_factory.mktemp("indoor") / "indoor", msgs)


def test_a_laser_only_robot_gets_a_map(indoor_bag: Path, tmp_path: Path) -> None:
    out = tmp_path / "indoor.yaml"
    r = runner.invoke(data_app, ["init-pipeline", str(indoor_bag), "--out", str(out), "-q"])
    assert r.exit_code == 0, r.output
    cfg = load_pipeline(out)
    e = cfg.elevation
    assert cfg.topics.cloud == "/scan"
    # 1 degree between beams is 0.022 m at a quarter of the 5 m range: a 0.04 m cell
    assert e.resolution == 0.04
    assert (e.min_range, e.max_range, e.size) == (0.1, 5.0, 10.0)
    assert e.noise_model == "lidar"
    assert e.height_band == (-0.5, 0.7)  # from tf: the laser 0.2 m up
    text = " ".join(out.read_text().replace("#", " ").split())
    assert "/scan is a laser scan (range 0.1..5 m, 1.00 deg between beams)" in text
    r = runner.invoke(data_app, ["extract", str(indoor_bag), "--pipeline", str(out), "--out",
                                 str(tmp_path / "ex"), "--stages", "traction,elevation,snapshots",
                                 "-q"])
    assert r.exit_code == 0, r.output
    t = pq.read_table(tmp_path / "ex" / "gridmaps.parquet").to_pydict()
    assert len(t["rows"]) > 0
    n, res = t["rows"][-1], e.resolution
    elev = np.asarray(t["elevation"][-1]).reshape(n, n)
    valid = np.asarray(t["is_valid"][-1]).reshape(n, n) > 0
    rows = np.nonzero(valid)[0]
    y = t["center_y"][-1] + (rows - (n - 1) / 2) * res
    assert len(rows) > 20
    # every observed cell is a wall cell (|y| = HALF_WIDTH) at the laser's height
    assert np.abs(np.abs(y) - HALF_WIDTH).max() <= res
    np.testing.assert_allclose(elev[valid], LASER_Z, atol=0.02)
