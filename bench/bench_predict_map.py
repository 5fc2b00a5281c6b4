"""``ctl-train predict-map`` speed: time per snapshot at the demo's map size.

    .venv/bin/python -m bench.bench_predict_map [--snapshots 200] [--rounds 5]

The demo's snapshots (the ``sim`` pipeline: ``snapshots.size`` 3 m at ``elevation.resolution``
0.25 m) are 12 x 12 cells; an ensemble of 5 members [16, 32, 32, 16] over phi = 4 wheels x
(geo_trav, feat_0..2) and v = (vx, wz) (random weights: the time does not depend on them),
``torch.set_num_threads(1)`` (predict-map's default). Measured:

- ``predict_snapshot``: the prediction of one snapshot (the robot at each of its 144 cells),
  median over ``--rounds`` rounds of ``--snapshots`` snapshots, wall and process CPU time; also
  at 32 x 32 cells (an 8 m map, navigate's) for how it scales;
- ``predict_map``: the whole command without pictures (read gridmaps and states, predict,
  write tractionmaps.parquet and tractionmaps.mcap), per snapshot;
- ``picture``: one PNG (8 panels).

The machine is shared: the load average is recorded before and after.
Writes ``bench/results/predict_map.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import torch

from ctl_data.arrow_schemas import arrow_schema
from ctl_data.maps.snapshots import BASE_LAYERS, Snapshot, SnapshotStore, feature_layers
from ctl_data.tables import write_table
from ctl_data.traction_map.config import TractionMapConfig
from ctl_data.traction_map.figures import draw_traction_map
from ctl_data.traction_map.layers import predict_snapshot
from ctl_data.traction_map.predictor import MapPredictor
from ctl_data.traction_map.run import predict_map
from ctl_data.train.checkpoints import load_stage, save_stage
from ctl_data.train.config import TrainConfig
from ctl_data.train.ensemble import Normaliser, VectorEnsemble

ROOT = Path(__file__).resolve().parent.parent
WHEELS = [(0.15, 0.20), (0.15, -0.20), (-0.15, 0.20), (-0.15, -0.20)]
FEATS = feature_layers(3)
PHI_LAYERS = ["geo_trav", *FEATS]


def checkpoint(folder: Path) -> Path:
    torch.manual_seed(0)
    phi = [f"phi_{w}_{layer}" for w in ("fl", "fr", "rl", "rr") for layer in PHI_LAYERS]
    d = len(phi) + 2
    ens = VectorEnsemble(d, 2, [16, 32, 32, 16], 5)
    norm = Normaliser(np.zeros(d, np.float32), np.ones(d, np.float32),
                      np.ones(2, np.float32), np.full(2, 0.05, np.float32))
    meta = {"method": "wvn", "seed": 0, "stage": 1, "env": "d1", "parent": None,
            "config": TrainConfig().to_dict(),
            "columns": {"phi_columns": phi, "v_columns": ["vx", "wz"],
                        "label_columns": ["xi_x", "xi_z"]},
            "normalisation": norm.to_dict(), "normalised_at": "d1",
            "velocity_limits": {"low": [0.0, -0.5], "high": [1.0, 0.5]},
            "test_nll": {"d1": None}}
    save_stage(folder, meta, ens, None, {}, None)
    return folder


def snapshots(count: int, n: int) -> list[Snapshot]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(count):
        layers = {k: rng.normal(size=(n, n)).astype(np.float32)
                  for k in [*BASE_LAYERS, *FEATS]}
        layers["is_valid"] = (rng.uniform(size=(n, n)) > 0.1).astype(np.float32)
        out.append(Snapshot(10**9 * (100 + i) // 2, 0.1 * i, 0.0, 0.25, n, n, layers))
    return out


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def bench_snapshots(predictor: MapPredictor, snaps: list[Snapshot], rounds: int
                    ) -> dict[str, Any]:
    wall, cpu = [], []
    for _ in range(rounds):
        t0, c0 = time.perf_counter(), time.process_time()
        for s in snaps:
            predict_snapshot(predictor, s, 0.3, [0.5, 0.1], WHEELS)
        wall.append((time.perf_counter() - t0) / len(snaps) * 1e3)
        cpu.append((time.process_time() - c0) / len(snaps) * 1e3)
    return {"cells": snaps[0].rows * snaps[0].cols, "snapshots": len(snaps), "rounds": rounds,
            "wall_ms_median": round(statistics.median(wall), 3),
            "wall_ms_best": round(min(wall), 3), "cpu_ms_median": round(statistics.median(cpu), 3)}


def extraction(folder: Path, snaps: list[Snapshot]) -> Path:
    store = SnapshotStore([*BASE_LAYERS, *FEATS])
    for s in snaps:
        store.add(s)
    write_table(store.table(), folder / "gridmaps.parquet", "gridmaps",
                extra_fields=[(f, "list<float32>") for f in FEATS])
    n = len(snaps) * 5
    cols: dict[str, Any] = {f.name: pa.array(np.zeros(n), f.type) if not pa.types.is_boolean(
        f.type) else pa.array(np.zeros(n, bool)) for f in arrow_schema("states")}
    cols["stamp"] = pa.array((np.arange(n) * 1e8 + 50e9).astype(np.int64))
    cols["vx"] = pa.array(np.full(n, 0.5))
    write_table(pa.table(cols), folder / "states.parquet", "states")
    return folder


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--snapshots", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "predict_map.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    res: dict[str, Any] = {
        "command": " ".join(["python", "-m", "bench.bench_predict_map", *sys.argv[1:]]),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "torch_threads": 1, "load_before": load()}
    with tempfile.TemporaryDirectory() as tmp:
        ck = checkpoint(Path(tmp) / "ck")
        predictor = MapPredictor(load_stage(ck))
        demo = snapshots(args.snapshots, 12)
        res["predict_snapshot_12x12"] = bench_snapshots(predictor, demo, args.rounds)
        res["predict_snapshot_32x32"] = bench_snapshots(
            predictor, snapshots(max(1, args.snapshots // 4), 32), args.rounds)
        ex = extraction(Path(tmp) / "ex", demo)
        cfg = TractionMapConfig(pictures=0)
        t0, c0 = time.perf_counter(), time.process_time()
        out = predict_map(ck, ex, Path(tmp) / "map", cfg)
        res["predict_map_12x12"] = {
            "snapshots": out.snapshots,
            "wall_ms_per_snapshot": round((time.perf_counter() - t0) / out.snapshots * 1e3, 3),
            "cpu_ms_per_snapshot": round((time.process_time() - c0) / out.snapshots * 1e3, 3),
            "prediction_ms_per_snapshot": round(out.seconds_per_snapshot * 1e3, 3),
            "parquet_bytes": out.parquet.stat().st_size, "mcap_bytes": out.mcap.stat().st_size}
        s = demo[len(demo) // 2]
        s.layers.update(predict_snapshot(predictor, s, 0.3, [0.5, 0.1], WHEELS))
        t0 = time.perf_counter()
        draw_traction_map(s, Path(tmp) / "p.png", (s.center_x, s.center_y, 0.3), WHEELS, 1.5,
                          {"vx": 0.5}, 1.0)
        res["picture_s"] = round(time.perf_counter() - t0, 3)
    res["load_after"] = load()
    print(json.dumps(res, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()
