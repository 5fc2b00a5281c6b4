"""Drawing a gridmaps snapshot (``ctl-data show-map``): every layer side by side, with the robot.

Kept apart from :mod:`ctl_data.maps.snapshots` so the data model carries no plotting and no
command-line glue (matplotlib is imported only when a map is drawn).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ctl_data.contacts import wheel_positions
from ctl_data.errors import ConfigError, SchemaError, StageError
from ctl_data.maps.snapshots import Snapshot, nearest_row


def wheel_points(x: float, y: float, yaw: float,
                 offsets: Sequence[tuple[float, float]]) -> np.ndarray:
    """(4, 2) odometry-frame wheel contact points of a base pose (x, y, yaw): the contacts
    stage's :func:`~ctl_data.contacts.wheel_positions` of the one pose."""
    wx, wy = wheel_positions(np.array([x]), np.array([y]), np.array([yaw]), list(offsets))
    return np.stack([wx[0], wy[0]], 1)


def render(snap: Snapshot, out: Any, pose: tuple[float, float, float] | None,
           wheel_offsets: Sequence[tuple[float, float]], title: str = "") -> None:
    """Write a PNG of every layer side by side, with the robot (and its wheels if ``pose``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(snap.layers)
    ncol = min(4, len(names))
    nrow = -(-len(names) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.4 * ncol, 3.2 * nrow + 0.5), squeeze=False)
    for ax in axes.ravel()[len(names):]:
        ax.set_axis_off()
    half_x = snap.cols * snap.resolution / 2
    half_y = snap.rows * snap.resolution / 2
    extent = (snap.center_x - half_x, snap.center_x + half_x,
              snap.center_y - half_y, snap.center_y + half_y)
    cmaps = {"elevation": "terrain", "variance": "magma", "is_valid": "gray", "geo_trav": "RdYlGn"}
    for ax, name in zip(axes.ravel(), names, strict=False):
        data = snap.layers[name]
        lim = {"is_valid": (0, 1), "geo_trav": (0, 1)}.get(name, (None, None))
        im = ax.imshow(np.ma.masked_invalid(data), origin="lower", extent=extent,
                       cmap=cmaps.get(name, "viridis"), vmin=lim[0], vmax=lim[1],
                       interpolation="nearest")
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
        ax.set_title(name)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        if pose is not None:
            px, py, yaw = pose
            w = wheel_points(px, py, yaw, wheel_offsets)
            ax.plot(w[[0, 1, 3, 2, 0], 0], w[[0, 1, 3, 2, 0], 1], "-", color="cyan", lw=1)
            ax.plot(w[:, 0], w[:, 1], "o", color="cyan", ms=4, mec="k")
            ax.arrow(px, py, 0.3 * np.cos(yaw), 0.3 * np.sin(yaw), color="red",
                     head_width=0.06, length_includes_head=True)
            ax.plot([px], [py], "+", color="red", ms=8)
        else:
            ax.plot([snap.center_x], [snap.center_y], "+", color="red", ms=8)
    fig.suptitle(title or f"snapshot at {snap.stamp / 1e9:.3f} s, centre "
                 f"({snap.center_x:.2f}, {snap.center_y:.2f}) m, {snap.resolution} m cells")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def parse_stamp(text: str, first_ns: int) -> int:
    """A stamp given as seconds (``12.5``), nanoseconds (an integer above 1e10: no clock in
    seconds is that large) or ``+S`` seconds after ``first_ns``."""
    t = text.strip()
    try:
        if t.startswith("+"):
            return first_ns + int(round(float(t[1:]) * 1e9))
        if t.lstrip("-").isdigit() and abs(int(t)) > 10**10:
            return int(t)
        sec = float(t)
        if not abs(sec) < 1e10:
            raise ValueError(t)
        return int(round(sec * 1e9))
    except ValueError:
        raise ConfigError(f"--stamp {text!r}: expected seconds (12.5), nanoseconds, or +seconds "
                          f"after the first snapshot") from None


def robot_pose_at(states_path: Path, stamp_ns: int, max_gap_s: float = 1.0
                  ) -> tuple[float, float, float] | None:
    """(x, y, yaw) of the state nearest ``stamp_ns`` in a states.parquet, None if none is near."""
    import pyarrow.parquet as pq

    if not states_path.exists():
        return None
    try:
        t = pq.read_table(states_path, columns=["stamp", "x", "y", "yaw"])
    except (OSError, pa.ArrowInvalid, KeyError) as err:
        raise SchemaError(f"{states_path}: cannot read stamp/x/y/yaw: {err}") from err
    if t.num_rows == 0:
        return None
    stamps = t.column("stamp").to_numpy().astype(np.int64)
    i = int(np.argmin(np.abs(stamps - stamp_ns)))
    if abs(int(stamps[i]) - stamp_ns) > max_gap_s * 1e9:
        return None
    return (float(t.column("x")[i].as_py()), float(t.column("y")[i].as_py()),
            float(t.column("yaw")[i].as_py()))


def show_map(out_dir: Path, stamp: str, png: Path, pipeline: str | None = None,
             overrides: Sequence[str] = ()) -> tuple[Snapshot, bool]:
    """Render the snapshot of ``out_dir/gridmaps.parquet`` nearest ``stamp`` to ``png``.

    The robot geometry comes from ``--pipeline`` when given, else from the pipeline stored in
    ``out_dir/manifest.json``, else the default pipeline. The pose (for the wheels) is the state
    of ``out_dir/states.parquet`` nearest the snapshot; without it only the centre is drawn.

    Args:
        out_dir: an extraction folder with ``gridmaps.parquet``.
        stamp: seconds (``12.5``), nanoseconds, or ``+S`` seconds from the first snapshot
            (:func:`parse_stamp`).
        png: the picture to write.
        pipeline: the pipeline whose robot geometry is drawn (None: the stored one).
        overrides: ``--set`` overrides of that pipeline.

    Returns:
        The snapshot and whether the wheels were drawn.

    Raises:
        StageError: ``out_dir`` has no gridmaps.
        ConfigError: the stored pipeline cannot be read, or the stamp is not a stamp.
    """
    from ctl_data.pipeline_file import load_pipeline, pipeline_from_dict
    from ctl_data.tables import read_table

    out_dir = Path(out_dir)
    grid_path = out_dir / "gridmaps.parquet"
    if not grid_path.exists():
        raise StageError(f"{out_dir}: no gridmaps.parquet; run `ctl-data extract BAG --out "
                         f"{out_dir} --stages elevation,snapshots` first")
    manifest = out_dir / "manifest.json"
    if pipeline is None and manifest.exists():
        try:
            stored = json.loads(manifest.read_text()).get("pipeline")
        except (OSError, json.JSONDecodeError) as err:
            raise ConfigError(f"{manifest}: cannot read: {err}") from err
        cfg = (pipeline_from_dict(stored, overrides, source=f"{manifest} pipeline") if stored
               else load_pipeline(None, overrides))
    else:
        cfg = load_pipeline(pipeline, overrides)
    table = read_table(grid_path, "gridmaps")
    if table.num_rows == 0:
        raise SchemaError(f"{grid_path}: has no snapshots")
    first = int(table.column("stamp")[0].as_py())
    i = nearest_row(table, parse_stamp(stamp, first))
    snap = Snapshot.from_row(table.slice(i, 1))
    pose = robot_pose_at(out_dir / "states.parquet", snap.stamp)
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    render(snap, png, pose, cfg.robot.wheel_offsets)
    return snap, pose is not None
