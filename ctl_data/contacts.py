"""Wheel-contact samples (method.md section 3): states x grid-map snapshots -> ``samples`` table.

Each sample pairs one traction state (time ``t``: pose, velocity, label ``xi``) with one stored
snapshot (time ``s``) and reads every configured layer (``contacts.layers``) in the snapshot's
cell under each of the four wheels. ``phi`` = 4 wheels x layers, named ``phi_<wheel>_<layer>``
in wheel order front-left, front-right, rear-left, rear-right (``fl, fr, rl, rr``). A layer
``<base>_rel`` reads the map layer ``<base>`` and keeps each wheel's value less the four wheels'
mean (:data:`ctl_data.layout.RELATIVE_SUFFIX`; ``elevation_rel``: heights relative to the
footprint, so the slope along the heading and the roll; its cells are valid where ``<base>``'s
are).

Association (``contacts.association``, ``contacts.window``):

- ``history`` (default): a snapshot at ``s`` pairs with every state with ``t`` in
  ``[s - window, s]``. This is the paper's "for each map, we project the trajectory history
  within a local window" and the released code's buffer of the last 10 s of states x the
  snapshots in it. It is also where the terrain under a wheel is best seen: the camera looks
  ahead, so a cell is observed *before* the wheel reaches it and never again once it is under
  or behind the robot; a snapshot taken at or after ``t`` therefore holds every observation of
  that cell, while one taken before ``t`` may still miss it (blind zone in front of the robot,
  fewer views fused).
- ``lookahead``: ``t`` in ``[s, s + window]`` (the map the robot had before it drove there).
- ``both``: ``|t - s| <= window``.

In practice the snapshot side (3 m) bounds the useful pairs: a state more than ~1.5 m away from
the snapshot centre has wheels outside it; such pairs are counted as ``wheel_outside``.

Drops are counted per (state, snapshot) pair, first failing reason wins, in this order:
``nan_label`` (label, its variance or a state input not finite), ``excluded`` (the states
table leaves the state out: ``traction.saturation=drop``), ``wheel_outside``,
``invalid_cell`` (``is_valid`` false or a read layer NaN), ``no_next_state`` (last state of its
segment, when ``require_next_valid``), ``next_state_invalid`` (the next state's wheels outside
or invalid in the same snapshot). ``no_snapshot`` counts *states* that have no snapshot in
their window at all. Everything is vectorised over the pairs (no Python loop over samples).

Snapshot layout (the maps contract): one row per snapshot, ``center_x, center_y, resolution,
rows, cols`` and one row-major ``list<float32>`` per layer; columns grow with x, rows with y
(odometry frame); cell ``(r, c)`` is centred at ``center + ((c, r) - (n - 1) / 2) * res``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import pyarrow as pa

from ctl_data.arrow_arrays import arrow_array, numpy_values
from ctl_data.arrow_schemas import arrow_schema
from ctl_data.config import ContactConfig, FramesConfig, RobotConfig
from ctl_data.errors import StageError
from ctl_data.layout import LABEL_COLUMNS, WHEELS, is_relative, layer_base, map_layers, phi_columns

__all__ = ["WHEELS", "ContactResult", "ContactSections", "phi_columns", "relative_to_wheels",
           "wheel_positions", "wheel_samples"]

LABELS = {
    "smoothed": ("xi_x", "xi_z", "xi_x_var", "xi_z_var"),
    "filtered": ("xi_x_filt", "xi_z_filt", "xi_x_filt_var", "xi_z_filt_var"),
}
DROP_REASONS = ("nan_label", "wheel_outside", "invalid_cell", "no_next_state",
                "next_state_invalid")
GRID_COLUMNS = ("stamp", "center_x", "center_y", "resolution", "rows", "cols", "is_valid")
NS = 1_000_000_000
#: Most (state, snapshot) pairs one bag may give: every pair takes a few hundred bytes while the
#: drops are computed (wheel positions, cells, layer values), so 20 million are a few GB. With
#: the defaults (10 Hz states, 2 Hz snapshots, 10 s window) that is 28 hours of one bag.
MAX_PAIRS = 20_000_000


class ContactSections(Protocol):
    """The config sections the contacts stage reads: a whole PipelineConfig has them, and
    extraction hands it a view of only these (so its cache key covers all it reads)."""

    @property
    def robot(self) -> RobotConfig: ...
    @property
    def frames(self) -> FramesConfig: ...
    @property
    def contacts(self) -> ContactConfig: ...


@dataclass(frozen=True)
class ContactResult:
    """The samples table, drop counts, Parquet metadata and the dynamic columns' types."""

    table: pa.Table
    stats: dict[str, Any] = field(default_factory=dict)
    metadata: dict[str, str] = field(default_factory=dict)
    extra_fields: list[tuple[str, str]] = field(default_factory=list)


