"""Rolling elevation map from point clouds (method.md section 2; after MEM,
elevation_mapping_cupy).

Frames and filters
    A cloud arrives in its sensor frame. Points closer than ``min_range`` or farther than
    ``max_range`` from the sensor are dropped, then points whose base-frame z lies outside
    ``height_band`` (the robot's own height band: overhanging branches, the robot itself).
    The rest go to the odometry frame (``odom_T_base @ base_T_sensor``). A cloud with more than
    ``voxel_min_points`` points is down-sampled with open3d's ``voxel_down_sample``
    (``voxel_size``; deterministic: same input, same output).

Grid
    A square rolling window of ``n = round(size / resolution)`` cells a side on the global lattice
    of the odometry frame: global cell ``(ix, iy) = floor((x, y) / resolution)``, centred at
    ``((ix + 0.5) res, (iy + 0.5) res)``. Array index ``[row, col]`` is global cell
    ``(iy0 + row, ix0 + col)``: x grows with the column, y with the row. Before each cloud the
    window is recentred on the robot (``ix0 = floor(x_robot / res) - n // 2``) by shifting the
    arrays by whole cells; cells that leave the window are forgotten. Per cell: height ``h``,
    variance ``s2``, ``count`` of fused points, ``last_ns`` (stamp of the last update).

Point noise
    ``r`` = distance to the sensor. ``stereo``: ``s2_p = a + b r^2``; ``lidar``: ``s2_p = a + b r``
    (``noise_a``, ``noise_b``).

Fusion (vectorised, one pass per cloud, no Python loop over points)
    1. Gate. A point in an already observed cell is an outlier when
       ``|z - h| > outlier_sigma * sqrt(s2_p + s2)`` (Mahalanobis, as MEM). A point in a cell not
       yet observed is gated the same way against the cloud's own per-cell median height (with
       the median point's variance), so a stray point cannot seed a new cell. Outliers are
       counted (``points_outliers``) and not fused.
    2. Aggregate. The inliers of one cloud in one cell become one measurement: the
       inverse-variance weighted mean ``z_c = sum(z / s2_p) / sum(1 / s2_p)`` with variance
       ``s2_c = 1 / sum(1 / s2_p)`` (points treated as independent).
    3. Update. One 1D Kalman step per touched cell: ``h <- (s2_c h + s2 z_c) / (s2 + s2_c)``,
       ``s2 <- s2 s2_c / (s2 + s2_c)``; a new cell takes ``h = z_c, s2 = s2_c``.
    This equals the per-point Kalman of MEM when there are no outliers (sequential Kalman updates
    of a constant commute). With outliers it differs only in that all points are gated against the
    height before this cloud, not against a height already moved by earlier points of the cloud.
Height change and drift
    A gate that has shrunk would reject a real change (an object moved, odometry drift) forever.
    As in MEM, when most of one cloud's points in an observed cell are outliers, the cell's
    variance grows by ``outlier_variance``: the next clouds pass the wider gate and pull the
    height with a large gain; the cell is invalid meanwhile. Optionally every observed cell's
    variance grows by ``drift_variance`` per second (off by default), so old cells lose weight.

Ground under the robot (``footprint_radius`` > 0; off by default)
    A sensor that never sees the ground (a planar laser parallel to the floor, as on a vacuum
    robot) leaves every cell the robot drives on unobserved. With ``footprint_radius = r`` each
    cloud also fuses the disc of radius ``r`` around the robot frame's origin at the robot
    frame's ``z = 0`` (REP 120's ``base_footprint`` lies on the ground) as points of variance
    ``noise_a`` on a lattice of half a cell, at the cloud's pose: the floor where the robot stood.
    They pass the same gate (a cell already holding an obstacle rejects them) and are counted
    apart (``ground_points``, ``ground_rejected``), not as ``points_kept``.

Validity
    ``is_valid = count > 0 and s2 < max_variance``.

Geometric traversability (``geo_trav`` in [0, 1], NaN where the cell is not valid)
    Over the ``w x w`` window (``geo_trav.window``, valid cells only) around each valid cell:
    ``slope`` = atan(|grad|) of the least-squares plane ``z = a x + b y + c`` (rad),
    ``step`` = max - min of the heights (m), ``roughness`` = RMS residual of the plane (m).
    With fewer than 3 valid cells, or collinear ones, slope and roughness are 0 (step only).
    Ratios ``s = slope / slope_crit``, ``t = step / step_crit``, ``q = roughness / rough_crit``;
    with weights normalised to sum 1:

        geo_trav = 0                                   if max(s, t, q) >= 1
                 = 1 - (w_s s + w_t t + w_r q)          otherwise

    Defaults: slope_crit 0.6 rad (34 deg), step_crit 0.25 m, rough_crit 0.08 m,
    weights (0.4, 0.3, 0.3), window 3.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ctl_data.config import ElevationConfig, GeoTravConfig

STAT_KEYS = ("points_in", "points_range", "points_band", "points_voxel_removed",
             "points_outside", "points_outliers", "points_kept", "cells_inflated",
             "ground_points", "ground_rejected")


def point_variance(r2: np.ndarray, cfg: ElevationConfig) -> np.ndarray:
    """Variance (m^2) of each point from its squared range to the sensor (see module doc)."""
    if cfg.noise_model == "stereo":
        s2 = cfg.noise_a + cfg.noise_b * r2
    else:
        s2 = cfg.noise_a + cfg.noise_b * np.sqrt(r2)
    out: np.ndarray = np.maximum(s2, 1e-10)
    return out


def voxel_downsample(pts: np.ndarray, voxel_size: float) -> np.ndarray:
    """open3d voxel down-sampling (centroid per voxel) of (N, 3) points -> (M, 3) float32."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    return np.asarray(pc.voxel_down_sample(float(voxel_size)).points, dtype=np.float32)


