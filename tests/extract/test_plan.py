"""Planning from the products table: which products and stages a bag gets, the skip reasons the
manifest records, and the errors for what --stages asks of a bag that lacks it."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from ctl_data.bags import open_bag
from ctl_data.errors import StageError, TopicError
from ctl_data.extract import extract_bag, parse_stages, plan_stages
from ctl_data.extract.products import PRODUCTS, STAGES
from ctl_data.extract.views import Plan
from ctl_data.pipeline_file import load_pipeline
from tests.conftest import SimBags

IMAGE = "/camera/color/image_raw/compressed"
INFO = "/camera/color/camera_info"
CLOUD = "/camera/depth/color/points"
GEO_ONLY = ["contacts.layers=[geo_trav]"]
NO_FEATURES = f"no topic {IMAGE} in the bag: feature layers are absent"
FIX = r"; add the visual stage, or read geometry only: --set 'contacts\.layers=\[geo_trav\]'$"


@pytest.fixture(scope="module")
def bag(sim_bags: SimBags) -> Path:
    return sim_bags.get("park", 8, seed=1)  # the one tests/extract uses


@pytest.fixture(scope="module")
def no_camera(sim_bags: SimBags, bag: Path) -> Path:
    return sim_bags.without(bag, IMAGE, INFO)


@pytest.fixture(scope="module")
def no_cloud(sim_bags: SimBags, bag: Path) -> Path:
    return sim_bags.without(bag, CLOUD)


def _plan(path: Path, stages: str | None = None, sets: list[str] | None = None) -> Plan:
    with open_bag(path) as b:
        return plan_stages(load_pipeline("sim", sets or []), b, parse_stages(stages))


def _missing(path: Path, key: str, topic: str) -> str:
    """The exact TopicError text for ``key`` naming ``topic``, absent from the bag at ``path``."""
    return (rf"^{re.escape(str(path))}: {re.escape(key)} '{re.escape(topic)}' is not in the bag; "
            rf"the bag has: /.*\. Use --set {re.escape(key)}=/your/topic$")


def test_every_input_there_plans_everything(bag: Path) -> None:
    plan = _plan(bag)
    assert plan.products == ["traction", "gridmaps", "contacts"]
    assert plan.stages == set(STAGES)
    assert plan.skipped == {}
    plan = _plan(bag, "traction,elevation")
    assert plan.products == ["traction", "gridmaps"]
    assert plan.stages == {"traction", "elevation", "snapshots"}  # snapshots come with the maps
    assert plan.skipped == {}  # visual was not asked for


def test_bag_without_camera(no_camera: Path) -> None:
    with open_bag(no_camera) as b:
        assert IMAGE not in b.topics
        assert CLOUD in b.topics
    plan = _plan(no_camera, sets=GEO_ONLY)
    assert plan.products == ["traction", "gridmaps", "contacts"]
    assert plan.stages == {"traction", "elevation", "snapshots", "contacts"}
    assert plan.skipped == {"visual": NO_FEATURES}
    # the sim pipeline's layers (geo_trav, elevation_rel, feat_*) without the camera: the
    # contacts read geometry only, and the plan says why (the manifest records it as "adjusted")
    plan = _plan(no_camera)
    assert plan.products == ["traction", "gridmaps", "contacts"]
    assert plan.config is not None
    assert plan.config.contacts.layers == ["geo_trav", "elevation_rel"]
    assert plan.adjusted == {"contacts.layers": {
        "value": ["geo_trav", "elevation_rel"],
        "why": f"{NO_FEATURES}; the wheel contacts read geo_trav, elevation_rel only"}}
    # feature layers only: nothing geometric to fall back to, refused with the reason
    with pytest.raises(StageError, match=rf"^{re.escape(str(no_camera))}: contacts\.layers has "
                       rf"feat_0 but {re.escape(NO_FEATURES)}{FIX}"):
        _plan(no_camera, sets=["contacts.layers=[feat_0]"])
    # --stages visual asks for the camera: an error naming the key, not a skip
    with pytest.raises(TopicError, match=_missing(no_camera, "topics.image", IMAGE)):
        _plan(no_camera, "visual")
    # a stage selection without visual: feature layers refused, the stage named
    with pytest.raises(StageError, match=rf"^{re.escape(str(no_camera))}: contacts\.layers has "
                       rf"feat_0, feat_1, feat_2 but the visual stage is not selected{FIX}"):
        _plan(no_camera, "traction,elevation,snapshots,contacts")


def test_bag_without_camera_info(sim_bags: SimBags, bag: Path) -> None:
    path = sim_bags.without(bag, INFO)
    plan = _plan(path, sets=GEO_ONLY)
    assert plan.skipped == {"visual": f"no topic {INFO} in the bag: feature layers are absent"}
    with pytest.raises(TopicError, match=_missing(path, "topics.camera_info", INFO)):
        _plan(path, "visual")


def test_bag_without_cloud(no_cloud: Path, tmp_path: Path) -> None:
    why = f"no topic {CLOUD} in the bag (point clouds are needed for the gridmaps)"
    skipped = dict.fromkeys(("elevation", "visual", "snapshots", "contacts"), why)
    plan = _plan(no_cloud)  # feature layers or not: contacts are skipped with the maps
    assert plan.products == ["traction"]
    assert plan.stages == {"traction"}
    assert plan.skipped == skipped
    res = extract_bag(no_cloud, load_pipeline("sim"), tmp_path / "ex", None)
    assert res.ran == ["traction"]
    manifest = json.loads((tmp_path / "ex" / "manifest.json").read_text())
    assert manifest["skipped"] == skipped
    assert list(manifest["products"]) == ["traction"]
    unset = "topics.cloud is not set (point clouds are needed for the gridmaps)"
    assert _plan(no_cloud, sets=["topics.cloud=null"]).skipped == dict.fromkeys(skipped, unset)
    # any --stages that needs the maps requires the cloud
    for stages in ("elevation", "snapshots", "contacts", "traction,visual"):
        with pytest.raises(TopicError, match=_missing(no_cloud, "topics.cloud", CLOUD)):
            _plan(no_cloud, stages)
    assert _plan(no_cloud, "traction").products == ["traction"]


def test_odometry_always_commands_with_traction(sim_bags: SimBags, bag: Path) -> None:
    no_cmd = sim_bags.without(bag, "/cmd_vel")
    for stages in (None, "traction", "contacts"):
        with pytest.raises(TopicError, match=_missing(no_cmd, "topics.cmd", "/cmd_vel")):
            _plan(no_cmd, stages, GEO_ONLY)
    assert _plan(no_cmd, "elevation,visual").products == ["gridmaps"]
    no_odom = sim_bags.without(bag, "/odom")
    for stages in (None, "traction", "elevation"):
        with pytest.raises(TopicError, match=_missing(no_odom, "topics.odom", "/odom")):
            _plan(no_odom, stages)


def test_a_present_topic_of_the_wrong_type_is_an_error_not_a_skip(bag: Path) -> None:
    with pytest.raises(TopicError, match=r"topic /odom \(topics\.cloud\) has type "
                       r"nav_msgs/msg/Odometry, expected one of sensor_msgs/msg/LaserScan, "
                       r"sensor_msgs/msg/PointCloud2$"):
        _plan(bag, sets=["topics.cloud=/odom"])
    with pytest.raises(TopicError, match=r"topic /odom \(topics\.image\) has type "
                       r"nav_msgs/msg/Odometry, expected one of "
                       r"sensor_msgs/msg/CompressedImage, sensor_msgs/msg/Image$"):
        _plan(bag, sets=["topics.image=/odom"])


def test_the_table_declares_every_input() -> None:
    by_name = {p.name: p for p in PRODUCTS}
    assert [n.key for n in by_name["traction"].needs] == ["topics.odom", "topics.cmd"]
    assert [(n.key, n.skip is not None) for n in by_name["gridmaps"].needs] == \
        [("topics.odom", False), ("topics.cloud", True)]
    (visual,) = by_name["gridmaps"].optional
    assert visual.name == "visual"
    assert [n.key for n in visual.needs] == ["topics.image", "topics.camera_info"]
    assert by_name["contacts"].needs == ()  # it reads the other products' files
    assert by_name["contacts"].check is not None
    assert [p.name for p in PRODUCTS if p.reads_bag] == ["traction", "gridmaps"]
