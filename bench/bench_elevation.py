"""Elevation map: fusion throughput on one core, and accuracy against the simulator's truth.

    python -m bench.bench_elevation                    # both, 30 s bags of the five environments
    python -m bench.bench_elevation --only speed
    python -m bench.bench_elevation --seconds 60 --envs park sand
    python -m bench.bench_elevation --envs park --bag park=bags/park.mcap

Speed: ``GridMapper.add_cloud`` without features, pinned to one CPU core with one BLAS/OpenMP
thread, on clouds decoded beforehand (decoding is the orchestrator's, not timed). Two sets:
(a) synthetic box-scene clouds of 200 000 points from a forward depth camera with the range noise
model, with the default config (voxel grid on for clouds above 30 000 points) and with the
voxel grid off (pure filter + transform + gate + Kalman); (b) the clouds of a simulated bag
(default config). points/s = input points (finite) / wall time of add_cloud; best of 5 passes;
``points_per_cpu_s`` divides by the process CPU time instead (the same on an idle machine, and
what one core's work costs when other jobs share the cores).

Accuracy: each environment's simulated bag (``ctl-data simulate``, kept in ``bench/_data``; an
existing ``*_<env>_*_seed0.mcap`` with its truth sidecar is reused) goes through
``ctl_data.extract.extract_bag`` with stages elevation + snapshots (the real chain: poses
interpolated from odometry, tf_static extrinsics). Truth is the sidecar's ``height`` (the
surface the camera sees) on its 0.05 m grid. Errors of valid cells (is_valid) against the truth
at the cell centre (bilinear) and against the truth averaged over the cell (the 5 x 5 truth cells
inside each 0.25 m cell), as RMSE over (a) every valid cell of every snapshot, (b) every valid
cell of the whole rolling window at each snapshot time. Target: RMSE <= 0.05 m per environment.
Window cells whose true surface spans more than twice their size in height ("wall" cells, see
WALL_SPAN: trunk and bush edges) are scored apart: ``pass`` needs the snapshot RMSE and the window
RMSE of the other ("surface") cells within 0.05 m; ``pass_all_window_cells`` counts walls too.

Writes ``bench/results/elevation.json`` (and the load average: other jobs share the cores).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ctl_data.bags import decode as dec
from ctl_data.bags import open_bag
from ctl_data.config import PipelineConfig
from ctl_data.extract import extract_bag
from ctl_data.frames import PoseTrack
from ctl_data.maps import elevation, mapper
from ctl_data.maps.snapshots import Snapshot
from ctl_data.pipeline_file import load_pipeline
from ctl_data.tables import read_table
from ctl_data.tf import TransformBuffer
from tests.maps.test_elevation import BoxScene, camera_mount, pose

ROOT = Path(__file__).resolve().parent.parent

DATA = ROOT / "bench" / "_data"
RESULTS = ROOT / "bench" / "results"
ENVS = ("park", "gravel", "sand", "bikepath", "forest")


def _pin_one_core() -> int | None:
    try:
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return cpu
    except (AttributeError, OSError):
        return None


def _time_clouds(cfg: PipelineConfig, clouds: list[tuple[dec.Cloud, np.ndarray, np.ndarray]],
                 passes: int = 5) -> dict[str, Any]:
    best, best_cpu = np.inf, np.inf
    stats: dict[str, int] = {}
    for _ in range(passes):
        m = mapper.GridMapper(cfg)
        t0, c0 = time.perf_counter(), time.process_time()
        for cloud, odom_T_base, base_T_sensor in clouds:
            m.add_cloud(cloud, odom_T_base, base_T_sensor)
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
        stats = m.stats
    n = sum(len(c.xyz) for c, _, _ in clouds)
    return {"clouds": len(clouds), "points": n, "points_per_cloud": n // max(len(clouds), 1),
            "seconds": best, "points_per_s": n / best, "cpu_seconds": best_cpu,
            "points_per_cpu_s": n / max(best_cpu, 1e-9), "points_kept": stats["points_kept"],
            "points_voxel_removed": stats["points_voxel_removed"]}


def synthetic_clouds(n_clouds: int = 10, n_points: int = 200_000
                     ) -> list[tuple[dec.Cloud, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(0)
    scene = BoxScene(2.0, 3.0, -0.5, 0.5)
    mount = camera_mount()
    out = []
    for i in range(n_clouds):
        robot = pose(0.05 * i, 0.0, 0.01 * i)
        pts = scene.cloud(rng, robot, mount, n=n_points)
        out.append((dec.Cloud("camera", i * 100_000_000, pts, None, 0), robot, mount))
    return out


def bag_clouds(bag_path: Path, cfg: PipelineConfig, limit: int = 60
               ) -> list[tuple[dec.Cloud, np.ndarray, np.ndarray]]:
    """Decoded clouds of a bag with their (interpolated) poses and extrinsics."""
    track = PoseTrack()
    tf = TransformBuffer(str(bag_path))
    clouds = []
    with open_bag(bag_path) as bag:
        for topic, _, log_ns, msg in bag.messages([cfg.topics.tf_static]):
            tf.add_message(msg, topic, static=True, log_ns=log_ns)
        for topic, _, log_ns, msg in bag.messages([cfg.topics.odom, cfg.topics.cloud]):
            if topic == cfg.topics.odom:
                track.append(dec.header_or_log_ns(msg, log_ns), dec.odometry_pose(msg))
            elif len(clouds) < limit:
                clouds.append(dec.pointcloud2(msg, log_ns))
    out = []
    for c in clouds:
        if track.covers(c.stamp_ns):
            out.append((c, track.at(c.stamp_ns), tf.lookup(cfg.frames.base, c.frame_id)))
    return out


GIVEN: dict[str, Path] = {}


def sim_bag(env: str, seconds: float, seed: int = 0) -> Path:
    """The bag given for ``env``, an existing simulated one (seed 0) with truth, or a new one."""
    if env in GIVEN:
        return GIVEN[env]
    for p in sorted(DATA.glob(f"*_{env}_*s_seed{seed}.mcap")):
        if Path(str(p) + ".truth.npz").exists() and not p.name.startswith("."):
            return p
    path = DATA / f"elevation_{env}_{int(seconds)}s_seed{seed}.mcap"
    DATA.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "ctl_data.cli", "simulate", "--env", env, "--duration",
           str(seconds), "--seed", str(seed), "--out", str(path), "--overwrite", "--workers", "1"]
    subprocess.run(cmd, check=True, cwd=ROOT)
    return path


class _Truth:
    def __init__(self, path: Path) -> None:
        d = np.load(path)
        self.h = d["height"].astype(np.float64)
        self.res = float(d["resolution"])
        self.origin = np.asarray(d["origin"], dtype=np.float64)

    def at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear truth at points (cell [r, c] is the point origin + (c, r) * res)."""
        c = np.clip((x - self.origin[0]) / self.res, 0, self.h.shape[1] - 1.001)
        r = np.clip((y - self.origin[1]) / self.res, 0, self.h.shape[0] - 1.001)
        c0, r0 = np.floor(c).astype(int), np.floor(r).astype(int)
        fc, fr = c - c0, r - r0
        h = self.h
        return ((h[r0, c0] * (1 - fc) + h[r0, c0 + 1] * fc) * (1 - fr)
                + (h[r0 + 1, c0] * (1 - fc) + h[r0 + 1, c0 + 1] * fc) * fr)

    def footprint(self, x: np.ndarray, y: np.ndarray, cell: float) -> np.ndarray:
        """(N, k*k) truth samples inside the map cells centred at (x, y)."""
        k = max(1, int(round(cell / self.res)))
        offs = (np.arange(k) - (k - 1) / 2) * self.res
        return np.stack([self.at(x + dx, y + dy) for dy in offs for dx in offs], axis=1)

    def cell_mean(self, x: np.ndarray, y: np.ndarray, cell: float) -> np.ndarray:
        """Mean of the truth samples inside the map cell centred at (x, y)."""
        return self.footprint(x, y, cell).mean(axis=1)

    def is_wall(self, x: np.ndarray, y: np.ndarray, cell: float) -> np.ndarray:
        """Cells whose true surface spans more than the cell size in height (WALL doc)."""
        f = self.footprint(x, y, cell)
        return (f.max(axis=1) - f.min(axis=1)) > WALL_SPAN * cell