def wheel_positions(x: np.ndarray, y: np.ndarray, yaw: np.ndarray,
                    offsets: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """Wheel contact points in the odometry frame, shape (n, 4) each (x, y)."""
    off = np.asarray(offsets, dtype=np.float64)  # (4, 2) base frame: x forward, y left
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    wx = x[:, None] + c * off[None, :, 0] - s * off[None, :, 1]
    wy = y[:, None] + s * off[None, :, 0] + c * off[None, :, 1]
    return wx, wy


class _Grids:
    """The snapshots' geometry as arrays and each layer's values flattened with offsets."""

    def __init__(self, grids: pa.Table, layers: list[str]) -> None:
        missing = [c for c in GRID_COLUMNS if c not in grids.column_names]
        if missing:
            raise StageError(f"gridmaps: missing column(s) {', '.join(missing)}")
        absent = [layer for layer in layers if layer_base(layer) not in grids.column_names]
        if absent:
            have = [c for c in grids.column_names if c not in GRID_COLUMNS[:6]]
            read = [f"{a} (reads {layer_base(a)})" if is_relative(a) else a for a in absent]
            raise StageError(
                f"gridmaps: no layer(s) {', '.join(read)} for contacts.layers (the maps have: "
                f"{', '.join(have)}; without a camera there are no feat_* layers: set e.g. "
                "--set contacts.layers=[geo_trav])"
            )

        def col(name: str, dtype: Any) -> np.ndarray:
            a: np.ndarray = numpy_values(grids.column(name)).astype(dtype)
            return a

        order = np.argsort(col("stamp", np.int64), kind="stable")
        self.stamp = col("stamp", np.int64)[order]
        self.cx, self.cy = col("center_x", np.float64)[order], col("center_y", np.float64)[order]
        self.res = col("resolution", np.float64)[order]
        self.rows, self.cols = col("rows", np.int64)[order], col("cols", np.int64)[order]
        self.values: dict[str, np.ndarray] = {}
        self.start = np.zeros(0, dtype=np.int64)
        for name in [*dict.fromkeys(["is_valid", *map_layers(layers)])]:
            arr = grids.column(name).combine_chunks()
            offsets = numpy_values(arr.offsets).astype(np.int64)
            lengths = np.diff(offsets)[order]
            bad = np.flatnonzero(lengths != self.rows * self.cols)
            if bad.size:
                j = bad[0]
                raise StageError(f"gridmaps: snapshot {self.stamp[j]} layer {name}: "
                                 f"{lengths[j]} values for {self.rows[j]}x{self.cols[j]} cells")
            self.values[name] = numpy_values(arr.values).astype(np.float32)
            self.start = offsets[:-1][order]  # same layout for every layer (checked above)

    def __len__(self) -> int:
        return len(self.stamp)

    def cells(self, j: np.ndarray, wx: np.ndarray, wy: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """Flat value index and inside-mask for points (p, 4) in snapshots ``j`` (p,)."""
        res = self.res[j][:, None]
        u = (wx - self.cx[j][:, None]) / res + (self.cols[j][:, None] - 1) / 2.0
        v = (wy - self.cy[j][:, None]) / res + (self.rows[j][:, None] - 1) / 2.0
        c, r = np.floor(u + 0.5).astype(np.int64), np.floor(v + 0.5).astype(np.int64)
        inside = (c >= 0) & (c < self.cols[j][:, None]) & (r >= 0) & (r < self.rows[j][:, None])
        flat = self.start[j][:, None] + np.where(inside, r * self.cols[j][:, None] + c, 0)
        return flat, inside

    def read(self, name: str, flat: np.ndarray) -> np.ndarray:
        out: np.ndarray = self.values[name][flat]
        return out


def relative_to_wheels(values: np.ndarray) -> np.ndarray:
    """Values (p, 4) under the four wheels less their mean (float64 sums, the input's dtype)."""
    v = values.astype(np.float64)
    out: np.ndarray = (v - v.mean(axis=1, keepdims=True)).astype(values.dtype)
    return out


def _pairs(t: np.ndarray, s: np.ndarray, window_ns: int, mode: str, where: str = "contacts"
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(state index, snapshot index) of every pair in the window; and per state: any pair.
    Counted before anything is allocated: more than MAX_PAIRS is a StageError."""
    lo_off, hi_off = {"history": (-window_ns, 0), "lookahead": (0, window_ns),
                      "both": (-window_ns, window_ns)}[mode]
    lo = np.searchsorted(t, s + lo_off, side="left")
    hi = np.searchsorted(t, s + hi_off, side="right")
    counts = hi - lo
    total = int(counts.sum())
    if total > MAX_PAIRS:
        raise StageError(
            f"{where}: {len(t)} states x {len(s)} snapshots give {total} pairs within "
            f"contacts.window={window_ns / NS:g} s, more than {MAX_PAIRS}; lower "
            "contacts.window, snapshots.rate_hz or traction.rate_hz, or split the bag")
    snap_idx = np.repeat(np.arange(len(s)), counts)
    first = np.repeat(lo - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    state_idx = first + np.arange(int(counts.sum()))
    cover = np.zeros(len(t) + 1, dtype=np.int64)
    np.add.at(cover, lo, 1)
    np.add.at(cover, hi, -1)
    return state_idx, snap_idx, np.cumsum(cover)[:-1] > 0


def _valid(grids: _Grids, layers: list[str], j: np.ndarray, wx: np.ndarray, wy: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """inside-all, valid-all (is_valid and finite layers), values per layer (p, 4); a relative
    layer's from its base's four values (NaN where a wheel's is)."""
    flat, inside = grids.cells(j, wx, wy)
    ok = grids.read("is_valid", flat) > 0.5
    base = {}
    for name in map_layers(layers):
        base[name] = grids.read(name, flat)
        ok &= np.isfinite(base[name])
    vals = {}
    for layer in layers:
        b = base[layer_base(layer)]
        vals[layer] = relative_to_wheels(b) if is_relative(layer) else b
    all_inside = np.asarray(inside.all(axis=1))
    return all_inside, all_inside & np.asarray((ok | ~inside).all(axis=1)), flat, vals


def wheel_samples(states: pa.Table, gridmaps: pa.Table, cfg: ContactSections,
                  bag_id: str, pipeline_hash: str) -> ContactResult:
    """Pair states with the snapshots of their window and read the layers under each wheel.

    ``pipeline_hash`` goes into every row as given: the provenance of the samples (extraction
    passes the hash it records for the product, see :mod:`ctl_data.extract.products`)."""
    cc = cfg.contacts
    layers, inputs = list(cc.layers), list(cc.state_inputs)
    label_src = LABELS[cc.label]
    need = ["stamp", "segment", "x", "y", "yaw", *inputs, *label_src,
            "observable_x", "observable_z"]
    missing = [c for c in need if c not in states.column_names]
    if missing:
        raise StageError(f"{bag_id}: states: missing column(s) {', '.join(missing)}")
    st = {c: numpy_values(states.column(c)) for c in need}
    order = np.argsort(st["stamp"].astype(np.int64), kind="stable")
    st = {c: a[order] for c, a in st.items()}
    t = st["stamp"].astype(np.int64)
    grids = _Grids(gridmaps, layers)
    n, m = len(t), len(grids)
    stats: dict[str, Any] = {"states": n, "snapshots": m, "pairs": 0, "samples": 0,
                             "no_snapshot": n, **{r: 0 for r in DROP_REASONS}}
    phi_cols = phi_columns(layers)
    wx_all, wy_all = wheel_positions(st["x"].astype(np.float64), st["y"].astype(np.float64),
                                     st["yaw"].astype(np.float64), cfg.robot.wheel_offsets)
    si, sj, covered = _pairs(t, grids.stamp, int(round(cc.window * NS)), cc.association,
                             f"{bag_id}: contacts")
    stats["pairs"] = int(si.size)
    stats["no_snapshot"] = int((~covered).sum())

    finite = np.ones(n, dtype=bool)
    for c in [*inputs, *label_src]:
        finite &= np.isfinite(st[c].astype(np.float64))
    keep = finite[si]
    stats["nan_label"] = int((~keep).sum())
    if "excluded" in states.column_names:  # traction.saturation=drop: not a label
        excluded = numpy_values(states.column("excluded"))[order].astype(bool)
        stats["excluded"] = int((keep & excluded[si]).sum())
        keep &= ~excluded[si]
    inside, valid, _, vals = _valid(grids, layers, sj, wx_all[si], wy_all[si])
    stats["wheel_outside"] = int((keep & ~inside).sum())
    keep &= inside
    stats["invalid_cell"] = int((keep & ~valid).sum())
    keep &= valid
    if cc.require_next_valid:
        seg = st["segment"].astype(np.int64)
        has_next = np.zeros(n, dtype=bool)
        has_next[:-1] = seg[1:] == seg[:-1]
        nxt = np.minimum(si + 1, n - 1)
        stats["no_next_state"] = int((keep & ~has_next[si]).sum())
        keep &= has_next[si]
        _, nvalid, _, _ = _valid(grids, layers, sj, wx_all[nxt], wy_all[nxt])
        stats["next_state_invalid"] = int((keep & ~nvalid).sum())
        keep &= nvalid
    k = np.flatnonzero(keep)
    i, j = si[k], sj[k]
    stats["samples"] = int(k.size)
    stats["states_with_samples"] = int(np.unique(i).size)

    cols: dict[str, Any] = {
        "bag_id": arrow_array([bag_id] * k.size, pa.string()),
        "stamp": t[i],
        "snapshot_stamp": grids.stamp[j],
        "segment": st["segment"][i].astype(np.int32),
        "x": st["x"][i].astype(np.float64),
        "y": st["y"][i].astype(np.float64),
        "yaw": st["yaw"][i].astype(np.float64),
    }
    wx, wy = wx_all[i], wy_all[i]
    for w, name in enumerate(WHEELS):
        cols[f"wheel_{name}_x"], cols[f"wheel_{name}_y"] = wx[:, w], wy[:, w]
    for w, name in enumerate(WHEELS):
        for layer in layers:
            cols[f"phi_{name}_{layer}"] = vals[layer][k, w].astype(np.float32)
    for c in inputs:
        cols[c] = st[c][i].astype(np.float64)
    for out, src in zip(("xi_x", "xi_z", "xi_x_var", "xi_z_var"), label_src, strict=True):
        cols[out] = st[src][i].astype(np.float64)
    cols["observable_x"] = st["observable_x"][i].astype(bool)
    cols["observable_z"] = st["observable_z"][i].astype(bool)
    cols["views"] = np.ones(k.size, np.int32)  # one (state, snapshot) pair each
    cols["pipeline_hash"] = arrow_array([pipeline_hash] * k.size, pa.string())

    extra = [(c, "float32") for c in phi_cols] + [(c, "float64") for c in inputs]
    schema = arrow_schema("samples", extra)
    table = pa.table({f.name: arrow_array(cols[f.name], f.type) for f in schema}, schema=schema)
    metadata = {
        "phi_columns": json.dumps(phi_cols),
        "v_columns": json.dumps(inputs),
        "label_columns": json.dumps(LABEL_COLUMNS),
        "layers": json.dumps(layers),
        "wheels": json.dumps(list(WHEELS)),
        "wheel_offsets": json.dumps([list(o) for o in cfg.robot.wheel_offsets]),
        "frame": cfg.frames.odom,
        "label": f"{cc.label}: " + ", ".join(label_src),
        "association": json.dumps({"mode": cc.association, "window_s": cc.window,
                                   "require_next_valid": cc.require_next_valid}),
        "contact_stats": json.dumps(stats),
    }
    return ContactResult(table, stats, metadata, extra)
