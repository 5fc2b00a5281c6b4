"""What the sensor side of issue 27 gives on the real bags of ``../shared/realdata``.

- IMU (and GPS) as the measured motion (``traction.measured_motion=imu``, the wheel odometry as
  the command) on ``husky_outdoor_2015.bag`` and ``jackal_2015.bag``: states, the share of
  states each axis is observed, label medians and spreads (observed states; xi_z on turns with
  |w_cmd| > 0.3 rad/s), the labels' own standard deviation (sqrt of the smoothed variance), the
  gyro's noise at standstill, the GPS ground speed against the wheel speed on straight driving,
  and the total turn of the wheels against the gyro.
- Clock domains of every real bag (``ctl_data/bags/clocks.py``): per topic the median and spread
  of header - receive time and where its messages were placed.
- A Neato drive mapped from its ``/scan`` (LaserScan) against its ``/projected_stable_scan``
  (PointCloud2): the share of the wall cells of one map that are wall cells of the other.

Run: ``python -m experiments.real_sensors`` -> ``experiments/results/real_sensors.json``
(about 30 s). The bags' paths are written relative (``experiments/paths.py``).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from ctl_data.bags import clocks as clk
from ctl_data.bags import decode as dec
from ctl_data.bags import open_bag
from ctl_data.extract import extract_bag
from ctl_data.pipeline_file import load_pipeline
from experiments.paths import REPO, shown

REAL = REPO.parent / "shared" / "realdata"
OUT = REPO / "experiments" / "results" / "real_sensors.json"
IMU_BAGS = {  # bag -> (wheel odometry, gyro yaw axis, GPS)
    "husky_outdoor_2015.bag": ("/husky_velocity_controller/odom", "y", "/fix"),
    "jackal_2015.bag": ("/jackal_velocity_controller/odom", "z", None),
}


def _q(x: Any) -> dict[str, float]:
    a = np.asarray(x, dtype=np.float64)
    if not a.size:
        return {}
    p5, p25, p50, p75, p95 = np.percentile(a, [5, 25, 50, 75, 95])
    return {"n": int(a.size), "median": round(float(p50), 4), "p25": round(float(p25), 4),
            "p75": round(float(p75), 4), "p5": round(float(p5), 4), "p95": round(float(p95), 4)}


def imu_labels(name: str, work: Path) -> dict[str, Any]:
    odom, axis, gps = IMU_BAGS[name]
    cfg = load_pipeline("jackal", [f"topics.odom={odom}", f"topics.cmd={odom}",
                                   "traction.measured_motion=imu", "topics.imu=/imu/data",
                                   f"traction.imu_yaw_axis={axis}",
                                   f"topics.gps={gps or 'null'}"])
    res = extract_bag(REAL / name, cfg, work / name, ["traction"])
    s = pq.read_table(res.out_dir / "states.parquet").to_pandas()
    stats = res.manifest["products"]["traction"]["stats"]
    turning = s.observable_z & (s.w_cmd.abs() > 0.3)
    still = (s.v_cmd.abs() < 0.01) & (s.w_cmd.abs() < 0.01)
    dt = 1.0 / cfg.traction.rate_hz
    straight = s.observable_x & (s.w_cmd.abs() < 0.05) & (s.v_cmd > 0.3)
    out: dict[str, Any] = {
        "bag": shown(REAL / name), "states": len(s), "measured": stats["measured"],
        "observable_x_share": round(float(s.observable_x.mean()), 4),
        "observable_z_share": round(float(s.observable_z.mean()), 4),
        "xi_x_observed": _q(s.xi_x[s.observable_x]),
        "xi_z_observed": _q(s.xi_z[s.observable_z]),
        "xi_z_turning": _q(s.xi_z[turning]),
        "xi_z_turning_raw_ratio": _q(s.wz[turning] / s.w_cmd[turning]),
        "xi_x_sd_observed": _q(np.sqrt(s.xi_x_var[s.observable_x])),
        "xi_z_sd_turning": _q(np.sqrt(s.xi_z_var[turning])),
        "gyro_sd_at_standstill_rad_s": round(float(s.wz[still].std()), 4) if still.sum() > 5
        else None, "standstill_states": int(still.sum()),
        "turn_total_rad": {"wheels": round(float(np.abs(s.w_cmd).sum() * dt), 2),
                           "gyro": round(float(np.abs(s.wz).sum() * dt), 2)},
        "clocks": res.manifest["products"]["traction"]["clocks"]["topics"],
    }
    if gps is not None:
        d = s.vx[straight] - s.v_cmd[straight]
        out["gps_speed_minus_wheel_straight_m_s"] = {"n": int(straight.sum()),
                                                     "median": round(float(d.median()), 4),
                                                     "sd": round(float(d.std()), 4)}
    return out


def bag_clocks(path: Path) -> dict[str, Any]:
    with open_bag(path) as bag:
        known = set(dec.CMD_TYPES + dec.CLOUD_TYPES + dec.IMU_TYPES + dec.GPS_TYPES
                    + dec.TF_TYPES + dec.IMAGE_TYPES + dec.CAMERA_INFO_TYPES)
        # a static tree is latched: its stamps say when it was published, not a clock
        topics = [t for t, i in bag.topics.items()
                  if i.count and i.msgtype in known and "static" not in t]
        placed = clk.place(clk.survey_clocks(bag, topics))
    return {"bag": shown(path), "line": clk.summary(placed),
            "topics": {t: c.describe() for t, c in placed.items() if c.samples}}


def _walls(out: Path, level: float) -> set[tuple[int, int]]:
    t = pq.read_table(out / "gridmaps.parquet").to_pydict()
    res = float(json.loads((out / "manifest.json").read_text())["pipeline"]["elevation"]
                ["resolution"])
    cells: set[tuple[int, int]] = set()
    n = t["rows"][0]
    for cx, cy, elev, valid in zip(t["center_x"], t["center_y"], t["elevation"], t["is_valid"],
                                   strict=True):
        e = np.asarray(elev).reshape(n, n)
        v = np.asarray(valid).reshape(n, n) > 0
        rows, cols = np.nonzero(v & (e > level))
        ix = np.round((cx + (cols - (n - 1) / 2) * res) / res - 0.5).astype(int)
        iy = np.round((cy + (rows - (n - 1) / 2) * res) / res - 0.5).astype(int)
        cells.update(zip(ix.tolist(), iy.tolist(), strict=True))
    return cells


def scan_against_cloud(name: str, work: Path) -> dict[str, Any]:
    bag = REAL / "neato" / name
    runs = {}
    for topic in ("/scan", "/projected_stable_scan"):
        out = work / f"{name}{topic.replace('/', '_')}"
        extract_bag(bag, load_pipeline("neato", [f"topics.cloud={topic}"]), out,
                    ["traction", "elevation", "snapshots"])
        runs[topic] = _walls(out, 0.08)
    a, b = runs["/scan"], runs["/projected_stable_scan"]
    near_b = {(x + dx, y + dy) for x, y in b for dx in (-1, 0, 1) for dy in (-1, 0, 1)}
    return {"bag": shown(bag), "wall_cells": {k: len(v) for k, v in runs.items()},
            "scan_walls_in_cloud_walls": round(len(a & b) / max(1, len(a)), 4),
            "scan_walls_within_one_cell_of_cloud_walls": round(len(a & near_b) / max(1, len(a)),
                                                                4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    if not REAL.exists():
        raise SystemExit(f"no real recordings at {shown(REAL)}")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        result: dict[str, Any] = {
            "imu_labels": {n: imu_labels(n, work) for n in IMU_BAGS},
            "clocks": [bag_clocks(p) for p in sorted([*REAL.glob("*.bag"),
                                                      *REAL.glob("neato*/*/")])
                       if p.is_file() or (p / "metadata.yaml").exists()],
            "laserscan": scan_against_cloud("drive_square", work),
        }
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {shown(args.out)}")


if __name__ == "__main__":
    main()