def snap_center(x: float, res: float, cells: int) -> float:
    """Centre of a ``cells``-wide submap nearest ``x`` whose cells are map cells.

    Even ``cells``: the nearest lattice line ``k * res``; odd: the nearest cell centre
    ``(k + 0.5) * res``.
    """
    if cells % 2 == 0:
        return float(np.round(x / res) * res)
    return float((np.floor(x / res) + 0.5) * res)


@dataclass
class Integration:
    """What one cloud did to the map: its kept points (odometry frame) and their cells."""

    points: np.ndarray  # (M, 3) float64, odometry frame, after filters and voxel grid
    ix: np.ndarray  # (M,) int64 global cell column
    iy: np.ndarray  # (M,) int64 global cell row


class ElevationMap:
    """The rolling height/variance grid; extra per-cell layers (features) roll with it."""

    def __init__(self, cfg: ElevationConfig) -> None:
        self.cfg = cfg
        self.res = float(cfg.resolution)
        self.n = max(1, int(round(cfg.size / cfg.resolution)))
        self.ix0 = -(self.n // 2)
        self.iy0 = -(self.n // 2)
        self.layers: dict[str, np.ndarray] = {}
        self._fill: dict[str, Any] = {}
        self.add_layer("h", (), np.nan, np.float64)
        self.add_layer("s2", (), np.nan, np.float64)
        self.add_layer("count", (), 0, np.int64)
        self.add_layer("last_ns", (), 0, np.int64)
        self.stats = dict.fromkeys(STAT_KEYS, 0)
        self._last_cloud_ns: int | None = None

    # -- layers and the rolling window --------------------------------------------------------
    def add_layer(self, name: str, tail: tuple[int, ...], fill: Any, dtype: Any) -> None:
        """A per-cell array ``(n, n, *tail)`` that is shifted with the window."""
        self.layers[name] = np.full((self.n, self.n, *tail), fill, dtype=dtype)
        self._fill[name] = fill

    @property
    def h(self) -> np.ndarray:
        return self.layers["h"]

    @property
    def s2(self) -> np.ndarray:
        return self.layers["s2"]

    @property
    def count(self) -> np.ndarray:
        return self.layers["count"]

    def recenter(self, x: float, y: float) -> None:
        """Move the window so the robot at (x, y) is in its centre cell (whole-cell shifts)."""
        ix0 = int(np.floor(x / self.res)) - self.n // 2
        iy0 = int(np.floor(y / self.res)) - self.n // 2
        dx, dy = ix0 - self.ix0, iy0 - self.iy0
        if dx == 0 and dy == 0:
            return
        for name, arr in self.layers.items():
            self.layers[name] = _shifted(arr, dy, dx, self._fill[name])
        self.ix0, self.iy0 = ix0, iy0

    def local_index(self, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        """Flat window index of global cells, -1 where outside the window."""
        c = ix - self.ix0
        r = iy - self.iy0
        inside = (c >= 0) & (c < self.n) & (r >= 0) & (r < self.n)
        return np.where(inside, r * self.n + c, -1)

    # -- integration ------------------------------------------------------------------------
    def integrate(self, xyz: np.ndarray, odom_T_base: np.ndarray, base_T_sensor: np.ndarray,
                  stamp_ns: int) -> Integration:
        """Filter, transform and fuse one cloud (sensor-frame ``xyz``) into the map."""
        cfg = self.cfg
        self.recenter(float(odom_T_base[0, 3]), float(odom_T_base[1, 3]))
        self._drift(stamp_ns)
        st = self.stats
        pts = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
        st["points_in"] += len(pts)
        r2 = np.einsum("ij,ij->i", pts, pts)
        in_range = (r2 >= cfg.min_range**2) & (r2 <= cfg.max_range**2)
        zb = pts @ base_T_sensor[2, :3].astype(np.float32) + np.float32(base_T_sensor[2, 3])
        keep = in_range & (zb >= cfg.height_band[0]) & (zb <= cfg.height_band[1])
        n_range = int(len(pts) - np.count_nonzero(in_range))
        st["points_range"] += n_range
        st["points_band"] += int(len(pts) - n_range - np.count_nonzero(keep))
        pts, r2 = np.compress(keep, pts, axis=0), r2[keep]  # compress: rows, 4x faster
        # Local frame: odometry coordinates minus the window corner, so float32 stays precise.
        odom_T_sensor = odom_T_base @ base_T_sensor
        corner = np.array([self.ix0 * self.res, self.iy0 * self.res, 0.0])
        rot = odom_T_sensor[:3, :3].astype(np.float32)
        org = (odom_T_sensor[:3, 3] - corner).astype(np.float32)
        loc = pts @ rot.T + org
        if cfg.voxel_size > 0 and len(loc) > cfg.voxel_min_points:
            n_before = len(loc)
            loc = voxel_downsample(loc, cfg.voxel_size)
            st["points_voxel_removed"] += n_before - len(loc)
            d = loc - org
            r2 = np.einsum("ij,ij->i", d, d)
        col = np.floor(loc[:, 0] / np.float32(self.res)).astype(np.int64)
        row = np.floor(loc[:, 1] / np.float32(self.res)).astype(np.int64)
        inside = (col >= 0) & (col < self.n) & (row >= 0) & (row < self.n)
        st["points_outside"] += int(len(loc) - np.count_nonzero(inside))
        if not inside.all():
            loc, r2 = np.compress(inside, loc, axis=0), r2[inside]
            col, row = col[inside], row[inside]
        self.fuse(row * self.n + col, loc[:, 2].astype(np.float64), point_variance(r2, cfg),
                  stamp_ns)
        points = loc.astype(np.float64) + corner
        return Integration(points, col + self.ix0, row + self.iy0)

    def integrate_ground(self, odom_T_base: np.ndarray, stamp_ns: int) -> None:
        """Fuse the disc under the robot at base z = 0 (``footprint_radius``, module doc)."""
        r = float(self.cfg.footprint_radius)
        g = np.arange(-r, r + 1e-9, self.res / 2)
        gx, gy = np.meshgrid(g, g)
        disc = gx**2 + gy**2 <= r * r
        base = np.stack([gx[disc], gy[disc], np.zeros(int(disc.sum()))], axis=1)
        corner = np.array([self.ix0 * self.res, self.iy0 * self.res, 0.0])
        loc = base @ odom_T_base[:3, :3].T + (odom_T_base[:3, 3] - corner)
        col = np.floor(loc[:, 0] / self.res).astype(np.int64)
        row = np.floor(loc[:, 1] / self.res).astype(np.int64)
        inside = (col >= 0) & (col < self.n) & (row >= 0) & (row < self.n)
        st = self.stats
        kept, outliers = st["points_kept"], st["points_outliers"]
        self.fuse(row[inside] * self.n + col[inside], loc[inside, 2],
                  np.full(int(inside.sum()), max(self.cfg.noise_a, 1e-12)), stamp_ns)
        st["ground_points"] += st["points_kept"] - kept
        st["ground_rejected"] += st["points_outliers"] - outliers
        st["points_kept"], st["points_outliers"] = kept, outliers

    def fuse(self, flat: np.ndarray, z: np.ndarray, s2p: np.ndarray, stamp_ns: int) -> None:
        """Gate, aggregate and Kalman-fuse points already binned to flat window cells."""
        nn = self.n * self.n
        H, S = self.layers["h"].reshape(-1), self.layers["s2"].reshape(-1)
        C, T = self.layers["count"].reshape(-1), self.layers["last_ns"].reshape(-1)
        k = self.cfg.outlier_sigma
        seen = C[flat] > 0
        outlier = np.zeros(len(flat), dtype=bool)
        # Observed cells: Mahalanobis gate against the current height.
        oi = np.flatnonzero(seen)
        if oi.size:
            fo = flat[oi]
            outlier[oi] = np.abs(z[oi] - H[fo]) > k * np.sqrt(s2p[oi] + S[fo])
        # New cells: gate against this cloud's per-cell median height.
        ni = np.flatnonzero(~seen)
        if ni.size:
            ref_z, ref_s = _group_median(flat[ni], z[ni], s2p[ni])
            outlier[ni] = np.abs(z[ni] - ref_z) > k * np.sqrt(s2p[ni] + ref_s)
        inl = ~outlier
        fl = flat[inl]
        w = 1.0 / s2p[inl]
        W = np.bincount(fl, weights=w, minlength=nn)
        WZ = np.bincount(fl, weights=w * z[inl], minlength=nn)
        NI = np.bincount(fl, minlength=nn)
        NO = np.bincount(flat[outlier], minlength=nn)
        touched = np.flatnonzero(NI)
        zc = WZ[touched] / W[touched]
        sc = 1.0 / W[touched]
        old = C[touched] > 0
        to, tn = touched[old], touched[~old]
        hp, sp, zo, so = H[to], S[to], zc[old], sc[old]
        H[to] = (so * hp + sp * zo) / (sp + so)
        S[to] = sp * so / (sp + so)
        H[tn], S[tn] = zc[~old], sc[~old]
        C[touched] += NI[touched]
        T[touched] = stamp_ns
        inflate = np.flatnonzero((NO > NI) & (C - NI > 0))  # observed before this cloud
        if inflate.size and self.cfg.outlier_variance > 0:
            S[inflate] += self.cfg.outlier_variance
        self.stats["points_outliers"] += int(np.count_nonzero(outlier))
        self.stats["points_kept"] += int(fl.size)
        self.stats["cells_inflated"] += int(inflate.size)

    def _drift(self, stamp_ns: int) -> None:
        last, self._last_cloud_ns = self._last_cloud_ns, stamp_ns
        if self.cfg.drift_variance > 0 and last is not None and stamp_ns > last:
            obs = self.count > 0
            self.s2[obs] += self.cfg.drift_variance * (stamp_ns - last) * 1e-9

    # -- reading ----------------------------------------------------------------------------
    def valid(self) -> np.ndarray:
        return (self.count > 0) & (self.s2 < self.cfg.max_variance)

    def crop(self, name: str, ix_start: int, iy_start: int, rows: int, cols: int) -> np.ndarray:
        """Layer ``name`` over global cells [iy_start, +rows) x [ix_start, +cols), fill outside."""
        arr = self.layers[name]
        out = np.full((rows, cols, *arr.shape[2:]), self._fill[name], dtype=arr.dtype)
        r0, c0 = iy_start - self.iy0, ix_start - self.ix0
        rs, re = max(r0, 0), min(r0 + rows, self.n)
        cs, ce = max(c0, 0), min(c0 + cols, self.n)
        if rs < re and cs < ce:
            out[rs - r0 : re - r0, cs - c0 : ce - c0] = arr[rs:re, cs:ce]
        return out

    def submap(self, center_x: float, center_y: float, rows: int, cols: int
               ) -> dict[str, np.ndarray]:
        """elevation, variance, is_valid (0/1), geo_trav over a submap (see snap_center)."""
        m = self.cfg.geo_trav.window // 2
        ix_s = int(round(center_x / self.res - cols / 2))
        iy_s = int(round(center_y / self.res - rows / 2))
        h = self.crop("h", ix_s - m, iy_s - m, rows + 2 * m, cols + 2 * m)
        s2 = self.crop("s2", ix_s - m, iy_s - m, rows + 2 * m, cols + 2 * m)
        cnt = self.crop("count", ix_s - m, iy_s - m, rows + 2 * m, cols + 2 * m)
        valid = (cnt > 0) & (s2 < self.cfg.max_variance)
        gt = geo_traversability(h, valid, self.res, self.cfg.geo_trav)
        core = (slice(m, m + rows), slice(m, m + cols))
        return {
            "elevation": np.where(cnt > 0, h, np.nan)[core],
            "variance": np.where(cnt > 0, s2, np.nan)[core],
            "is_valid": valid[core].astype(np.float32),
            "geo_trav": gt[core],
        }


def _shifted(arr: np.ndarray, dy: int, dx: int, fill: Any) -> np.ndarray:
    """``out[r, c] = arr[r + dy, c + dx]`` (the window moved by (dy, dx) cells), fill elsewhere."""
    n_r, n_c = arr.shape[:2]
    out = np.full_like(arr, fill)
    if abs(dy) >= n_r or abs(dx) >= n_c:
        return out
    src_r = slice(max(dy, 0), n_r + min(dy, 0))
    dst_r = slice(max(-dy, 0), n_r + min(-dy, 0))
    src_c = slice(max(dx, 0), n_c + min(dx, 0))
    dst_c = slice(max(-dx, 0), n_c + min(-dx, 0))
    out[dst_r, dst_c] = arr[src_r, src_c]
    return out


def _group_median(groups: np.ndarray, z: np.ndarray, s2: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Per point: the (lower) median z of its group and that median point's variance."""
    order = np.lexsort((z, groups))
    g = groups[order]
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
    counts = np.diff(np.r_[starts, g.size])
    med = order[starts + (counts - 1) // 2]
    per_sorted = np.repeat(np.arange(starts.size), counts)
    ref_z = np.empty_like(z)
    ref_s = np.empty_like(s2)
    ref_z[order] = z[med][per_sorted]
    ref_s[order] = s2[med][per_sorted]
    return ref_z, ref_s


def geo_traversability(h: np.ndarray, valid: np.ndarray, res: float, cfg: GeoTravConfig
                       ) -> np.ndarray:
    """geo_trav in [0, 1] of each valid cell of a height patch, NaN elsewhere (module doc)."""
    slope, step, rough = terrain_terms(h, valid, res, cfg.window)
    w = np.asarray(cfg.weights, dtype=np.float64)
    w = w / w.sum()
    s, t, q = slope / cfg.slope_crit, step / cfg.step_crit, rough / cfg.rough_crit
    score = 1.0 - (w[0] * s + w[1] * t + w[2] * q)
    worst = np.maximum(np.maximum(s, t), q)
    out = np.where(worst >= 1.0, 0.0, np.clip(score, 0.0, 1.0))
    return np.where(valid, out, np.nan).astype(np.float32)


def terrain_terms(h: np.ndarray, valid: np.ndarray, res: float, window: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Slope (rad), step (m) and plane-fit RMS roughness (m) over a window, per cell."""
    k = window // 2
    R, C = h.shape
    z = np.where(valid, h, np.nan)
    zc = np.where(valid, h, 0.0)  # heights relative to the centre cell, for conditioning
    pad = np.pad(z, k, constant_values=np.nan)
    acc = {key: np.zeros((R, C)) for key in ("n", "x", "y", "z", "xx", "xy", "yy", "xz", "yz")}
    zmax = np.full((R, C), -np.inf)
    zmin = np.full((R, C), np.inf)
    shifted = []
    for dy in range(-k, k + 1):
        for dx in range(-k, k + 1):
            zz = pad[k + dy : k + dy + R, k + dx : k + dx + C]
            m = np.isfinite(zz)
            d = np.where(m, zz - zc, 0.0)
            x, y = dx * res, dy * res
            mf = m.astype(np.float64)
            acc["n"] += mf
            acc["x"] += mf * x
            acc["y"] += mf * y
            acc["z"] += d
            acc["xx"] += mf * x * x
            acc["xy"] += mf * x * y
            acc["yy"] += mf * y * y
            acc["xz"] += d * x
            acc["yz"] += d * y
            zmax = np.where(m, np.maximum(zmax, zz), zmax)
            zmin = np.where(m, np.minimum(zmin, zz), zmin)
            shifted.append((x, y, m, d))
    a_mat = np.stack([
        np.stack([acc["xx"], acc["xy"], acc["x"]], -1),
        np.stack([acc["xy"], acc["yy"], acc["y"]], -1),
        np.stack([acc["x"], acc["y"], acc["n"]], -1),
    ], -2)
    b_vec = np.stack([acc["xz"], acc["yz"], acc["z"]], -1)
    det = np.linalg.det(a_mat)
    scale = (res**2) ** 2 * np.maximum(acc["n"], 1.0)
    ok = valid & (acc["n"] >= 3) & (np.abs(det) > 1e-6 * scale)
    coef = np.zeros((R, C, 3))
    if ok.any():
        coef[ok] = np.linalg.solve(a_mat[ok], b_vec[ok][..., None])[..., 0]
    rss = np.zeros((R, C))
    for x, y, m, d in shifted:
        r = d - (coef[..., 0] * x + coef[..., 1] * y + coef[..., 2])
        rss += np.where(m, r * r, 0.0)
    rough = np.where(ok, np.sqrt(rss / np.maximum(acc["n"], 1.0)), 0.0)
    slope = np.where(ok, np.arctan(np.hypot(coef[..., 0], coef[..., 1])), 0.0)
    step = np.where(valid, zmax - zmin, 0.0)
    return slope, step, rough
