"""The one --set engine, on both of its users: the pipeline config and the train config."""

from __future__ import annotations

import pytest

from ctl_data.config import PipelineConfig
from ctl_data.errors import ConfigError
from ctl_data.nav.config import build_nav_config
from ctl_data.overrides import apply_overrides, parse_overrides, validate
from ctl_data.pipeline_file import load_pipeline, pipeline_from_dict
from ctl_data.train.config import TrainConfig, build_train_config, train_config_from_dict


def test_values_are_yaml_typed() -> None:
    assert parse_overrides(["a.b=5", "c=[1, 2]", "d=null", "e=", "f=x=y", "g=true"]) == {
        "a.b": 5, "c": [1, 2], "d": None, "e": None, "f": "x=y", "g": True}
    with pytest.raises(ConfigError, match=r"--set a: value '\[1': not valid YAML"):
        parse_overrides(["a=[1"])


def test_pipeline_nested_unknown_and_bad() -> None:
    cfg = load_pipeline("sim", ["elevation.geo_trav.window=5",
                                "extrinsics.cam.translation=[1, 2, 3]"])
    assert cfg.elevation.geo_trav.window == 5
    assert cfg.extrinsics["cam"].translation == (1.0, 2.0, 3.0)
    with pytest.raises(ConfigError, match=r"--set elevation\.geo_trav\.windw: unknown key "
                                          r"'elevation\.geo_trav\.windw' \(known here: "
                                          r"rough_crit, slope_crit, step_crit, weights, window\)"):
        load_pipeline("sim", ["elevation.geo_trav.windw=5"])
    with pytest.raises(ConfigError, match=r"key 'elevation\.geo_trav\.window': Value error, "
                                          r"window must be an odd number"):
        load_pipeline("sim", ["elevation.geo_trav.window=4"])
    with pytest.raises(ConfigError, match=r"--set robot\.height\.x: 'robot\.height' is not a "
                                          "section"):
        load_pipeline("sim", ["robot.height.x=1"])
    with pytest.raises(ConfigError, match=r"^pipeline: key 'robot\.height': Input should be a "
                                          r"valid number"):  # absent: the validation names it
        pipeline_from_dict({}, ["robot.height.x=1"])


def test_train_nested_unknown_and_bad() -> None:
    cfg = build_train_config("quick", ["train.recall.hidden=[8, 8]", "train.r_budget.patience=3"])
    assert cfg.recall.hidden == [8, 8]
    assert cfg.r_budget.patience == 3
    with pytest.raises(ConfigError, match=r"--set train\.recall\.latnt: unknown key "
                                          r"'train\.recall\.latnt' \(known here: .*latent"):
        build_train_config("quick", ["train.recall.latnt=2"])
    with pytest.raises(ConfigError, match=r"--set train\.bogus: unknown key 'train\.bogus' "
                                          r"\(known here: batch_size, budget, "):
        build_train_config("quick", ["train.bogus=2"])
    with pytest.raises(ConfigError, match=r"--set: key 'train\.recall\.hidden': Value error, "
                                          r"hidden widths must be"):
        build_train_config("quick", ["train.recall.hidden=[0]"])
    with pytest.raises(ConfigError, match=r"--set lr: this command only takes train\.\* keys"):
        build_train_config("quick", ["lr=0.1"])
    with pytest.raises(ConfigError, match=r"meta\.json: unknown key 'train\.ensemble\.width'"):
        train_config_from_dict({"ensemble": {"width": 3}}, source="meta.json")


def test_one_engine_one_formatter() -> None:
    # the same engine and formatter serve both models; only the prefix differs
    data = TrainConfig().to_dict()
    apply_overrides(data, {"train.lr": 0.5}, TrainConfig, prefix="train.")
    assert validate(TrainConfig, data, "x", prefix="train.").lr == 0.5
    with pytest.raises(ConfigError, match=r"^x: key 'name': Input should be a valid string "
                                          r"\(got 3\) \(and 1 more\)$"):
        validate(PipelineConfig, {"name": 3, "robot": {"height": -1}}, "x")


@pytest.mark.parametrize("key", ["nav.mppi.temperature", "train.method.tau", "traction.r_xi"])
def test_every_config_refuses_nan_and_infinity(key: str) -> None:
    # one section base (ConfigSection) for the pipeline, train and nav configs
    build = {"nav": build_nav_config, "train": lambda o: build_train_config("quick", o)}.get(
        key.split(".")[0], lambda o: load_pipeline("sim", o))
    for value in (".nan", ".inf"):
        with pytest.raises(ConfigError, match=key.removeprefix("train.").split(".")[-1]):
            build([f"{key}={value}"])
