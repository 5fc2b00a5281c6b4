"""Local terrain snapshots (method.md section 2): square submaps of every map layer, stored at 2 Hz.

Layout of one snapshot (one row of ``gridmaps.parquet``, schema ``ctl_data/schemas/gridmaps.json``)
    ``rows = cols = round(snapshots.size / elevation.resolution)`` (3.0 m / 0.25 m = 12). Each
    layer is a flat ``list<float32>`` of ``rows * cols`` values, row-major (index
    ``r * cols + c``). x grows with the column, y with the row (odometry frame): cell ``(r, c)`` is
    centred at ``(center_x + (c - (cols - 1) / 2) res, center_y + (r - (rows - 1) / 2) res)`` and
    covers ``res`` around it.

Centre snapping
    Snapshot cells are the elevation map's own cells (no resampling). The centre is the point of
    the map lattice nearest the robot's (x, y) that makes that true: with an even number of cells
    (the default 12) the nearest cell corner ``(round(x / res) res, round(y / res) res)``, with an
    odd number the centre of the cell the robot is in. So the robot is within res / 2 of the
    centre in x and y; ``center_x`` and ``center_y`` store the exact centre used.

Layers
    ``elevation`` (m, NaN never observed), ``variance`` (m^2, NaN never observed), ``is_valid``
    (1.0 / 0.0: observed and variance < elevation.max_variance), ``geo_trav`` ([0, 1], NaN where not
    valid; see :mod:`ctl_data.maps.elevation`), then ``feat_0 .. feat_{p-1}`` (visual latents, NaN
    where no camera pixel ever fell; only when the visual stage ran).

Reading: :func:`lookup` gives the values of a layer at map coordinates, and
:func:`nearest_row` finds the snapshot nearest a stamp; :mod:`ctl_data.maps.render` draws one
(``ctl-data show-map``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from ctl_data.arrow_arrays import arrow_array
from ctl_data.errors import SchemaError, StageError
from ctl_data.tables import SpilledTable

BASE_LAYERS = ("elevation", "variance", "is_valid", "geo_trav")
META_COLUMNS = ("stamp", "center_x", "center_y", "resolution", "rows", "cols")


def feature_layers(p: int) -> list[str]:
    """Names of the visual latent layers: feat_0 .. feat_{p-1}."""
    return [f"feat_{i}" for i in range(p)]


def submap_cells(size: float, resolution: float) -> int:
    """Cells per side of a snapshot: round(size / resolution), at least 1."""
    return max(1, int(round(size / resolution)))


@dataclass
class Snapshot:
    """One snapshot as numpy arrays: ``layers[name]`` is (rows, cols) float32."""

    stamp: int
    center_x: float
    center_y: float
    resolution: float
    rows: int
    cols: int
    layers: dict[str, np.ndarray] = field(default_factory=dict)

    @classmethod
    def from_row(cls, row: Any) -> Snapshot:
        """From a gridmaps row: a dict (``table.to_pylist()[i]``), a pyarrow StructScalar, or a
        one-row pyarrow Table / RecordBatch. A Snapshot is returned as is."""
        if isinstance(row, Snapshot):
            return row
        if isinstance(row, (pa.Table, pa.RecordBatch)):
            if row.num_rows != 1:
                raise SchemaError(f"gridmaps lookup: expected one row, got {row.num_rows}")
            row = row.to_pylist()[0]
        elif isinstance(row, pa.StructScalar):
            row = row.as_py()
        if not isinstance(row, Mapping):
            raise SchemaError(f"gridmaps lookup: cannot read a snapshot from {type(row).__name__}")
        missing = [k for k in META_COLUMNS if k not in row]
        if missing:
            raise SchemaError(f"gridmaps row lacks column(s) {missing}")
        rows, cols = int(row["rows"]), int(row["cols"])
        layers = {}
        for name, val in row.items():
            if name in META_COLUMNS or val is None:
                continue
            arr = np.asarray(val, dtype=np.float32)
            if arr.size != rows * cols:
                raise SchemaError(f"gridmaps row at stamp {row['stamp']}: layer {name} has "
                                  f"{arr.size} values, expected rows*cols = {rows * cols}")
            layers[name] = arr.reshape(rows, cols)
        return cls(int(row["stamp"]), float(row["center_x"]), float(row["center_y"]),
                   float(row["resolution"]), rows, cols, layers)

    def cell_index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row, col, inside) of map points; row/col are clipped where not inside."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        c = np.floor((x - self.center_x) / self.resolution + self.cols / 2).astype(np.int64)
        r = np.floor((y - self.center_y) / self.resolution + self.rows / 2).astype(np.int64)
        inside = (c >= 0) & (c < self.cols) & (r >= 0) & (r < self.rows)
        return np.clip(r, 0, self.rows - 1), np.clip(c, 0, self.cols - 1), inside

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) arrays of the x and y of each cell centre."""
        xs = self.center_x + (np.arange(self.cols) - (self.cols - 1) / 2) * self.resolution
        ys = self.center_y + (np.arange(self.rows) - (self.rows - 1) / 2) * self.resolution
        return np.meshgrid(xs, ys)

    def lookup(self, layer: str, x: Any, y: Any) -> np.ndarray:
        """See :func:`lookup`."""
        if layer not in self.layers:
            raise SchemaError(f"gridmaps snapshot at stamp {self.stamp}: no layer {layer!r} "
                              f"(layers: {', '.join(self.layers)})")
        r, c, inside = self.cell_index(x, y)
        vals = self.layers[layer][r, c]
        outside = 0.0 if layer == "is_valid" else np.nan
        out: np.ndarray = np.where(inside, vals, np.float32(outside)).astype(np.float32)
        return out


