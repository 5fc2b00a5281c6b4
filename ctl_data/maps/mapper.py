"""The gridmap mapper (GridMapper): elevation map + visual latents per cell -> 2 Hz snapshots
(method.md section 2).

It makes the gridmaps product. The orchestrator (:mod:`ctl_data.extract`) feeds clouds in time
order with their poses, calls :meth:`GridMapper.snapshot` at the snapshot times and
:meth:`GridMapper.finish` at the end. It reads only the sections of :class:`MapperSections`.

Elevation is fused as soon as a cloud arrives (:class:`ctl_data.maps.elevation.ElevationMap`).

Visual latents (only with a :class:`~ctl_data.visual.FeatureExtractor`)
    Each cloud that comes with an image has its kept points (after the elevation filters and
    voxel grid, odometry frame) projected into the image through ``base_T_camera`` (base -> the
    camera's optical frame, z forward, the frame of its CameraInfo) and the pinhole
    :class:`~ctl_data.bags.decode.CameraModel`; if the image size differs from the CameraInfo
    size the pixel coordinates are scaled to the image. Each projected point takes the latent at
    its pixel (``FeatureExtractor.sample``, bilinear on the patch grid at original-image pixel
    coordinates). Per cell and image the latents of its points are averaged, then fused into the
    cell:

    - ``visual.fusion = exponential``: ``f <- (1 - alpha) f + alpha m`` (first view: ``f = m``);
    - ``visual.fusion = mean``: running mean over every point ever projected into the cell,
      ``f <- (W f + k m) / (W + k)`` with ``k`` this image's points in the cell.

    Cells no point of an image falls in keep their value (out of view).
Batching (the backbone sees ``visual.batch_size`` images at once, across snapshots)
    A view is *fused* when ``visual.batch_size`` views wait since the last fusion, before each
    snapshot and at :meth:`finish`; the feature layers roll with the elevation window. At 2 Hz
    images and 2 Hz snapshots that is one image per fusion, and running the backbone there would
    give it batches of one. So the backbone runs only when ``visual.batch_size`` images wait (or
    at :meth:`finish`, or for :meth:`local_map`), and what happened meanwhile is kept as a queue
    of events and replayed in order once the latents are there: the window's moves, the fusions,
    and each snapshot's feature crop (the snapshot is stored at once with its geometric layers;
    its feature layers are filled in the replay). The feature layers live in their own window
    (:class:`_FeatureWindow`), which follows the elevation window's moves one by one in the
    replay, so every fusion and crop sees the window it saw when run at once: the result is
    that of fusing immediately, and the same bits wherever the latents of an image do not depend
    on the batch around it (fp32, tests/maps/test_mapper.py). Memory holds at most
    ``visual.batch_size`` images; the queue adds a few integers per cloud and a reference per
    snapshot (stored anyway) until they are replayed.
Overlap (``visual.overlap``, the default)
    A full batch goes to one worker thread (the backbone, the encoder and the sampling at the
    points' pixels) and the pass goes on: decoding, elevation and the next images run beside
    it, and the queue is replayed as far as the latents that are there allow (up to the first
    fusion of a view still in flight). The next batch, :meth:`finish` and :meth:`local_map` wait
    for the batch in flight, so one batch at most is computed beside the pass and memory holds
    at most 2 x ``visual.batch_size`` images. The worker computes what the pass would have
    computed, in the same order, and the replay applies the same events in the same order:
    the same bits as without overlap (tests/maps/test_mapper.py).
Memory over a long pass
    Every ``TRIM_EVERY_BATCHES`` backbone batches the worker gives the C heap's free pages back
    to the OS (:func:`ctl_data.heap.release_free_heap`): the backbone's per-batch buffers
    otherwise leave the peak RSS growing with the bag's length (allocator fragmentation, not
    objects kept: bench/README.md). It changes no value.
Occlusion
    With a registered depth cloud (the depth camera's own points, as on the paper's robot and in
    the simulator) every point is visible from the camera by construction, so no visibility test
    is made. With a lidar cloud and a separate camera, points hidden behind a nearer surface would
    take that surface's latent: such a setup needs a z-buffer test this mapper does not do.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import pyarrow as pa

from ctl_data.bags.decode import CameraModel, Cloud
from ctl_data.config import ElevationConfig, SnapshotConfig, TopicsConfig, VisualConfig
from ctl_data.errors import MessageError, StageError
from ctl_data.heap import release_free_heap
from ctl_data.maps.elevation import STAT_KEYS, ElevationMap, _shifted, snap_center
from ctl_data.maps.snapshots import (
    BASE_LAYERS,
    Snapshot,
    SnapshotStore,
    feature_layers,
    submap_cells,
)
from ctl_data.tables import SpilledTable

if TYPE_CHECKING:
    from ctl_data.visual import FeatureExtractor

# Backbone batches between two returns of the heap's free pages to the OS (module doc, Memory
# over a long pass): 5 ms a call, 0.2 s on a 480 s bag at 2 Hz.
TRIM_EVERY_BATCHES = 8

NO_FEATURES = ("no FeatureExtractor given: the visual stage did not run (topics.image unset, "
               "or the stage not selected), so feat_* layers are absent")


class MapperSections(Protocol):
    """The config sections the mapper reads: a whole PipelineConfig has them, and extraction
    hands it a view of only these (``visual`` is None there when the visual stage is off)."""

    @property
    def topics(self) -> TopicsConfig: ...
    @property
    def elevation(self) -> ElevationConfig: ...
    @property
    def snapshots(self) -> SnapshotConfig: ...
    @property
    def visual(self) -> VisualConfig | None: ...


@dataclass
class MapResult:
    """What :meth:`GridMapper.finish` returns."""

    # gridmaps rows (ctl_data/schemas/gridmaps.json + feat_* list<float32> columns); spilled
    # to disk in row groups where the mapper was made with spill_rows and the bag is long
    table: pa.Table | SpilledTable
    stats: dict[str, int]
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def extra_fields(self) -> list[tuple[str, str]]:
        """The dynamic feature columns, for ``tables.write_table(..., extra_fields=...)``."""
        return [(n, "list<float32>") for n in self.table.column_names if n.startswith("feat_")]


@dataclass
class _View:
    """One image and where the cloud's points fall in it, waiting for the backbone."""

    image: np.ndarray
    u: np.ndarray
    v: np.ndarray
    ix: np.ndarray  # global map cell of each projected point
    iy: np.ndarray
    latents: np.ndarray | None = None  # (N, p), once the backbone has run


