"""Drawing a gridmaps snapshot (``ctl-data show-map``): every layer side by side, with the robot.

Kept apart from :mod:`ctl_data.maps.snapshots` so the data model carries no plotting and no
command-line glue (matplotlib is imported only when a map is drawn).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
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


@dataclass(frozen=True)
class LayerStyle:
    """How one layer is drawn: its colour-bar label with units, colormap and value range
    (None: the data's own)."""

    label: str
    cmap: str = "viridis"
    vmin: float | None = None
    vmax: float | None = None
    ticks: tuple[tuple[float, str], ...] = ()  # named values on the colour bar (flags)


#: Gridmaps layers (units: ``schemas/gridmaps.json``). No colormap ends in the empty cells'
#: look (a hatched grey, :func:`draw_layer`), so a wall's top (elevation's highest values) stays
#: visible: the old ``terrain`` colormap ended in white.
GRID_STYLES = {
    "elevation": LayerStyle("elevation (m, odometry frame)", "viridis"),
    "variance": LayerStyle("height variance (m$^2$)", "plasma"),
    "is_valid": LayerStyle("observed, variance below max", "RdYlGn", 0.0, 1.0,
                           ((0.0, "no"), (1.0, "yes"))),
    "geo_trav": LayerStyle("geometric traversability (0..1)", "RdYlGn", 0.0, 1.0),
}
EMPTY_FACE, EMPTY_EDGE = "#e6e6e6", "#8c8c8c"


def layer_style(name: str) -> LayerStyle:
    """The style of a gridmaps layer; a visual latent ``feat_i`` has no unit."""
    if name in GRID_STYLES:
        return GRID_STYLES[name]
    return LayerStyle(f"{name} (visual latent, no unit)" if name.startswith("feat_") else name,
                      "cividis")


def draw_layer(fig: Any, ax: Any, data: np.ndarray, extent: tuple[float, float, float, float],
               style: LayerStyle, title: str) -> None:
    """One layer on ``ax`` with its colour bar; empty cells (NaN) are hatched grey, a look no
    value of any colormap has."""
    import matplotlib
    from matplotlib.patches import Rectangle

    # empty cells transparent: the hatched patch below shows through
    cmap = matplotlib.colormaps[style.cmap].with_extremes(bad=(0.0, 0.0, 0.0, 0.0))
    x0, x1, y0, y1 = extent
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor=EMPTY_FACE,
                           edgecolor=EMPTY_EDGE, hatch="///", lw=0.0, zorder=0))
    values = np.ma.masked_invalid(data)
    vmin, vmax = style.vmin, style.vmax
    if values.count() and (vmin is None or vmax is None):
        lo, hi = float(values.min()), float(values.max())
        vmin = lo if vmin is None else vmin
        vmax = (hi if hi > lo else lo + 1e-6) if vmax is None else vmax
    im = ax.imshow(values, origin="lower", extent=extent, cmap=cmap, vmin=vmin, vmax=vmax,
                   interpolation="nearest", zorder=1)
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    bar.set_label(style.label, fontsize=8)
    if style.ticks:
        bar.set_ticks([v for v, _ in style.ticks], labels=[t for _, t in style.ticks])
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def empty_legend(fig: Any, what: str = "empty: never observed") -> None:
    """A figure legend for the hatched empty cells."""
    from matplotlib.patches import Patch

    fig.legend(handles=[Patch(facecolor=EMPTY_FACE, edgecolor=EMPTY_EDGE, hatch="///",
                              label=what)], loc="lower right", fontsize=8, frameon=False)


def snapshot_extent(snap: Snapshot) -> tuple[float, float, float, float]:
    """x0, x1, y0, y1 of a snapshot's cells (m, odometry frame)."""
    half_x = snap.cols * snap.resolution / 2
    half_y = snap.rows * snap.resolution / 2
    return (snap.center_x - half_x, snap.center_x + half_x,
            snap.center_y - half_y, snap.center_y + half_y)


def draw_robot(ax: Any, snap: Snapshot, pose: tuple[float, float, float] | None,
               wheel_offsets: Sequence[tuple[float, float]]) -> None:
    """The robot's footprint, wheels and heading (or the snapshot's centre without a pose)."""
    if pose is None:
        ax.plot([snap.center_x], [snap.center_y], "+", color="red", ms=8, zorder=3)
        return
    px, py, yaw = pose
    w = wheel_points(px, py, yaw, wheel_offsets)
    ax.plot(w[[0, 1, 3, 2, 0], 0], w[[0, 1, 3, 2, 0], 1], "-", color="cyan", lw=1, zorder=3)
    ax.plot(w[:, 0], w[:, 1], "o", color="cyan", ms=4, mec="k", zorder=3)
    ax.arrow(px, py, 0.3 * np.cos(yaw), 0.3 * np.sin(yaw), color="red", head_width=0.06,
             length_includes_head=True, zorder=3)
    ax.plot([px], [py], "+", color="red", ms=8, zorder=3)


