"""GridMapper: elevation + visual latents, batching, snapshots, bad input."""

from __future__ import annotations

import platform
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any, ClassVar

import numpy as np
import pytest

from ctl_data.bags.decode import CameraModel, Cloud, pointcloud2
from ctl_data.config import PipelineConfig
from ctl_data.errors import MessageError, StageError
from ctl_data.maps import GridMapper, Snapshot, lookup
from ctl_data.maps import mapper as mapper_mod
from ctl_data.tables import read_table, write_table
from tests.maps.test_elevation import BoxScene, camera_mount, pose

W, H = 64, 48
CAMERA = CameraModel("camera_optical", W, H, np.array([[40.0, 0, 31.5], [0, 40.0, 23.5],
                                                       [0, 0, 1]]))


class FakeExtractor:
    """Latent = the RGB colour / 255 at the pixel (p = 3); counts backbone batches."""

    latent_dim = 3
    metadata: ClassVar[dict[str, object]] = {"backbone": "fake", "random_vit": False,
                                             "encoder_hash": "none"}

    def __init__(self, delay_s: float = 0.0) -> None:
        self.batches: list[int] = []
        self.threads: list[str] = []
        self.delay_s = delay_s  # a slow backbone: the pass goes on while a batch is in flight

    def latent_grids(self, images: list[np.ndarray]) -> np.ndarray:
        self.batches.append(len(images))
        self.threads.append(threading.current_thread().name)
        time.sleep(self.delay_s)
        return np.stack([im[::4, ::4].astype(np.float32) / 255.0 for im in images])

    def sample(self, grid: np.ndarray, u: np.ndarray, v: np.ndarray,
               image_hw: tuple[int, int]) -> np.ndarray:
        hp, wp = grid.shape[:2]
        gx = np.clip(((u + 0.5) * wp / image_hw[1]).astype(int), 0, wp - 1)
        gy = np.clip(((v + 0.5) * hp / image_hw[0]).astype(int), 0, hp - 1)
        return grid[gy, gx]


def cfg_with(**sections: Any) -> PipelineConfig:
    cfg = PipelineConfig()
    cfg.topics.cloud = "/camera/depth/color/points"
    for key, value in sections.items():
        sec, _, name = key.partition("__")
        setattr(getattr(cfg, sec), name, value)
    return cfg


def scene_cloud(rng: np.random.Generator, robot: np.ndarray, stamp: int = 0) -> Cloud:
    scene = BoxScene(1.25, 1.75, -0.25, 0.25)
    return Cloud("camera_optical", stamp, scene.cloud(rng, robot, camera_mount(), n=4000), None, 0)


def uniform_image(rgb: tuple[int, int, int]) -> np.ndarray:
    return np.broadcast_to(np.array(rgb, np.uint8), (H, W, 3)).copy()