def lookup(row: Any, layer: str, x: Any, y: Any) -> np.ndarray:
    """Values of ``layer`` at odometry-frame points (x, y) of one snapshot, vectorised.

    ``row`` is a gridmaps row (dict from ``table.to_pylist()``, pyarrow StructScalar, one-row
    Table) or a :class:`Snapshot` (parse once with ``Snapshot.from_row`` when looking up many
    times). ``x`` and ``y`` are scalars or arrays of the same shape; the result has that shape,
    float32. Nearest cell (no interpolation): a point takes the value of the cell it falls in,
    cell ``(r, c)`` covering ``[center + (c - cols/2) res, center + (c + 1 - cols/2) res)`` in x
    (same for y with rows). Outside the snapshot: NaN, except ``is_valid`` which is 0.0 there.
    Inside, ``elevation``/``geo_trav``/``feat_*`` may be NaN too: check ``is_valid`` (1.0 / 0.0).
    Unknown layer: SchemaError naming the layers there are.
    """
    return Snapshot.from_row(row).lookup(layer, x, y)


def nearest_row(table: pa.Table, stamp_ns: int) -> int:
    """Index of the snapshot whose stamp is nearest ``stamp_ns`` (SchemaError if none)."""
    if table.num_rows == 0:
        raise SchemaError("gridmaps table has no snapshots")
    stamps = table.column("stamp").to_numpy()
    return int(np.argmin(np.abs(stamps.astype(np.int64) - np.int64(stamp_ns))))


#: Most bytes of layer values the snapshots of one bag may hold in memory (they are kept until
#: the table is written, which copies them once more): 4 GB is 19 hours at the defaults
#: (2 Hz, 12 x 12 cells, 7 layers).
MAX_SNAPSHOT_BYTES = 4_000_000_000
#: Snapshots per row group of gridmaps.parquet when extraction spills them (SnapshotStore):
#: 1024 is 512 s at 2 Hz, 2.4 MB of geometric layers; a shorter bag's file is one row group,
#: as before.
SPILL_ROWS = 1024


