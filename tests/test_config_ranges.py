"""Every numeric pipeline setting is finite and bounded, and what a setting would allocate is
checked before it is: one ConfigError naming the dotted key, at load time."""

from __future__ import annotations

import typing

import annotated_types as at
import pytest
from pydantic import BaseModel
from typer.testing import CliRunner

from ctl_data.cli import data_app
from ctl_data.config import PipelineConfig
from ctl_data.errors import ConfigError
from ctl_data.pipeline_file import load_pipeline

# numeric settings bounded by a field validator rather than Field(le=...): each is tried below
BY_VALIDATOR = {"robot.wheel_offsets", "robot.v_limits", "robot.w_limits", "traction.p0",
                "traction.q", "traction.r", "elevation.height_band",
                "elevation.geo_trav.weights", "visual.image_size", "dataset.fractions",
                "extrinsics.*.translation", "extrinsics.*.rotation"}


def _numeric(tp: typing.Any) -> bool:
    if tp in (int, float):
        return True
    return any(_numeric(a) for a in typing.get_args(tp) if a is not type(None))


def _walk(model: type[BaseModel], prefix: str = "") -> typing.Iterator[tuple[str, typing.Any]]:
    for name, f in model.model_fields.items():
        key = prefix + name
        ann = f.annotation
        sub = [a for a in (ann, *typing.get_args(ann)) if isinstance(a, type)
               and issubclass(a, BaseModel)]
        if sub:
            yield from _walk(sub[0], key + (".*." if ann is not sub[0] else "."))
        elif _numeric(ann) and ann is not bool:
            yield key, f


def test_every_numeric_setting_has_an_upper_bound() -> None:
    unbounded = []
    for key, f in _walk(PipelineConfig):
        if key in BY_VALIDATOR:
            continue
        if not any(isinstance(m, (at.Le, at.Lt)) for m in f.metadata):
            unbounded.append(key)
    assert not unbounded, f"numeric settings without a range: {unbounded}"
    assert {k for k, _ in _walk(PipelineConfig)} >= BY_VALIDATOR


@pytest.mark.parametrize(("override", "match"), [
    ("traction.max_gap=.inf", r"key 'traction\.max_gap': Input should be a finite number"),
    ("traction.q=[1, 1, 1, 1, 1, .nan, 1]", r"key 'traction\.q\.5': Input should be a finite"),
    ("traction.r=[1, 1, 1, 1, .inf]", r"key 'traction\.r\.4': Input should be a finite"),
    ("robot.wheel_offsets=[[.nan, 0], [0, 0], [0, 0], [0, 0]]",
     r"key 'robot\.wheel_offsets\.0\.0': Input should be a finite"),
    ("dataset.fractions=[.nan, 0.5, 0.5]", r"key 'dataset\.fractions\.0'"),
    ("elevation.resolution=1e-5", r"key 'elevation\.resolution': .*greater than or equal"),
    ("elevation.resolution=0.001", r"key 'elevation': .*20000 cells a side, more than 1024 "
     r"\(the map would take about 80\.0 GB\)"),
    ("snapshots.size=1e5", r"key 'snapshots\.size': Input should be less than or equal to 1000"),
    ("snapshots.size=100", r"snapshots\.size / elevation\.resolution = 100 / 0\.25 = 400 cells"),
    ("snapshots.rate_hz=1e7", r"key 'snapshots\.rate_hz': .*less than or equal to 100"),
    ("traction.rate_hz=1e9", r"key 'traction\.rate_hz'"),
    ("traction.q=[1, 1, 1, 1, 1, 1e9, 1]", r"key 'traction\.q': .*values in \(0, 1e6\]"),
    ("robot.v_limits=[0, 1e9]", r"key 'robot\.v_limits': .*within \+-50"),
    ("elevation.height_band=[-1e9, 1]", r"key 'elevation\.height_band'"),
    ("elevation.geo_trav.weights=[1e9, 0, 0]", r"key 'elevation\.geo_trav\.weights'"),
    ("visual.image_size=[14000, 14]", r"key 'visual\.image_size'.*up to 1120"),
    ("extrinsics={cam: {translation: [1e9, 0, 0]}}", r"key 'extrinsics\.cam\.translation'"),
    ("extrinsics={cam: {rotation: [0, 0, 0, 0]}}",
     r"key 'extrinsics\.cam\.rotation': .*non-zero norm"),
    ("dataset.seed=-1", r"key 'dataset\.seed': .*greater than or equal to 0"),
    ("visual.seed=4294967296", r"key 'visual\.seed'"),
    ("contacts.window=1e9", r"key 'contacts\.window'"),
])
def test_out_of_range_is_named(override: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_pipeline("sim", [override])


def test_cli_answers_with_one_line() -> None:
    for override in ("traction.max_gap=.inf", "elevation.resolution=1e-5", "snapshots.size=1e5",
                     "snapshots.rate_hz=1e7", "traction.q=[1,1,1,1,1,.nan,1]"):
        r = CliRunner().invoke(data_app, ["extract", "no-such.mcap", "--set", override])
        assert r.exit_code == 1, r.output
        assert r.output.startswith("error: "), r.output
        assert r.output.count("\n") == 1, r.output
        assert override.split("=")[0] in r.output


def test_in_range_values_still_load() -> None:
    cfg = load_pipeline("sim", ["traction.max_gap=60", "snapshots.rate_hz=100",
                                "elevation.resolution=0.02", "snapshots.size=2.5",
                                "extrinsics={cam: {rotation: [0, 0, 0, 2]}}"])
    assert cfg.snapshots.rate_hz == 100
    with pytest.raises(ValueError, match="finite"):  # the model itself, not only the loader
        PipelineConfig.model_validate({"traction": {"max_gap": float("inf")}})