# A cell whose true surface spans more than WALL_SPAN x its size in height inside it (mean slope
# over 63 degrees within one cell: tree trunks, bush faces) has no single height a 2.5D map could
# hold; its error against the truth at the centre says where the trunk edge falls, not how well
# the map fuses. Such cells are scored apart ("wall"), with the geo_trav the map gives them.
WALL_SPAN = 2.0


class _WindowProbe(mapper.GridMapper):
    """The gridmap mapper, also scoring its whole window against truth at snapshot times."""

    truth: _Truth | None = None
    # class-level on purpose: the probe instances the extractor builds all add to one record
    errors: ClassVar[list[np.ndarray]] = []
    errors_mean: ClassVar[list[np.ndarray]] = []
    walls: ClassVar[list[np.ndarray]] = []
    geo: ClassVar[list[np.ndarray]] = []

    def snapshot(self, stamp_ns: int, odom_T_base: np.ndarray) -> None:
        super().snapshot(stamp_ns, odom_T_base)
        if self.truth is None or self.counts["snapshots"] % 5:
            return
        e = self.emap
        valid = e.valid()
        rr, cc = np.nonzero(valid)
        x = (cc + e.ix0 + 0.5) * e.res
        y = (rr + e.iy0 + 0.5) * e.res
        h = e.h[rr, cc]
        type(self).errors.append(h - self.truth.at(x, y))
        type(self).errors_mean.append(h - self.truth.cell_mean(x, y, e.res))
        type(self).walls.append(self.truth.is_wall(x, y, e.res))
        gt = elevation.geo_traversability(e.h, valid, e.res, self.cfg.elevation.geo_trav)
        type(self).geo.append(gt[rr, cc])