def test_elevation_only_snapshots_have_no_feature_layers(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    m = GridMapper(cfg_with())
    robot = pose(0.0, 0.0, 0.0)
    for i in range(3):
        m.add_cloud(scene_cloud(rng, robot, i), robot, camera_mount())
        m.snapshot(i * 500_000_000, pose(0.3 * i, 0.0, 0.0))
    res = m.finish()
    assert res.table.num_rows == 3
    assert not [c for c in res.table.column_names if c.startswith("feat_")]
    assert res.metadata["features"] is None
    assert "visual stage" in res.metadata["features_absent"]
    assert res.metadata["layers"] == ["elevation", "variance", "is_valid", "geo_trav"]
    assert res.stats["clouds"] == 3
    assert res.stats["points_kept"] > 0
    assert res.table.column("rows")[0].as_py() == 12
    assert res.table.column("center_x").to_pylist() == pytest.approx([0.0, 0.25, 0.5])
    path = write_table(res.table, tmp_path / "gridmaps.parquet", "gridmaps",
                       extra_fields=res.extra_fields)
    row = read_table(path, "gridmaps").to_pylist()[2]
    # the box (0.3 m) spans x in [1.25, 1.75): inside the last snapshot, centred at x = 0.5
    assert lookup(row, "elevation", 1.6, 0.1) == pytest.approx(0.3, abs=0.03)
    assert lookup(row, "is_valid", 0.9, 0.6) == 1.0
    assert lookup(row, "geo_trav", 0.9, 0.6) > 0.9
    assert lookup(row, "geo_trav", 1.6, 0.1) == 0.0  # a 0.3 m step


def test_latents_project_into_cells_and_batch() -> None:
    rng = np.random.default_rng(1)
    fx = FakeExtractor()
    m = GridMapper(cfg_with(visual__batch_size=2, visual__fusion="mean"), fx)
    robot = pose(0.0, 0.0, 0.0)
    left_red = uniform_image((0, 0, 0))
    left_red[:, : W // 2] = (255, 0, 0)  # image left = robot's left (+y)
    for i in range(3):
        m.add_cloud(scene_cloud(rng, robot, i), robot, camera_mount(), left_red, CAMERA,
                    camera_mount())
    assert fx.batches == [2]  # third view waits in the buffer
    m.snapshot(0, robot)  # the snapshot's feature layers wait with it
    assert fx.batches == [2]
    res = m.finish()
    assert fx.batches == [2, 1]
    assert res.metadata["features"]["backbone"] == "fake"
    assert res.extra_fields == [("feat_0", "list<float32>"), ("feat_1", "list<float32>"),
                                ("feat_2", "list<float32>")]
    s = Snapshot.from_row(res.table.to_pylist()[0])
    assert s.lookup("feat_0", 1.2, 0.6) == pytest.approx(1.0)  # left of the optical axis
    assert s.lookup("feat_0", 1.2, -0.6) == pytest.approx(0.0)  # right
    assert np.isnan(s.lookup("feat_0", -1.2, 0.0))  # behind the camera: never seen
    assert res.stats["images_used"] == 3
    assert res.stats["points_projected"] > 0


@pytest.mark.parametrize(("fusion", "overlap"), [("exponential", False), ("mean", False),
                                                  ("exponential", True), ("mean", True)])
def test_batching_across_snapshots_gives_the_bits_of_fusing_at_once(fusion: str,
                                                                    overlap: bool) -> None:
    """One image per snapshot, the window moving back and forth (cells leave it and come back)
    and a batch of 4: the backbone sees 4 images at once, and every snapshot is the same bits
    as when each image's latents are there at once (the reference runs the backbone after every
    cloud, as the mapper did before it batched across snapshots). With ``visual.overlap`` the
    batches run on a worker thread, slowly, while the pass goes on: the same bits again."""
    cfg = cfg_with(visual__batch_size=4, visual__fusion=fusion, visual__alpha=0.3,
                   elevation__size=3.0, visual__overlap=overlap)
    colours = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (200, 100, 50), (10, 10, 10)]
    tables = []
    batches = []
    threads = []
    for at_once in (True, False):
        rng = np.random.default_rng(5)
        fx = FakeExtractor(delay_s=0.05 if overlap and not at_once else 0.0)
        m = GridMapper(cfg, fx)
        for i in range(11):
            img = uniform_image(colours[i % len(colours)])
            img[:, : W // 3] = colours[(i + 2) % len(colours)]
            # three clouds a snapshot, the first with an image; the window jumps by cells
            for k, dx in enumerate((0.0, -1.0, 0.3)):
                robot = pose(0.45 * np.sin(i / 2.0) + 0.08 * i + dx, 0.3 * np.cos(i) * k,
                             0.2 * np.sin(i))
                m.add_cloud(scene_cloud(rng, robot, 3 * i + k), robot, camera_mount(),
                            img if k == 0 else None, CAMERA, camera_mount())
                if at_once:  # the latents of every image at once: the unbatched behaviour
                    m._run(wait=True)
            m.snapshot(i * 500_000_000, robot)
        tables.append(m.finish().table)
        batches.append(fx.batches)
        threads.append(fx.threads)
        assert m._pool is None  # finish stops the worker
    assert batches[0] == [1] * 11
    assert batches[1] == [4, 4, 3]
    main = threading.current_thread().name
    # overlap: the full batches on the worker, the last one (at finish) on the pass's thread
    assert threads[1] == ([*(["ctl-backbone_0"] * 2), main] if overlap else [main] * 3)
    assert tables[0].column_names == tables[1].column_names
    for name in tables[0].column_names:  # the bits (NaN != NaN for Table.equals)
        a, b = (t.column(name).combine_chunks() for t in tables)
        flat = [x.values if hasattr(x, "values") else x for x in (a, b)]
        assert flat[0].to_numpy().tobytes() == flat[1].to_numpy().tobytes(), name
    feats = np.asarray(tables[1].column("feat_0").to_pylist(), dtype=float)
    assert np.isfinite(feats).any()
    assert np.isnan(feats).any()  # cells never seen stay NaN


@pytest.mark.parametrize("fusion", ["exponential", "mean"])
def test_latent_fusion_rules(fusion: str) -> None:
    rng = np.random.default_rng(2)
    fx = FakeExtractor()
    m = GridMapper(cfg_with(visual__batch_size=1, visual__fusion=fusion,
                               visual__alpha=0.25), fx)
    robot = pose(0.0, 0.0, 0.0)
    colours = [(255, 0, 0), (0, 0, 0), (0, 0, 0)]
    for i, c in enumerate(colours):
        m.add_cloud(scene_cloud(rng, robot, i), robot, camera_mount(), uniform_image(c),
                    CAMERA, camera_mount())
    m.snapshot(0, robot)
    s = Snapshot.from_row(m.finish().table.to_pylist()[0])
    f = s.lookup("feat_0", 1.3, 0.1)
    if fusion == "exponential":
        assert f == pytest.approx(0.75**2, abs=1e-6)
    else:
        assert 0.2 < f < 0.5  # about a third: point counts per cell differ between clouds


def test_image_size_differs_from_camera_info() -> None:
    fx = FakeExtractor()
    m = GridMapper(cfg_with(visual__batch_size=1), fx)
    robot = pose(0.0, 0.0, 0.0)
    big = np.zeros((2 * H, 2 * W, 3), np.uint8)
    big[:, :W] = (255, 0, 0)
    m.add_cloud(scene_cloud(np.random.default_rng(3), robot), robot, camera_mount(), big,
                CAMERA, camera_mount())
    m.snapshot(0, robot)
    s = Snapshot.from_row(m.finish().table.to_pylist()[0])
    assert s.lookup("feat_0", 1.2, 0.6) == pytest.approx(1.0)
    assert s.lookup("feat_0", 1.2, -0.6) == pytest.approx(0.0)


def test_image_without_extractor_is_ignored_and_counted() -> None:
    m = GridMapper(cfg_with())
    robot = pose(0.0, 0.0, 0.0)
    m.add_cloud(scene_cloud(np.random.default_rng(4), robot), robot, camera_mount(),
                uniform_image((1, 2, 3)), CAMERA, camera_mount())
    assert m.finish().stats["images_ignored"] == 1


def test_image_without_camera_is_an_error() -> None:
    m = GridMapper(cfg_with(), FakeExtractor())
    robot = pose(0.0, 0.0, 0.0)
    with pytest.raises(StageError, match="without its camera model"):
        m.add_cloud(scene_cloud(np.random.default_rng(5), robot), robot, camera_mount(),
                    uniform_image((1, 2, 3)))


def test_bad_transform_is_an_error() -> None:
    m = GridMapper(cfg_with())
    cloud = scene_cloud(np.random.default_rng(6), np.eye(4), stamp=77)
    with pytest.raises(MessageError, match=r"stamp 77 ns.*odom_T_base must be a finite 4x4"):
        m.add_cloud(cloud, np.eye(3), camera_mount())


def test_empty_clouds_are_counted_and_all_empty_is_an_error() -> None:
    m = GridMapper(cfg_with())
    empty = Cloud("cam", 1, np.zeros((0, 3), np.float32), None, 5)
    m.add_cloud(empty, np.eye(4), np.eye(4))
    m.add_cloud(scene_cloud(np.random.default_rng(7), np.eye(4)), np.eye(4), camera_mount())
    st = m.finish().stats
    assert st["clouds_empty"] == 1
    assert st["points_nan"] == 5
    m2 = GridMapper(cfg_with())
    m2.add_cloud(empty, np.eye(4), np.eye(4))
    with pytest.raises(MessageError, match="all 1 point clouds on topic "
                                           "/camera/depth/color/points are empty"):
        m2.finish()


def test_no_clouds_and_all_filtered_are_errors() -> None:
    with pytest.raises(StageError, match="no point cloud was received on topic"):
        GridMapper(cfg_with()).finish()
    m = GridMapper(cfg_with())
    far = Cloud("cam", 1, np.full((10, 3), 50.0, np.float32), None, 0)
    m.add_cloud(far, np.eye(4), np.eye(4))
    with pytest.raises(MessageError, match="10 outside range"):
        m.finish()


def _pc2(fields: list[str], points: np.ndarray) -> SimpleNamespace:
    f = [SimpleNamespace(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate(fields)]
    data = np.frombuffer(points.astype("<f4").tobytes(), np.uint8)
    return SimpleNamespace(
        header=SimpleNamespace(frame_id="cam", stamp=SimpleNamespace(sec=3, nanosec=0)),
        fields=f, is_bigendian=False, width=len(points), height=1,
        point_step=4 * len(fields), row_step=4 * len(fields) * len(points), data=data)


def test_cloud_without_xyz_fields_is_refused() -> None:
    msg = _pc2(["x", "y", "intensity"], np.zeros((3, 3)))
    with pytest.raises(MessageError, match="has no z field"):
        pointcloud2(msg)


def test_nan_points_dropped_in_decode_and_counted() -> None:
    pts = np.array([[1.0, 0.0, -0.5], [np.nan, 0.0, 0.0], [2.0, np.inf, 0.0], [2.0, 0.1, -0.5]])
    cloud = pointcloud2(_pc2(["x", "y", "z"], pts))
    assert cloud.n_nonfinite == 2
    assert len(cloud.xyz) == 2
    m = GridMapper(cfg_with())
    m.add_cloud(cloud, np.eye(4), np.eye(4))
    st = m.finish().stats
    assert st["points_nan"] == 2
    assert st["points_in"] == 2
    assert st["points_kept"] == 2


class BrokenExtractor(FakeExtractor):
    """A backbone that fails on its second batch."""

    def latent_grids(self, images: list[np.ndarray]) -> np.ndarray:
        if self.batches:
            raise StageError("backbone failed on batch 2")
        return super().latent_grids(images)


def test_an_error_on_the_worker_thread_reaches_the_pass_and_stops_the_worker() -> None:
    rng = np.random.default_rng(2)
    m = GridMapper(cfg_with(visual__batch_size=1, visual__overlap=True), BrokenExtractor())
    robot = pose(0.0, 0.0, 0.0)
    for i in range(2):  # batch 1 done on the worker; batch 2 sent there, fails in flight
        m.add_cloud(scene_cloud(rng, robot, i), robot, camera_mount(),
                    uniform_image((9, 9, 9)), CAMERA, camera_mount())
    with pytest.raises(StageError, match="batch 2"):
        m.finish()
    assert m._pool is None


@pytest.mark.parametrize("overlap", [False, True])
def test_heap_released_every_few_batches_without_changing_a_value(
        monkeypatch: pytest.MonkeyPatch, overlap: bool) -> None:
    """Every TRIM_EVERY_BATCHES backbone batches the free heap goes back to the OS, on whichever
    thread ran the batch; the snapshots are the same with and without it."""
    calls: list[str] = []
    monkeypatch.setattr(mapper_mod, "TRIM_EVERY_BATCHES", 2)

    def run(release: Any) -> list[dict[str, Any]]:
        monkeypatch.setattr(mapper_mod, "release_free_heap", release)
        rng = np.random.default_rng(3)
        m = GridMapper(cfg_with(visual__batch_size=1, visual__overlap=overlap), FakeExtractor())
        robot = pose(0.0, 0.0, 0.0)
        for i in range(5):
            m.add_cloud(scene_cloud(rng, robot, i), robot, camera_mount(),
                        uniform_image((10 * i, 20, 30)), CAMERA, camera_mount())
            m.snapshot(i, robot)
        rows: list[dict[str, Any]] = m.finish().table.to_pylist()
        return rows

    def counting() -> bool:
        calls.append(threading.current_thread().name)
        return True

    with_release = run(counting)
    assert len(calls) == 2  # batches 2 and 4 of 5
    without = run(lambda: True)
    np.testing.assert_equal(with_release, without)  # NaN (unseen cells) equal to NaN


def test_release_free_heap_runs_here() -> None:
    from ctl_data.heap import release_free_heap

    assert release_free_heap() in (True, False)  # True on glibc, False elsewhere
    if platform.libc_ver()[0] == "glibc":
        assert release_free_heap() is True


def test_spilled_snapshots_with_deferred_feature_crops_are_the_same_bits(tmp_path: Path) -> None:
    """Issue 30: with ``spill_rows`` the snapshots go to disk in row groups once final; their
    feature crops are replayed after the backbone's batch (of 4, on the worker thread), so a
    row group waits for them: the file read back is the same bits as without spilling."""
    import pyarrow.parquet as pq

    cfg = cfg_with(visual__batch_size=4, elevation__size=3.0, visual__overlap=True)
    tables = []
    for spill in (None, 3):
        rng = np.random.default_rng(5)
        m = GridMapper(cfg, FakeExtractor(delay_s=0.02), spill_rows=spill)
        for i in range(11):
            img = uniform_image((40 * (i % 5), 255 - 20 * i, 90))
            robot = pose(0.45 * np.sin(i / 2.0) + 0.08 * i, 0.1 * i, 0.2 * np.sin(i))
            m.add_cloud(scene_cloud(rng, robot, i), robot, camera_mount(), img, CAMERA,
                        camera_mount())
            m.snapshot(i * 500_000_000, robot)
        res = m.finish()
        path = tmp_path / f"g{spill}.parquet"
        write_table(res.table, path, "gridmaps", extra_fields=res.extra_fields)
        tables.append(read_table(path, "gridmaps"))
    assert pq.ParquetFile(tmp_path / "g3.parquet").metadata.num_row_groups == 4
    assert tables[0].column_names == tables[1].column_names
    for name in tables[0].column_names:
        a, b = (t.column(name).combine_chunks() for t in tables)
        flat = [x.values if hasattr(x, "values") else x for x in (a, b)]
        assert flat[0].to_numpy().tobytes() == flat[1].to_numpy().tobytes(), name
    assert np.isfinite(np.asarray(tables[1].column("feat_0").to_pylist(), float)).any()
