from __future__ import annotations

from pathlib import Path

import pytest

from ctl_data.config import PipelineConfig
from ctl_data.errors import ConfigError
from ctl_data.overrides import parse_overrides
from ctl_data.pipeline_file import load_pipeline, pipeline_from_dict
from tests.conftest import section_hash


def test_shipped_pipelines_load() -> None:
    for name in ("sim", "jackal"):
        cfg = load_pipeline(name)
        assert isinstance(cfg, PipelineConfig)
        assert len(cfg.robot.wheel_offsets) == 4
    assert load_pipeline("jackal").topics.odom == "/dlio/odom_node/odom"


def test_override_sets_value_and_changes_hash() -> None:
    a = load_pipeline("sim")
    b = load_pipeline("sim", ["topics.odom=/x", "traction.r_xi=5"])
    assert b.topics.odom == "/x"
    assert b.traction.r_xi == 5.0
    assert a.hash() != b.hash()
    # a stage keyed on other sections does not see the change
    assert section_hash(a, ["elevation"]) == section_hash(b, ["elevation"])
    assert section_hash(a, ["traction"]) != section_hash(b, ["traction"])


def test_unknown_override_key_is_named() -> None:
    with pytest.raises(ConfigError, match=r"unknown key 'traction\.bogus'"):
        load_pipeline("sim", ["traction.bogus=1"])
    with pytest.raises(ConfigError, match=r"unknown key 'nosuchsection'"):
        load_pipeline("sim", ["nosuchsection.a=1"])


def test_bad_value_is_named() -> None:
    with pytest.raises(ConfigError, match=r"traction\.q"):
        load_pipeline("sim", ["traction.q=[1, 2]"])
    with pytest.raises(ConfigError, match=r"visual\.image_size"):
        load_pipeline("sim", ["visual.image_size=[100, 100]"])
    with pytest.raises(ConfigError, match=r"expected dotted\.key=value"):
        parse_overrides(["no-equals-sign"])


def test_unknown_key_in_yaml_file(tmp_path: Path) -> None:
    p = tmp_path / "p.yaml"
    p.write_text("name: x\nelevation:\n  resolutoin: 0.1\n")
    with pytest.raises(ConfigError, match=r"unknown key 'elevation\.resolutoin'"):
        load_pipeline(p)


def test_missing_pipeline_file() -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_pipeline("/no/such/pipeline.yaml")


def test_round_trip_through_dict() -> None:
    cfg = load_pipeline("sim")
    again = pipeline_from_dict(cfg.to_dict())
    assert again.hash() == cfg.hash()
