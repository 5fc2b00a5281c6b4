"""``extract --debug-mcap``: the gridmaps and labels as an MCAP a person opens in Foxglove.

Written next to the other outputs as ``DIR/gridmaps.mcap``; open it together with the bag itself
(Foxglove merges files by time) and display in frame ``frames.odom``:

- ``/ctl/map/<layer>`` nav_msgs/OccupancyGrid, one per 2 Hz snapshot and layer. Values are
  scaled to 0..100 (``geo_trav``, ``is_valid``: x100; ``elevation``: 0..100 over the snapshot's
  own min..max; ``variance`` and ``feat_*``: 0..100 over the whole bag's range); invalid cells
  are -1 (unknown). Cell (r, c) of a snapshot is OccupancyGrid's data[r * width + c]: the grid
  layouts agree (x along columns, y along rows).
- ``/ctl/labels`` ctl_msgs/msg/TractionLabel (its definition is in the file): every column of
  the states table by name: the labels ``xi_x, xi_z`` and their variances, the filtered ones,
  the measured and commanded velocities, the command the filter followed, and the flags.
- ``/ctl/traction`` geometry_msgs/Vector3Stamped: the smoothed label (x = xi_x, y = xi_z).
- ``/ctl/traction_filtered`` geometry_msgs/Vector3Stamped: the EKF's online estimate.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ctl_data.bags.writer import McapBagWriter
from ctl_data.extract.products import FILES
from ctl_data.tables import read_table

DEBUG_FILE = "gridmaps.mcap"


def _scaled(values: np.ndarray, valid: np.ndarray, lo: float, hi: float) -> np.ndarray:
    span = hi - lo if hi > lo else 1.0
    out = np.clip(np.round((values - lo) / span * 100.0), 0, 100)
    return np.where(valid & np.isfinite(values), out, -1).astype(np.int8)


def write_debug_mcap(out_dir: Path, odom_frame: str, overwrite: bool = True) -> Path:
    """Write ``out_dir/gridmaps.mcap`` from ``gridmaps.parquet`` (and ``states.parquet`` if any)."""
    grids = read_table(out_dir / FILES["gridmaps"], "gridmaps")
    layers = [n for n in grids.column_names
              if n not in {"stamp", "center_x", "center_y", "resolution", "rows", "cols"}]
    cols = grids.to_pydict()
    ranges: dict[str, tuple[float, float]] = {}
    for layer in layers:
        if layer.startswith("feat_") or layer == "variance":
            flat = pa.compute.list_flatten(grids.column(layer)).to_numpy(zero_copy_only=False)
            flat = flat[np.isfinite(flat)]
            ranges[layer] = (float(flat.min()), float(flat.max())) if flat.size else (0.0, 1.0)
    path = out_dir / DEBUG_FILE
    with McapBagWriter(path, overwrite=overwrite) as bag:
        T = bag.types
        for layer in layers:
            bag.add_topic(f"/ctl/map/{layer}", "nav_msgs/msg/OccupancyGrid")
        for i, stamp in enumerate(cols["stamp"]):
            rows, ncols, res = int(cols["rows"][i]), int(cols["cols"][i]), cols["resolution"][i]
            valid = np.asarray(cols["is_valid"][i], dtype=float) > 0.5 if "is_valid" in cols \
                else np.ones(rows * ncols, bool)
            ox = cols["center_x"][i] - ncols / 2 * res
            oy = cols["center_y"][i] - rows / 2 * res
            header = _header(T, stamp, odom_frame)
            info = T["nav_msgs/msg/MapMetaData"](
                map_load_time=header.stamp, resolution=float(res), width=ncols, height=rows,
                origin=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=float(ox), y=float(oy), z=0.0),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))
            for layer in layers:
                v = np.asarray(cols[layer][i], dtype=float)
                if layer in ("geo_trav", "is_valid"):
                    data = _scaled(v, valid if layer == "geo_trav" else np.ones_like(valid),
                                   0.0, 1.0)
                elif layer == "elevation":
                    ok = valid & np.isfinite(v)
                    lo, hi = (float(v[ok].min()), float(v[ok].max())) if ok.any() else (0, 1)
                    data = _scaled(v, valid, lo, hi)
                else:
                    data = _scaled(v, valid, *ranges[layer])
                bag.write(f"/ctl/map/{layer}", int(stamp),
                          T["nav_msgs/msg/OccupancyGrid"](header=header, info=info, data=data))
        states_path = out_dir / FILES["traction"]
        if states_path.exists():
            st = read_table(states_path, "states").to_pydict()
            _labels(bag, st, odom_frame)
            for topic, sx, sz in (("/ctl/traction", "xi_x", "xi_z"),
                                  ("/ctl/traction_filtered", "xi_x_filt", "xi_z_filt")):
                bag.add_topic(topic, "geometry_msgs/msg/Vector3Stamped")
                for t, x, z in zip(st["stamp"], st[sx], st[sz], strict=True):
                    bag.write(topic, int(t), T["geometry_msgs/msg/Vector3Stamped"](
                        header=_header(T, t, odom_frame),
                        vector=T["geometry_msgs/msg/Vector3"](x=float(x), y=float(z), z=0.0)))
    return path


#: The labels' message: every states column by name (floats, then the flags).
LABEL_TYPE = "ctl_msgs/msg/TractionLabel"
LABEL_FLOATS = ("xi_x", "xi_z", "xi_x_var", "xi_z_var", "xi_x_filt", "xi_z_filt", "xi_x_filt_var",
                "xi_z_filt_var", "vx", "wz", "v_cmd", "w_cmd", "v_drive", "w_drive")
LABEL_FLAGS = ("observable_x", "observable_z", "saturated_x", "saturated_z", "cmd_stale",
               "cmd_held", "excluded")


def _labels(bag: McapBagWriter, st: dict[str, list[Any]], odom_frame: str) -> None:
    """``/ctl/labels``: one :data:`LABEL_TYPE` per state, the fields named as in the table."""
    floats = [c for c in LABEL_FLOATS if c in st]
    flags = [c for c in LABEL_FLAGS if c in st]
    bag.register_type(LABEL_TYPE, "std_msgs/Header header\n" + "".join(
        f"float64 {c}\n" for c in floats) + "".join(f"bool {c}\n" for c in flags))
    bag.add_topic("/ctl/labels", LABEL_TYPE)
    T = bag.types
    for i, t in enumerate(st["stamp"]):
        fields = {c: float(st[c][i]) for c in floats} | {c: bool(st[c][i]) for c in flags}
        bag.write("/ctl/labels", int(t), T[LABEL_TYPE](header=_header(T, t, odom_frame),
                                                        **fields))


def _header(T: Any, stamp_ns: int, frame: str) -> Any:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                    frame_id=frame)