def render(snap: Snapshot, out: Any, pose: tuple[float, float, float] | None,
           wheel_offsets: Sequence[tuple[float, float]], title: str = "") -> None:
    """Write a PNG of every layer side by side (units and a colour bar each, empty cells
    hatched), with the robot (and its wheels if ``pose``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(snap.layers)
    ncol = min(4, len(names))
    nrow = -(-len(names) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.6 * ncol, 3.3 * nrow + 0.7), squeeze=False)
    for ax in axes.ravel()[len(names):]:
        ax.set_axis_off()
    extent = snapshot_extent(snap)
    for ax, name in zip(axes.ravel(), names, strict=False):
        draw_layer(fig, ax, snap.layers[name], extent, layer_style(name), name)
        draw_robot(ax, snap, pose, wheel_offsets)
    fig.suptitle(title or f"snapshot at {snap.stamp / 1e9:.3f} s, centre "
                 f"({snap.center_x:.2f}, {snap.center_y:.2f}) m, {snap.resolution} m cells")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    empty_legend(fig)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def parse_stamp(text: str, first_ns: int) -> int:
    """A stamp given as seconds (``12.5``), nanoseconds (an integer above 1e10: no clock in
    seconds is that large) or ``+S`` seconds after ``first_ns`` (the bag's start)."""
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
                          f"after the bag's start") from None


def bag_start(out_dir: Path, stamps: Sequence[int]) -> tuple[int, str]:
    """The start of the extraction's bag (ns) and what it is: the bag's first message where
    the bag named by ``manifest.json`` is readable, else the earliest of ``stamps`` and of
    ``states.parquet``'s stamps (the first odometry state: the bag's start as the extraction
    saw it)."""
    import pyarrow.parquet as pq

    from ctl_data.bags.reader import bag_info
    from ctl_data.errors import CtlError

    manifest = out_dir / "manifest.json"
    try:
        bag = json.loads(manifest.read_text()).get("bag") if manifest.exists() else None
    except (OSError, json.JSONDecodeError, AttributeError):
        bag = None
    if isinstance(bag, str) and Path(bag).exists():
        try:
            return int(bag_info(bag).start_ns), "the bag's first message"
        except CtlError:
            pass
    first = [int(min(stamps))] if len(stamps) else []
    states = out_dir / "states.parquet"
    if states.exists():
        try:
            st = pq.read_table(states, columns=["stamp"]).column("stamp").to_numpy()
            first += [int(st.min())] if len(st) else []
        except (OSError, pa.ArrowInvalid, KeyError):
            pass
    if not first:
        raise SchemaError(f"{out_dir}: no snapshots or states to take the bag's start from")
    return min(first), "the extraction's first state or snapshot"


def check_in_range(text: str, stamp_ns: int, stamps: np.ndarray, start_ns: int,
                   what: str = "snapshots") -> None:
    """Refuse a ``--stamp`` farther than one snapshot interval outside the first .. last
    stamp (one snapshot: 1 s): ConfigError naming the range, in seconds after the start."""
    first, last = int(stamps.min()), int(stamps.max())
    gaps = np.diff(np.sort(np.asarray(stamps, dtype=np.float64)))
    tol = int(np.median(gaps).item()) if len(gaps) else 10**9
    if first - tol <= stamp_ns <= last + tol:
        return
    raise ConfigError(f"--stamp {text!r}: {(stamp_ns - start_ns) / 1e9:+.1f} s after the bag's "
                      f"start is outside its {what} ({(first - start_ns) / 1e9:+.1f} .. "
                      f"{(last - start_ns) / 1e9:+.1f} s, stamps {first / 1e9:.3f} .. "
                      f"{last / 1e9:.3f} s)")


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


@dataclass
class ShownMap:
    """What ``show-map`` drew: the snapshot, whether with the wheels (a state near it), and its
    time after the bag's start (s)."""

    snapshot: Snapshot
    wheels: bool
    after_start_s: float


def show_map(out_dir: Path, stamp: str, png: Path, pipeline: str | None = None,
             overrides: Sequence[str] = ()) -> ShownMap:
    """Render the snapshot of ``out_dir/gridmaps.parquet`` nearest ``stamp`` to ``png``.

    The robot geometry comes from ``--pipeline`` when given, else from the pipeline stored in
    ``out_dir/manifest.json``, else the default pipeline. The pose (for the wheels) is the state
    of ``out_dir/states.parquet`` nearest the snapshot; without it only the centre is drawn.

    Args:
        out_dir: an extraction folder with ``gridmaps.parquet``.
        stamp: seconds (``12.5``), nanoseconds, or ``+S`` seconds after the bag's start
            (:func:`parse_stamp`, :func:`bag_start`); within one snapshot interval of the
            first .. last snapshot.
        png: the picture to write.
        pipeline: the pipeline whose robot geometry is drawn (None: the stored one).
        overrides: ``--set`` overrides of that pipeline.

    Returns:
        The snapshot, whether the wheels were drawn and its time after the bag's start.

    Raises:
        StageError: ``out_dir`` has no gridmaps.
        ConfigError: the stored pipeline cannot be read, the stamp is not a stamp, or it is
            outside the bag's snapshots.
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
    stamps = table.column("stamp").to_numpy().astype(np.int64)
    start, _ = bag_start(out_dir, stamps.tolist())
    want = parse_stamp(stamp, start)
    check_in_range(stamp, want, stamps, start)
    i = nearest_row(table, want)
    snap = Snapshot.from_row(table.slice(i, 1))
    pose = robot_pose_at(out_dir / "states.parquet", snap.stamp)
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    title = (f"snapshot {i + 1} of {len(stamps)}: {(snap.stamp - start) / 1e9:+.1f} s after the "
             f"bag's start (stamp {snap.stamp / 1e9:.3f} s), centre ({snap.center_x:.2f}, "
             f"{snap.center_y:.2f}) m, {snap.resolution} m cells")
    render(snap, png, pose, cfg.robot.wheel_offsets, title)
    return ShownMap(snap, pose is not None, (snap.stamp - start) / 1e9)
