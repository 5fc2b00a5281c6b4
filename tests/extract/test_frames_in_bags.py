"""Clouds placed through the bag's tf tree (ctl_data/tf.py in the bag pass): a sensor reached
through dynamic /tf links gives the maps the static tree gives; a tree that covers only part of
the bag places what it can and says which clouds it could not."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, cast

import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from rosbags.typesys import Stores, get_typestore

from ctl_data.bags import open_bag
from ctl_data.bags.decode import CameraModel, tf_transforms
from ctl_data.bags.writer import McapBagWriter
from ctl_data.config import TopicsConfig
from ctl_data.errors import TransformError
from ctl_data.extract import extract_bag
from ctl_data.extract.bag_pass import BagPass
from ctl_data.extract.run import ExtractResult
from ctl_data.frames import transform_matrix
from ctl_data.pipeline_file import load_pipeline
from ctl_data.sim.messages import MessageFactory
from tests.conftest import SimBags

GEO = ["topics.image=null", "contacts.layers=[geo_trav]"]
STAGES = ["traction", "elevation", "snapshots", "contacts"]


@pytest.fixture(scope="module")
def bag(sim_bags: SimBags) -> Path:
    return sim_bags.get("park", 8, seed=1)


@pytest.fixture(scope="module")
def ref(bag: Path, tmp_path_factory: pytest.TempPathFactory) -> ExtractResult:
    """The bag as simulated (its camera on tf_static), geometry only."""
    return extract_bag(bag, load_pipeline("sim", GEO), tmp_path_factory.mktemp("ref"), STAGES)


def _static(bag: Path) -> tuple[str, str, np.ndarray]:
    with open_bag(bag) as b:
        for _, _, _, msg in b.messages(["/tf_static"]):
            (parent, child, m), = tf_transforms(msg)
            return parent, child, m
    raise AssertionError("no tf_static")


def _rewrite(bag: Path, out: Path, start_s: float = 0.0) -> Path:
    """``bag`` with its tf_static ``base_link -> camera`` split in two: ``base_link -> mount``
    (the translation) on /tf at 50 Hz from ``start_s`` into the bag, ``mount -> camera`` (the
    rotation) on /tf_static."""
    parent, child, m = _static(bag)
    mf = MessageFactory(get_typestore(Stores.ROS2_HUMBLE).types)
    trans, rot = np.eye(4), np.eye(4)
    trans[:3, 3] = m[:3, 3]
    rot[:3, :3] = m[:3, :3]
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(bag, "rb") as fh, McapBagWriter(out, compression="lz4") as w:
        w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        first = None
        for schema, channel, msg in make_reader(fh).iter_messages(log_time_order=True):
            if schema is None:
                continue
            if first is None:
                first = msg.log_time
                w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latched=True)
                w.write("/tf_static", first, mf.tf_static(first, "mount", child, rot))
                t = first + int(start_s * 1e9)
                while t < first + 20_000_000_000:
                    w.write("/tf", t, mf.tf_static(t, parent, "mount", trans))
                    t += 20_000_000
            if channel.topic == "/tf_static":
                continue
            w.add_topic(channel.topic, schema.name,
                        latched="offered_qos_profiles" in channel.metadata)
            w.write_raw(channel.topic, msg.log_time, msg.data)
    return out


def test_a_sensor_behind_dynamic_links_maps_as_the_static_tree(bag: Path, ref: ExtractResult,
                                                               tmp_path: Path) -> None:
    cfg = load_pipeline("sim", GEO)
    res = extract_bag(_rewrite(bag, tmp_path / "dyn" / "park.mcap"), cfg, tmp_path / "dyn_out",
                      STAGES)
    frames = res.manifest["products"]["gridmaps"]["frames"]
    assert frames["tf"] == "/tf"
    assert "mount" in frames["tree"]
    assert frames["clouds_outside_tf"] == 0
    a = pq.read_table(ref.out_dir / "gridmaps.parquet")
    b = pq.read_table(res.out_dir / "gridmaps.parquet")
    assert a.num_rows == b.num_rows
    for col in ("elevation", "geo_trav"):
        x = np.asarray(a.column(col).combine_chunks().flatten())
        y = np.asarray(b.column(col).combine_chunks().flatten())
        np.testing.assert_allclose(x, y, atol=1e-5, equal_nan=True)
    assert (ref.manifest["products"]["contacts"]["rows"]
            == res.manifest["products"]["contacts"]["rows"])


def test_a_tree_that_starts_late_places_what_it_can(bag: Path, tmp_path: Path) -> None:
    cfg = load_pipeline("sim", GEO)
    res = extract_bag(_rewrite(bag, tmp_path / "late" / "park.mcap", start_s=4.0), cfg,
                      tmp_path / "out", STAGES)
    frames = res.manifest["products"]["gridmaps"]["frames"]
    assert frames["clouds_outside_tf"] > 0
    # the first clouds came while the frame was not connected yet: given up after 2 s
    assert re_match(r"no transform from frame 'base_link' to 'camera_color_optical_frame': "
                    r"they are not connected \(tf has: camera_color_optical_frame -> \(nothing\)"
                    r"|mount -> camera_color_optical_frame; odom -> base_link\).* \(cloud on "
                    r"/camera/depth/color/points at stamp \d+ ns\)$",
                    frames["first_miss"]["clouds_outside_tf"])
    stats = res.manifest["products"]["gridmaps"]["stats"]
    assert stats["clouds"] > 0  # the later clouds were fused
    # a tree that never reaches the clouds: stopped, with the reason
    with pytest.raises(TransformError, match=r"none of the \d+ clouds could be placed in the "
                       r"robot frame 'base_link': .*: no transform from frame 'base_link' to "
                       r"'camera_color_optical_frame': they are not connected"):
        extract_bag(_rewrite(bag, tmp_path / "never" / "park.mcap", start_s=19.0), cfg,
                    tmp_path / "out2", STAGES)
    assert not (tmp_path / "out2" / "gridmaps.parquet").exists()


def re_match(pattern: str, text: str | None) -> bool:
    import re

    return text is not None and re.search(pattern, text) is not None


def test_manifest_records_the_frames(ref: ExtractResult) -> None:
    manifest = json.loads((ref.out_dir / "manifest.json").read_text())
    frames = manifest["products"]["gridmaps"]["frames"]
    assert (frames["world"], frames["robot"]) == ("odom", "base_link")
    assert frames["tf_static"] == "/tf_static"
    assert frames["tf"] is None
    assert frames["tree"] == "odom -> base_link, camera_color_optical_frame"
    assert frames["clouds_in_world_frame"] == 0


def test_a_camera_is_placed_at_its_image_stamp() -> None:
    """The mapper places a cloud's points with the robot pose at the cloud's stamp; an image
    taken 0.1 s later, the robot driving at 1 m/s, sees them from 0.1 m further on."""

    from types import SimpleNamespace

    p = BagPass(cast(Any, SimpleNamespace(path=Path("b.mcap"), topics={})), TopicsConfig(),
                commands=False)
    p.robot = "base_link"
    p.camera = CameraModel("cam", 10, 10, np.eye(3))
    p.tf.set_static("base_link", "cam", transform_matrix((0.1, 0.0, 0.5), (0, 0, 0, 1)))
    for i in range(3):
        p.track.append(i * 100_000_000, (0.1 * i, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))
    same = p._camera_at(100_000_000, 100_000_000)
    later = p._camera_at(200_000_000, 100_000_000)
    assert same is not None
    assert later is not None
    np.testing.assert_allclose(same[:3, 3], [0.1, 0.0, 0.5])
    np.testing.assert_allclose(later[:3, 3], [0.2, 0.0, 0.5], atol=1e-12)
