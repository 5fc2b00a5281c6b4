"""``ctl-train predict-map CKPT EXTRACTION_DIR --out DIR``: the traction map of every snapshot.

Reads an extraction's ``gridmaps.parquet`` (and ``states.parquet`` for the robot's own heading
and velocities at each snapshot, unless options set all three), predicts every snapshot's map
(:func:`~ctl_data.traction_map.layers.predict_snapshot`) and writes into ``DIR``:

- ``tractionmaps.parquet`` (schema ``schemas/tractionmaps.json``): the gridmaps layout and
  layers plus the prediction layers, and the heading and inputs each map was predicted for;
- ``tractionmaps.mcap``: the maps as ``foxglove.Grid`` messages (:mod:`~ctl_data.traction_map.
  grid_mcap`), to open in Foxglove together with the bag;
- ``figures/traction_map_NNN.png``: a few snapshots drawn (:mod:`~ctl_data.traction_map.
  figures`).

Nothing is written before every input is checked; an existing output is refused unless
``overwrite``. Labels are not needed: a real or simulated extraction, with or without samples.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import torch

from ctl_data.errors import CheckpointError, OutputError, SchemaError, StageError
from ctl_data.layout import LABEL_COLUMNS
from ctl_data.maps.render import bag_start, extraction_pipeline, read_gridmaps
from ctl_data.maps.snapshots import META_COLUMNS, Snapshot, SnapshotStore
from ctl_data.tables import read_table, write_table
from ctl_data.traction_map.config import TractionMapConfig
from ctl_data.traction_map.grid_mcap import grid_layers, grid_message, write_grid_mcap
from ctl_data.traction_map.layers import PREDICTION_LAYERS, predict_snapshot
from ctl_data.traction_map.predictor import MapPredictor

log = logging.getLogger(__name__)

PARQUET, MCAP, FIGURES = "tractionmaps.parquet", "tractionmaps.mcap", "figures"
#: The state inputs a traction map can be predicted for (columns of the states table).
INPUTS = ("vx", "wz", "v_cmd", "w_cmd")
#: The per-row (not per-cell) columns of a traction map besides the snapshot's.
ROW_COLUMNS = ("yaw", *INPUTS, "state_stamp")


@dataclass
class MapInputs:
    """Per snapshot: the heading and state inputs used, the state they came from."""

    yaw: list[float] = field(default_factory=list)
    values: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in INPUTS})
    state_stamp: list[int | None] = field(default_factory=list)
    pose: list[tuple[float, float, float] | None] = field(default_factory=list)


@dataclass
class PredictMapResult:
    """What ``predict-map`` wrote and how long its predictions took."""

    out: Path
    parquet: Path
    mcap: Path
    pictures: list[Path]
    snapshots: int
    skipped: int
    tau: float
    seconds_per_snapshot: float


def _states(out_dir: Path, cfg: TractionMapConfig) -> pa.Table | None:
    path = out_dir / "states.parquet"
    if not cfg.needs_states():
        return None
    if not path.exists():
        raise StageError(f"{out_dir}: no states.parquet for the robot's own heading and "
                         "velocities; run `ctl-data extract` with the traction stage, or give "
                         "--speed, --yaw-rate and --heading")
    return read_table(path, "states")


def snapshot_inputs(stamps: np.ndarray, states: pa.Table | None, cfg: TractionMapConfig
                    ) -> tuple[MapInputs, np.ndarray]:
    """The heading and inputs of each snapshot (the state nearest it, or the options), and a
    mask of the snapshots that have them (a state within ``max_state_gap``)."""
    n = len(stamps)
    if states is not None and states.num_rows:
        st = np.asarray(states.column("stamp").to_numpy(), np.int64)
        order = np.argsort(st, kind="stable")
        st = st[order]
        pos = np.clip(np.searchsorted(st, stamps), 1, max(1, len(st) - 1))
        prev = np.clip(pos - 1, 0, len(st) - 1)
        nxt = np.clip(pos, 0, len(st) - 1)
        take = np.where(np.abs(st[nxt] - stamps) < np.abs(stamps - st[prev]), nxt, prev)
        near = np.abs(st[take] - stamps) <= cfg.max_state_gap * 1e9
        rows = order[take]
        col = {k: np.asarray(states.column(k).to_numpy(), np.float64)
               for k in ("x", "y", "yaw", *INPUTS)}
    elif states is not None:
        near, rows, col = np.zeros(n, bool), np.zeros(n, np.int64), {}
    else:
        near, rows, col = np.ones(n, bool), np.zeros(n, np.int64), {}
    set_by = {"vx": cfg.speed, "v_cmd": cfg.speed, "wz": cfg.yaw_rate, "w_cmd": cfg.yaw_rate}
    inp = MapInputs()
    for i in range(n):
        if not near[i]:
            continue
        j = int(rows[i])
        inp.yaw.append(cfg.heading if cfg.heading is not None else float(col["yaw"][j]))
        for k in INPUTS:
            given = set_by[k]
            inp.values[k].append(float(given) if given is not None else float(col[k][j]))
        inp.state_stamp.append(int(states.column("stamp")[j].as_py())
                               if states is not None else None)
        inp.pose.append((float(col["x"][j]), float(col["y"][j]), inp.yaw[-1])
                        if states is not None else None)
    return inp, near


def _check_outputs(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out}: exists and is not a folder")
    there = [p for p in (out / PARQUET, out / MCAP) if p.exists()]
    if there and not overwrite:
        raise OutputError(f"{there[0]}: already exists (use --overwrite to replace it)")


def _check_model(predictor: MapPredictor, ck_folder: Path, grids: pa.Table,
                 grid_path: Path) -> None:
    if predictor.label_columns != LABEL_COLUMNS:
        raise CheckpointError(f"{ck_folder}: predicts {', '.join(predictor.label_columns)}; a "
                              f"traction map needs {', '.join(LABEL_COLUMNS)}")
    unknown = [c for c in predictor.v_columns if c not in INPUTS]
    if unknown:
        raise CheckpointError(f"{ck_folder}: state input(s) {', '.join(unknown)} are not "
                              f"columns a traction map can set (it can: {', '.join(INPUTS)})")
    missing = [n for n in [*predictor.layers, "is_valid"] if n not in grids.column_names]
    if missing:
        have = [c for c in grids.column_names if c not in META_COLUMNS]
        raise CheckpointError(f"{grid_path}: has no layer(s) {', '.join(missing)} that "
                              f"{ck_folder} reads (it has: {', '.join(have)})")


def predict_map(checkpoint: Path, extraction: Path, out: Path, cfg: TractionMapConfig,
                overwrite: bool = False, pipeline: str | None = None) -> PredictMapResult:
    """Predict and write the traction maps of ``extraction`` (module docstring).

    Raises:
        CheckpointError: the checkpoint cannot be read, does not predict xi_x and xi_z, reads a
            layer the gridmaps lack or a state input a map cannot set.
        StageError: no gridmaps, or no states where they are needed, or no snapshot with a
            state near it.
        OutputError: an output exists (without ``overwrite``), or ``out`` is a file.
    """
    from ctl_data.train.checkpoints import load_stage

    extraction, out = Path(extraction), Path(out)
    _check_outputs(out, overwrite)
    ck = load_stage(checkpoint)
    predictor = MapPredictor(ck)
    if cfg.tau is not None:
        predictor.tau = float(cfg.tau)
    grids = read_gridmaps(extraction)
    _check_model(predictor, ck.folder, grids, extraction / "gridmaps.parquet")
    pcfg = extraction_pipeline(extraction, pipeline)
    offsets = pcfg.robot.wheel_offsets
    stamps = np.asarray(grids.column("stamp").to_numpy(), np.int64)
    inp, near = snapshot_inputs(stamps, _states(extraction, cfg), cfg)
    skipped = int((~near).sum())
    if not near.any():
        raise StageError(f"{extraction}: no snapshot has a state within {cfg.max_state_gap:g} s "
                         "of it (states.parquet); give --speed, --yaw-rate and --heading")
    start, start_what = bag_start(extraction, stamps.tolist())
    base_layers = [c for c in grids.column_names if c not in META_COLUMNS]
    store = SnapshotStore([*base_layers, *PREDICTION_LAYERS])
    v_index = [INPUTS.index(c) for c in predictor.v_columns]
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.torch_threads)
    try:
        t0 = time.perf_counter()
        for k, i in enumerate(np.flatnonzero(near)):
            snap = Snapshot.from_row(grids.slice(int(i), 1))
            v_all = [inp.values[c][k] for c in INPUTS]
            pred = predict_snapshot(predictor, snap, inp.yaw[k], [v_all[j] for j in v_index],
                                    offsets)
            snap.layers.update(pred)
            store.add(snap)
        seconds = (time.perf_counter() - t0) / max(1, len(store))
    finally:
        torch.set_num_threads(threads)
    table = store.table()
    for name in ROW_COLUMNS[:-1]:
        vals = inp.yaw if name == "yaw" else inp.values[name]
        table = table.append_column(name, pa.array(vals, pa.float64()))
    table = table.append_column("state_stamp", pa.array(inp.state_stamp, pa.int64()))
    feats = [(c, "list<float32>") for c in base_layers if c.startswith("feat_")]
    meta: dict[str, Any] = {
        "checkpoint": str(ck.folder), "tau": predictor.tau, "v_columns": predictor.v_columns,
        "phi_layers": predictor.layers, "extraction": str(extraction),
        "inputs": {"speed": cfg.speed, "yaw_rate": cfg.yaw_rate, "heading": cfg.heading,
                   "from_states": cfg.needs_states()},
        "skipped": skipped, "bag_start_ns": start, "bag_start": start_what,
        "wheel_offsets": [list(o) for o in offsets]}
    out.mkdir(parents=True, exist_ok=True)
    parquet = write_table(table, out / PARQUET, "tractionmaps", meta, extra_fields=feats)
    shown = grid_layers([*base_layers, *PREDICTION_LAYERS])
    frame = pcfg.frames.odom
    mcap = out / MCAP
    write_grid_mcap(mcap, ((s.stamp, grid_message(s.stamp, frame, (s.center_x, s.center_y),
                                                  s.resolution, s.rows, s.cols,
                                                  {n: s.layers[n] for n in shown}))
                           for s in store.items), cfg.topic)
    pictures = _pictures(store.items, inp, out / FIGURES, cfg, predictor.tau, start, offsets)
    if skipped:
        log.warning("%s: %d of %d snapshot(s) have no state within %g s; skipped", extraction,
                    skipped, len(stamps), cfg.max_state_gap)
    return PredictMapResult(out, parquet, mcap, pictures, len(store), skipped, predictor.tau,
                            seconds)


def _pictures(snaps: list[Snapshot], inp: MapInputs, folder: Path, cfg: TractionMapConfig,
              tau: float, start: int, offsets: Any) -> list[Path]:
    from ctl_data.traction_map.figures import draw_traction_map

    if cfg.pictures == 0 or not snaps:
        return []
    # evenly over the snapshots with at least half the most predicted cells of any (the first
    # snapshots of a drive are mostly unobserved)
    filled = np.array([np.isfinite(s.layers["mu_x"]).sum() for s in snaps])
    full = np.flatnonzero(filled >= 0.5 * filled.max()) if filled.max() else np.arange(len(snaps))
    picks = sorted({int(full[int(round(x))])
                    for x in np.linspace(0, len(full) - 1, cfg.pictures)})
    paths = []
    for k in picks:
        path = folder / f"traction_map_{k:03d}.png"
        inputs = {"heading": inp.yaw[k], **{c: inp.values[c][k] for c in INPUTS}}
        draw_traction_map(snaps[k], path, inp.pose[k], offsets, tau, inputs,
                          (snaps[k].stamp - start) / 1e9)
        paths.append(path)
    return paths


def map_snapshot(row: dict[str, Any]) -> Snapshot:
    """One row of ``tractionmaps.parquet`` (``table.to_pylist()[i]``) as a
    :class:`~ctl_data.maps.snapshots.Snapshot` of its layers (the per-row heading and inputs
    left out)."""
    return Snapshot.from_row({k: v for k, v in row.items() if k not in ROW_COLUMNS})


def check_table(path: Path) -> pa.Table:
    """A written traction map read back against its schema (SchemaError if not one)."""
    table = read_table(path, "tractionmaps")
    missing = [n for n in PREDICTION_LAYERS if n not in table.column_names]
    if missing:
        raise SchemaError(f"{path}: lacks layer(s) {', '.join(missing)}")
    return table