def _rmse(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def accuracy(env: str, seconds: float, cfg: PipelineConfig) -> dict[str, Any]:
    bag = sim_bag(env, seconds)
    truth = _Truth(Path(str(bag) + ".truth.npz"))
    _WindowProbe.truth, _WindowProbe.errors, _WindowProbe.errors_mean = truth, [], []
    _WindowProbe.walls, _WindowProbe.geo = [], []
    real = mapper.GridMapper
    mapper.GridMapper = _WindowProbe  # type: ignore[misc]
    try:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            res = extract_bag(bag, cfg, tmp, stages=["elevation", "snapshots"])
            wall = time.perf_counter() - t0
            table = read_table(Path(tmp) / "gridmaps.parquet", "gridmaps")
            stats = res.manifest["products"]["gridmaps"]["stats"]
    finally:
        mapper.GridMapper = real  # type: ignore[misc]
    errs, errs_mean, n_cells, frac_valid = [], [], 0, []
    for row in table.to_pylist():
        s = Snapshot.from_row(row)
        X, Y = s.cell_centers()
        v = s.layers["is_valid"] > 0
        n_cells += v.size
        frac_valid.append(v.mean())
        errs.append(s.layers["elevation"][v] - truth.at(X[v], Y[v]))
        errs_mean.append(s.layers["elevation"][v] - truth.cell_mean(X[v], Y[v], s.resolution))
    e, em = np.concatenate(errs), np.concatenate(errs_mean)
    w = np.concatenate(_WindowProbe.errors) if _WindowProbe.errors else np.zeros(0)
    wm = np.concatenate(_WindowProbe.errors_mean) if _WindowProbe.errors_mean else np.zeros(0)
    walls = np.concatenate(_WindowProbe.walls) if _WindowProbe.walls else np.zeros(0, bool)
    geo = np.concatenate(_WindowProbe.geo) if _WindowProbe.geo else np.zeros(0)
    return {
        "bag": str(bag.relative_to(ROOT)) if bag.is_relative_to(ROOT) else str(bag),
        "snapshots": table.num_rows,
        "snapshot_valid_fraction": float(np.mean(frac_valid)) if frac_valid else 0.0,
        "snapshot_rmse_m": _rmse(e), "snapshot_rmse_cell_mean_m": _rmse(em),
        "snapshot_bias_m": float(np.mean(e)) if e.size else float("nan"),
        "snapshot_p95_abs_m": float(np.percentile(np.abs(e), 95)) if e.size else float("nan"),
        "window_rmse_m": _rmse(w), "window_rmse_cell_mean_m": _rmse(wm),
        "window_cells_scored": int(w.size),
        "window_rmse_surface_m": _rmse(w[~walls]),
        "window_wall_fraction": float(walls.mean()) if walls.size else 0.0,
        "window_rmse_wall_m": _rmse(w[walls]),
        "window_wall_geo_trav_zero_fraction": float(np.mean(geo[walls] == 0)) if walls.any()
        else float("nan"),
        "pass": bool(_rmse(e) <= 0.05 and _rmse(w[~walls]) <= 0.05),
        "pass_all_window_cells": bool(_rmse(w) <= 0.05),
        "extract_wall_s": wall,
        "stats": {k: stats[k] for k in ("clouds", "points_in", "points_kept", "points_outliers",
                                        "points_voxel_removed", "cells_inflated") if k in stats},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", choices=("speed", "accuracy"))
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--envs", nargs="+", default=list(ENVS))
    ap.add_argument("--bag", action="append", default=[], metavar="ENV=PATH",
                    help="Use this simulated bag (with its .truth.npz) for ENV.")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="Pipeline override, e.g. elevation.max_range=5.")
    ap.add_argument("--out", type=Path, default=RESULTS / "elevation.json")
    args = ap.parse_args()
    for item in args.bag:
        env, _, path = item.partition("=")
        GIVEN[env] = Path(path)
    cfg = load_pipeline("sim", args.overrides)
    old = json.loads(args.out.read_text()) if args.out.exists() else {}
    result: dict[str, Any] = {**old, "load_average": os.getloadavg(), "overrides": args.overrides}
    if args.only in (None, "speed"):
        cpu = _pin_one_core()
        syn = synthetic_clouds()
        no_voxel = cfg.model_copy(deep=True)
        no_voxel.elevation.voxel_size = 0.0
        speed = {"cpu": cpu, "target_points_per_s": 2e6,
                 "synthetic_default": _time_clouds(cfg, syn),
                 "synthetic_no_voxel": _time_clouds(no_voxel, syn)}
        bag = sim_bag(args.envs[0], args.seconds)
        speed["sim_bag_default"] = {"bag": bag.name, **_time_clouds(cfg, bag_clouds(bag, cfg))}
        result["speed"] = speed
        print(json.dumps(speed, indent=2))
    if args.only in (None, "accuracy"):
        acc = result.get("accuracy", {})
        for env in args.envs:
            acc[env] = accuracy(env, args.seconds, cfg)
            print(env, json.dumps(acc[env], indent=2))
        result["accuracy"] = acc
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
