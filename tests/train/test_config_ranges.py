"""Every numeric train setting is finite and bounded: one ConfigError naming the dotted key."""

from __future__ import annotations

import annotated_types as at
import pytest

from ctl_data.errors import ConfigError
from ctl_data.train.config import TrainConfig, build_train_config
from tests.test_config_ranges import _walk

# list-valued numbers bounded by a field validator rather than Field(le=...)
BY_VALIDATOR = {"ensemble.hidden", "recall.hidden"}


def test_every_numeric_train_setting_has_an_upper_bound() -> None:
    unbounded = [key for key, f in _walk(TrainConfig) if key not in BY_VALIDATOR
                 and not any(isinstance(m, (at.Le, at.Lt)) for m in f.metadata)]
    assert not unbounded, f"numeric train settings without a range: {unbounded}"


@pytest.mark.parametrize(("override", "match"), [
    ("train.method.tau=.nan", r"train\.method\.tau.*finite"),
    ("train.lr=.inf", r"train\.lr.*finite"),
    ("train.ensemble.members=100000", r"train\.ensemble\.members.*less than or equal"),
    ("train.ensemble.hidden=[16, 1000000]", r"train\.ensemble\.hidden.*<= 4096"),
    ("train.recall.num_recall=1000", r"train\.recall\.num_recall.*less than or equal"),
])
def test_bad_train_values_are_refused_by_key(override: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        build_train_config("quick", [override])


def test_presets_are_within_the_ranges() -> None:
    for budget in ("paper", "quick", "benchmark"):
        assert build_train_config(budget).budget == budget