class _FeatureWindow:
    """The feature layers (``feat`` (n, n, p), weights ``w`` (n, n)) on the elevation map's
    lattice and window size, with an origin of their own (see the module doc, Batching)."""

    def __init__(self, n: int, p: int, ix0: int, iy0: int) -> None:
        self.n, self.ix0, self.iy0 = n, ix0, iy0
        self.feat = np.full((n, n, p), np.nan, dtype=np.float32)
        self.w = np.zeros((n, n), dtype=np.float64)

    def move(self, ix0: int, iy0: int) -> None:
        """Shift to window origin (ix0, iy0), as ElevationMap.recenter shifts its layers."""
        dx, dy = ix0 - self.ix0, iy0 - self.iy0
        if dx == 0 and dy == 0:
            return
        self.feat = _shifted(self.feat, dy, dx, np.nan)
        self.w = _shifted(self.w, dy, dx, 0.0)
        self.ix0, self.iy0 = ix0, iy0

    def local_index(self, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        """Flat window index of global cells, -1 where outside the window."""
        c, r = ix - self.ix0, iy - self.iy0
        inside = (c >= 0) & (c < self.n) & (r >= 0) & (r < self.n)
        return np.where(inside, r * self.n + c, -1)

    def crop(self, ix_start: int, iy_start: int, rows: int, cols: int) -> np.ndarray:
        """``feat`` over global cells [iy_start, +rows) x [ix_start, +cols), NaN outside."""
        out = np.full((rows, cols, self.feat.shape[2]), np.nan, dtype=np.float32)
        r0, c0 = iy_start - self.iy0, ix_start - self.ix0
        rs, re = max(r0, 0), min(r0 + rows, self.n)
        cs, ce = max(c0, 0), min(c0 + cols, self.n)
        if rs < re and cs < ce:
            out[rs - r0 : re - r0, cs - c0 : ce - c0] = self.feat[rs:re, cs:ce]
        return out


# The replay queue's events (module doc, Batching): the window moved to (ix0, iy0); fuse the
# next ``count`` views; fill a stored snapshot's feature layers from the crop at (ix, iy).
@dataclass
class _Move:
    ix0: int
    iy0: int


@dataclass
class _Fuse:
    count: int


@dataclass
class _Crop:
    snap: Snapshot
    ix_start: int
    iy_start: int


class GridMapper:
    """Elevation + visual-latent map of one bag, and its snapshots."""

    def __init__(self, cfg: MapperSections, features: FeatureExtractor | None = None,
                 spill_rows: int | None = None) -> None:
        """``spill_rows``: snapshots per row group spilled to disk as they are final
        (:class:`~ctl_data.maps.snapshots.SnapshotStore`); None: all held until finish."""
        self.cfg = cfg
        self.features = features
        if features is not None and cfg.visual is None:
            raise StageError("a FeatureExtractor was given without the visual section")
        self.visual = cfg.visual
        self.emap = ElevationMap(cfg.elevation)
        self.p = int(features.latent_dim) if features is not None else 0
        self.fwin = _FeatureWindow(self.emap.n, self.p, self.emap.ix0, self.emap.iy0)
        self.cells = submap_cells(cfg.snapshots.size, cfg.elevation.resolution)
        self.layer_names = [*BASE_LAYERS, *feature_layers(self.p)]
        self.store = SnapshotStore(self.layer_names, spill_rows=spill_rows)
        self._pending: list[_View] = []  # views not fused yet, in order
        self._unfused = 0  # views added since the last fusion point
        self._waiting = 0  # views the backbone has not seen (the last ones of _pending)
        self._events: list[_Move | _Fuse | _Crop] = []
        # the batch on the worker thread (visual.overlap): its future and views
        self._pool: ThreadPoolExecutor | None = None
        self._inflight: tuple[Future[None], list[_View]] | None = None
        self._batches = 0  # backbone batches run (for the heap release, module doc)
        self.counts = {"clouds": 0, "clouds_empty": 0, "points_nan": 0, "images_used": 0,
                       "images_ignored": 0, "points_projected": 0, "snapshots": 0}

    # -- input ------------------------------------------------------------------------------
    def add_cloud(self, cloud: Cloud, odom_T_base: np.ndarray, base_T_sensor: np.ndarray,
                  image: np.ndarray | None = None, camera: CameraModel | None = None,
                  base_T_camera: np.ndarray | None = None) -> None:
        """Fuse one sensor-frame cloud (and, with features, buffer its image for latents)."""
        c = self.counts
        c["clouds"] += 1
        c["points_nan"] += int(cloud.n_nonfinite)
        if len(cloud.xyz) == 0:
            c["clouds_empty"] += 1
            return
        odom_T_base = _matrix(odom_T_base, "odom_T_base", cloud)
        base_T_sensor = _matrix(base_T_sensor, "base_T_sensor", cloud)
        integ = self.emap.integrate(cloud.xyz, odom_T_base, base_T_sensor, cloud.stamp_ns)
        if self.cfg.elevation.footprint_radius > 0:
            self.emap.integrate_ground(odom_T_base, cloud.stamp_ns)
        if self.p and (self.emap.ix0, self.emap.iy0) != (self.fwin.ix0, self.fwin.iy0):
            self._event(_Move(self.emap.ix0, self.emap.iy0))
        if image is None:
            return
        if self.features is None:
            c["images_ignored"] += 1
            return
        if camera is None or base_T_camera is None:
            raise StageError(f"cloud at stamp {cloud.stamp_ns} ns: an image was given without "
                             f"its camera model and base_T_camera")
        base_T_camera = _matrix(base_T_camera, "base_T_camera", cloud)
        cam_T_odom = np.linalg.inv(odom_T_base @ base_T_camera)
        pc = integ.points @ cam_T_odom[:3, :3].T + cam_T_odom[:3, 3]
        u, v, ok = camera.project(pc)
        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] != 3:
            raise MessageError(f"image paired with the cloud at stamp {cloud.stamp_ns} ns has "
                               f"shape {img.shape}, expected (H, W, 3)")
        h, w = img.shape[:2]
        sx, sy = w / camera.width, h / camera.height
        self._pending.append(_View(img, (u[ok] + 0.5) * sx - 0.5, (v[ok] + 0.5) * sy - 0.5,
                                   integ.ix[ok], integ.iy[ok]))
        c["images_used"] += 1
        c["points_projected"] += int(np.count_nonzero(ok))
        self._unfused += 1
        self._waiting += 1
        assert self.visual is not None  # checked in __init__: features come with their section
        if self._unfused >= self.visual.batch_size:
            self._fusion_point()
        if self._waiting >= self.visual.batch_size:
            self._run()

    def _event(self, ev: _Move | _Fuse | _Crop) -> None:
        """Queue ``ev`` behind the images that wait for the backbone; at once if none waits."""
        self._events.append(ev)
        if not self._waiting:
            self._replay()

    def _fusion_point(self) -> None:
        if self._unfused:
            self._event(_Fuse(self._unfused))
            self._unfused = 0

    def _latents(self, views: list[_View]) -> None:
        """The backbone, the encoder and the sampling at the points' pixels for one batch."""
        assert self.features is not None
        grids = self.features.latent_grids([v.image for v in views])
        for grid, view in zip(grids, views, strict=True):
            view.latents = np.asarray(self.features.sample(grid, view.u, view.v,
                                                           view.image.shape[:2]))
        del grids
        self._batches += 1
        if self._batches % TRIM_EVERY_BATCHES == 0:
            release_free_heap()

    def _collect(self) -> None:
        """Wait for the batch in flight (its error, if it failed, is raised here)."""
        if self._inflight is not None:
            future, _ = self._inflight
            self._inflight = None
            future.result()

    def _run(self, wait: bool = False) -> None:
        """Run the backbone on the waiting images (one batch), then replay the queue as far as
        it can (module doc, Batching and Overlap); ``wait``: the whole queue, now."""
        self._collect()
        if self._waiting and self.features is not None:
            views = self._pending[len(self._pending) - self._waiting:]
            assert self.visual is not None
            if self.visual.overlap and not wait:
                if self._pool is None:
                    self._pool = ThreadPoolExecutor(1, thread_name_prefix="ctl-backbone")
                self._inflight = (self._pool.submit(self._latents, views), views)
            else:
                self._latents(views)
        self._waiting = 0
        self._replay()

    def _replay(self) -> None:
        """Apply the queued events in order (module doc, Batching) up to the first fusion of a
        view whose latents are not there yet (in flight, or waiting)."""
        done = 0
        ready = self._inflight is None or self._inflight[0].done()
        if ready:
            self._collect()
        for ev in self._events:
            if isinstance(ev, _Move):
                self.fwin.move(ev.ix0, ev.iy0)
            elif isinstance(ev, _Fuse):
                if any(v.latents is None for v in self._pending[:ev.count]):
                    break
                views, self._pending = self._pending[:ev.count], self._pending[ev.count:]
                for view in views:
                    assert view.latents is not None
                    self._fuse_latents(self.fwin.local_index(view.ix, view.iy), view.latents)
            else:
                feat = self.fwin.crop(ev.ix_start, ev.iy_start, ev.snap.rows, ev.snap.cols)
                for j, name in enumerate(feature_layers(self.p)):
                    ev.snap.layers[name] = feat[..., j]
                self.store.filled(ev.snap)
            done += 1
        del self._events[:done]

    def _flush(self) -> None:
        """Fuse every image now: a fusion point, the backbone on what waits, the replay."""
        if self.features is None:
            self._pending.clear()
            return
        self._fusion_point()
        self._run(wait=True)
        assert not self._events, "every event replays once no image waits"

    def close(self) -> None:
        """Stop the worker thread (after its batch, if one is in flight)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        self._inflight = None

    def _fuse_latents(self, flat: np.ndarray, lat: np.ndarray) -> None:
        keep = flat >= 0  # the window may have moved since the cloud: drop what left it
        flat, lat = flat[keep], np.compress(keep, lat, axis=0).astype(np.float64)
        if flat.size == 0:
            return
        n2 = self.fwin.n * self.fwin.n
        cells, inv, k = np.unique(flat, return_inverse=True, return_counts=True)
        m = np.stack([np.bincount(inv, weights=lat[:, j], minlength=cells.size)
                      for j in range(lat.shape[1])], 1) / k[:, None]
        feat = self.fwin.feat.reshape(n2, -1)
        wsum = self.fwin.w.reshape(n2)
        f_old, w_old = feat[cells].astype(np.float64), wsum[cells]
        seen = (w_old > 0)[:, None]
        assert self.visual is not None
        if self.visual.fusion == "exponential":
            a = self.visual.alpha
            new = np.where(seen, (1.0 - a) * np.nan_to_num(f_old) + a * m, m)
        else:
            new = np.where(seen, (w_old[:, None] * np.nan_to_num(f_old) + k[:, None] * m)
                           / (w_old + k)[:, None], m)
        feat[cells] = new.astype(np.float32)
        wsum[cells] = w_old + k

    # -- output -----------------------------------------------------------------------------
    def snapshot(self, stamp_ns: int, odom_T_base: np.ndarray) -> None:
        """Store the submap centred on the robot (centre snapped to the lattice, see snapshots)."""
        x, y = float(odom_T_base[0, 3]), float(odom_T_base[1, 3])
        snap = self._submap(stamp_ns, x, y, self.cells, deferred=True)
        self.store.add(snap)
        if not self.p:  # no feature layers to fill in: final now
            self.store.filled(snap)
        self.counts["snapshots"] += 1

    def local_map(self, stamp_ns: int, x: float, y: float, cells: int) -> Snapshot:
        """The ``cells`` x ``cells`` submap around (x, y) now, every layer, images fused first;
        not stored. What :meth:`snapshot` stores, and what an online reader (closed-loop
        navigation, :mod:`ctl_data.nav`) reads at any size."""
        self._flush()
        return self._submap(stamp_ns, x, y, cells, deferred=False)

    def _submap(self, stamp_ns: int, x: float, y: float, cells: int, deferred: bool
                ) -> Snapshot:
        """The submap; its feature layers NaN and filled by the replay when ``deferred``."""
        res, n = self.emap.res, cells
        cx, cy = snap_center(x, res, n), snap_center(y, res, n)
        layers = {k: np.asarray(v, dtype=np.float32)
                  for k, v in self.emap.submap(cx, cy, n, n).items()}
        snap = Snapshot(int(stamp_ns), cx, cy, res, n, n, layers)
        if self.p:
            for name in feature_layers(self.p):
                layers[name] = np.full((n, n), np.nan, dtype=np.float32)
            crop = _Crop(snap, int(round(cx / res - n / 2)), int(round(cy / res - n / 2)))
            if deferred:
                self._fusion_point()
            self._event(crop)
        return snap

    @property
    def stats(self) -> dict[str, int]:
        return {**self.counts, **{k: int(self.emap.stats[k]) for k in STAT_KEYS}}

    def finish(self) -> MapResult:
        """Flush the last images and return the snapshots table, counts and metadata."""
        try:
            self._flush()
        finally:
            self.close()
        st = self.stats
        topic = self.cfg.topics.cloud
        where = f"topic {topic}" if topic else "the point-cloud topic"
        if st["clouds"] == 0:
            raise StageError(f"no point cloud was received on {where}")
        if st["clouds_empty"] == st["clouds"]:
            raise MessageError(f"all {st['clouds']} point clouds on {where} are empty "
                               f"({st['points_nan']} non-finite points dropped)")
        if st["points_kept"] == 0:
            e = self.cfg.elevation
            raise MessageError(
                f"no point of the {st['clouds']} clouds on {where} reached the map: "
                f"{st['points_range']} outside range [{e.min_range}, {e.max_range}] m, "
                f"{st['points_band']} outside the height band {tuple(e.height_band)} m (base "
                f"frame), {st['points_outside']} outside the window; check elevation.* and the "
                f"sensor extrinsics")
        md: dict[str, Any] = {
            "layers": self.layer_names,
            "resolution": self.emap.res,
            "rows": self.cells,
            "cols": self.cells,
            "submap_size": self.cells * self.emap.res,
            "center_snapping": "even cells: nearest cell corner; odd: centre of robot's cell",
        }
        if self.features is not None:
            md["features"] = dict(self.features.metadata)
        else:
            md["features"] = None
            md["features_absent"] = NO_FEATURES
        return MapResult(self.store.result(), st, md)


def _matrix(m: np.ndarray, name: str, cloud: Cloud) -> np.ndarray:
    a = np.asarray(m, dtype=np.float64)
    where = f"cloud at stamp {cloud.stamp_ns} ns (frame {cloud.frame_id!r}): {name}"
    if a.shape != (4, 4):
        raise MessageError(f"{where} must be a finite 4x4 transform, got shape {a.shape}")
    bad = np.argwhere(~np.isfinite(a))
    if len(bad):
        (r, c), = bad[:1]
        raise MessageError(f"{where} must be a finite 4x4 transform: {len(bad)} of its 16 "
                           f"entries are not finite (row {r}, column {c}: {a[r, c]})")
    return a