class SnapshotStore:
    """Snapshots kept in memory until the table is built (small: 12 x 12 cells x layers).

    With ``spill_rows`` (extraction: :data:`SPILL_ROWS`), every ``spill_rows`` snapshots whose
    layers are final go to a :class:`~ctl_data.tables.SpilledTable` as one row group, so an
    hour-long bag holds one row group in memory, not 7,200 snapshots; :meth:`result` is then
    that spilled table (the same rows; its file has a row group per ``spill_rows``). A
    snapshot's layers are final once the mapper says so (:meth:`filled`: at once without
    feature layers, after its feature crop is replayed with them)."""

    def __init__(self, layer_names: Sequence[str], max_bytes: int = MAX_SNAPSHOT_BYTES,
                 spill_rows: int | None = None) -> None:
        self.layer_names = list(layer_names)
        self.items: list[Snapshot] = []
        self.max_bytes = max_bytes
        self.nbytes = 0
        self.spill_rows = spill_rows
        self.ready = 0  # the first `ready` items are final (filled)
        self.spilled: SpilledTable | None = None

    def __len__(self) -> int:
        return len(self.items) + (self.spilled.num_rows if self.spilled is not None else 0)

    def add(self, snap: Snapshot) -> None:
        missing = [n for n in self.layer_names if n not in snap.layers]
        if missing:
            raise SchemaError(f"snapshot at stamp {snap.stamp} lacks layer(s) {missing}")
        size = snap.rows * snap.cols * len(self.layer_names) * 4
        if self.nbytes + size > self.max_bytes:
            raise StageError(
                f"snapshot at stamp {snap.stamp}: {len(self.items) + 1} snapshots of "
                f"{snap.rows} x {snap.cols} cells x {len(self.layer_names)} layers would hold "
                f"more than {self.max_bytes / 1e9:g} GB until the table is written; lower "
                "snapshots.rate_hz or snapshots.size, or split the bag")
        self.nbytes += size
        self.items.append(snap)

    def filled(self, snap: Snapshot) -> None:
        """``snap`` (the oldest stored one not final yet, else nothing happens) is final; with
        ``spill_rows``, a full row group of final snapshots is spilled."""
        if self.ready < len(self.items) and self.items[self.ready] is snap:
            self.ready += 1
            if self.spill_rows is not None and self.ready >= self.spill_rows:
                self._spill(self.spill_rows)

    def _spill(self, n: int) -> None:
        if self.spilled is None:
            self.spilled = SpilledTable()
        self.spilled.append(self._table(self.items[:n]))
        for s in self.items[:n]:
            self.nbytes -= s.rows * s.cols * len(self.layer_names) * 4
        del self.items[:n]
        self.ready -= n

    def result(self) -> pa.Table | SpilledTable:
        """The gridmaps table: :meth:`table` where nothing was spilled, else the spilled table
        with the snapshots still held as its last row group (every snapshot final by now)."""
        if self.spilled is None:
            return self.table()
        if self.items:
            self.ready = len(self.items)
            self._spill(len(self.items))
        return self.spilled

    def table(self) -> pa.Table:
        """The gridmaps table of the snapshots held: META_COLUMNS, then one list<float32>
        column per layer."""
        return self._table(self.items)

    def _table(self, items: Sequence[Snapshot]) -> pa.Table:
        cols: dict[str, pa.Array] = {
            "stamp": arrow_array([s.stamp for s in items], pa.int64()),
            "center_x": arrow_array([s.center_x for s in items], pa.float64()),
            "center_y": arrow_array([s.center_y for s in items], pa.float64()),
            "resolution": arrow_array([s.resolution for s in items], pa.float64()),
            "rows": arrow_array([s.rows for s in items], pa.int32()),
            "cols": arrow_array([s.cols for s in items], pa.int32()),
        }
        sizes = np.array([s.rows * s.cols for s in items], dtype=np.int64)
        offsets = arrow_array(np.r_[0, np.cumsum(sizes)].astype(np.int32), pa.int32())
        for name in self.layer_names:
            flat = (np.concatenate([s.layers[name].reshape(-1) for s in items]).astype(np.float32)
                    if items else np.zeros(0, np.float32))
            cols[name] = pa.ListArray.from_arrays(offsets, arrow_array(flat, pa.float32()))
        return pa.table(cols)
