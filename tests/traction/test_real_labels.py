"""Traction labels of the real Neato drives (../shared/realdata, flat indoor floors: the true
traction is about 1): steady driving is labelled about 1 whatever the controller did, once the
drive (dead time, capped wheel speeds, held commands, reversing) is modelled; what the bag
cannot say directly is flagged. The 2024 drives with pipelines/neato.yaml, the 2022 ones with
the pipeline init-pipeline writes for each (another robot: a shorter lag). Skipped where the
recordings are absent. Numbers before and after: experiments/results/real_labels.json."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow.parquet as pq
import pytest
import yaml

from ctl_data.extract import extract_bag
from ctl_data.init_pipeline import draft_text
from ctl_data.pipeline_file import load_pipeline, pipeline_from_dict
from tests.conftest import SHARED

REAL = SHARED / "realdata"
NEATO = ("drive_square", "finite-state-controller", "obstacle-avoider", "person_follower",
         "test-bag")
NEATO_2022 = ("drive_square_demo", "person_follower_demo", "test_drive")


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real recording not found at {path}")
    return path


def _labels(bag: Path, cfg: Any, out: Path) -> tuple[pd.DataFrame, dict[str, Any]]:
    res = extract_bag(bag, cfg, out, ["traction"])
    return (pq.read_table(out / "states.parquet").to_pandas(),
            res.manifest["products"]["traction"]["stats"])


@pytest.fixture(scope="module")
def neato(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[pd.DataFrame, Any]]:
    _need(REAL / "neato")
    cfg = load_pipeline("neato")
    root = tmp_path_factory.mktemp("labels")
    return {b: _labels(_need(REAL / "neato" / b), cfg, root / b) for b in NEATO}


def _straight(s: pd.DataFrame, deadband: float = 0.03) -> pd.Series:
    return s.observable_x & (s.v_cmd >= deadband) & (s.w_cmd.abs() < 0.05)


@pytest.mark.parametrize("name", ["drive_square", "finite-state-controller"])
def test_straight_driving_on_the_flat_floor_is_about_one(neato: dict[str, Any],
                                                         name: str) -> None:
    s, stats = neato[name]
    straight = _straight(s)
    assert straight.sum() > 40
    # the issue: 0.97 and 0.75 (every start read as slip: the wheels follow 0.46 s late)
    assert 0.95 <= s.xi_x[straight].median() <= 1.03
    assert (s.xi_x[s.observable_x] < 0.5).mean() < 0.02
    assert (s.xi_z[s.observable_z] < 0).mean() < 0.02  # the issue: 0 % and 14 %
    assert not [w for w in stats["warnings"] if "late" in w]  # neato.yaml has the lag


@pytest.mark.parametrize("name", ["obstacle-avoider", "person_follower"])
def test_saturated_drives_are_flagged_and_labelled_against_the_reachable_speed(
        neato: dict[str, Any], name: str) -> None:
    s, stats = neato[name]
    flags = stats["flags"]
    # v_cmd 0.5 m/s with turns up to 3.14 rad/s: the wheels are capped at 0.3 m/s
    assert flags["share_of_moving"]["saturated_x"] > 0.7
    assert any("dominated by" in w for w in stats["warnings"])
    assert 0.85 <= s.xi_x[s.observable_x].median() <= 1.15  # the issue: 80 % of samples < 0.5
    assert (s.xi_x[s.observable_x] < 0.5).mean() < 0.02


def test_reversing_and_held_commands_of_the_teleop_drive(neato: dict[str, Any]) -> None:
    s, stats = neato["test-bag"]
    back = s.observable_x & (s.v_cmd <= -0.03)
    assert back.sum() > 20
    assert 0.85 <= s.xi_x[back].median() <= 1.15  # clip_reverse gave 0.03-0.08
    # the teleop node publishes only while a key is held; the robot keeps moving
    assert s.cmd_held.sum() > 10
    assert (s.v_cmd[s.cmd_held] != 0).any()
    assert stats["flags"]["share_of_moving"]["cmd_held"] > 0.05


def test_init_pipeline_measures_the_neato_drive() -> None:
    _, text = draft_text(_need(REAL / "neato" / "drive_square"), "n", "n")
    t = yaml.safe_load(text)["traction"]
    assert 0.4 <= t["actuator_delay_v"] <= 0.52
    assert 0.4 <= t["actuator_delay_w"] <= 0.52
    assert "reachable_v" not in t  # drive_square never asks more than the drive does
    _, text = draft_text(_need(REAL / "neato" / "obstacle-avoider"), "n", "n")
    t = yaml.safe_load(text)["traction"]
    assert t["reachable_shape"] == "wheels"
    assert 0.24 <= t["reachable_v"] <= 0.32


@pytest.mark.parametrize("name", NEATO_2022)
def test_the_2022_drives_with_their_own_init_pipeline(name: str, tmp_path: Path) -> None:
    bag = _need(REAL / "neato2022" / name)
    _, text = draft_text(bag, name, name)
    cfg = pipeline_from_dict(yaml.safe_load(text))
    assert cfg.traction.actuator_delay_v + cfg.traction.actuator_tau_v < 0.4  # not the 2024 0.5
    s, _ = _labels(bag, cfg, tmp_path / "ex")
    straight = _straight(s, cfg.traction.deadband)
    assert straight.sum() > 30
    assert 0.9 <= s.xi_x[straight].median() <= 1.1
