"""``ctl-data extract BAG`` with no ``--pipeline``: sim for a bag ``ctl-data simulate`` wrote,
the bag's own ``init-pipeline`` pipeline for any other (saved beside the outputs), never the
simulator's silently; and ``ctl-data show-labels`` on what it wrote."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from ctl_data.bags.origin import SIMULATE_METADATA, simulated
from ctl_data.cli import data_app
from ctl_data.init_pipeline import draft_text
from ctl_data.pipeline_file import load_pipeline
from tests.conftest import SimBags
from tests.test_init_pipeline import robot_bag

runner = CliRunner()


@pytest.fixture(scope="module")
def bag(sim_bags: SimBags) -> Path:
    return sim_bags.get("park", 8, seed=1)


def test_a_simulated_bag_says_so_and_gets_sim(bag: Path, tmp_path: Path) -> None:
    assert simulated(bag) == {"env": "park", "seed": "1", "duration_s": "8", "route": "0"}
    out = tmp_path / "ex"
    r = runner.invoke(data_app, ["extract", str(bag), "--out", str(out), "--stages", "traction"])
    assert r.exit_code == 0, r.output
    assert f"{out}: no --pipeline: a bag written by ctl-data simulate (env park" in r.output
    assert "pipeline sim" in r.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["pipeline"] == load_pipeline("sim").to_dict()
    assert not (out / "pipeline.yaml").exists()  # a shipped pipeline: nothing to save


def test_another_bag_gets_its_init_pipeline_saved_beside_the_outputs(tmp_path: Path) -> None:
    real = robot_bag(tmp_path / "robot")  # a rosbag2 folder of a robot: not simulated
    assert simulated(real) is None
    assert SIMULATE_METADATA not in (real / "metadata.yaml").read_text()
    out = tmp_path / "ex"
    r = runner.invoke(data_app, ["extract", str(real), "--out", str(out), "--stages", "traction",
                                 "--set", "traction.rate_hz=5"])
    assert r.exit_code == 0, r.output
    line = next(ln for ln in r.output.splitlines() if "no --pipeline" in ln)
    assert "the pipeline init-pipeline writes for it: odom /lio/odometry, cmd /cmd_vel" in line
    assert f"saved as {out / 'pipeline.yaml'}" in line
    text = (out / "pipeline.yaml").read_text()
    assert text == draft_text(real, "robot", "x")[1] + "# with --set traction.rate_hz=5\n"
    saved = load_pipeline(out / "pipeline.yaml", ["traction.rate_hz=5"])
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["pipeline"] == saved.to_dict()
    assert manifest["pipeline"]["topics"]["odom"] == "/lio/odometry"  # not sim's /odom
    assert yaml.safe_load(text)["name"] == "robot"


def test_show_labels_draws_the_states(bag: Path, tmp_path: Path) -> None:
    out = tmp_path / "ex"
    assert runner.invoke(data_app, ["extract", str(bag), "--out", str(out), "--stages",
                                    "traction", "-q"]).exit_code == 0
    png = tmp_path / "labels.png"
    r = runner.invoke(data_app, ["show-labels", str(out), "--out", str(png)])
    assert r.exit_code == 0, r.output
    assert r.output.startswith(f"{png}: 81 states over 8.0 s")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_show_labels_of_a_folder_without_states_is_one_line(tmp_path: Path) -> None:
    r = runner.invoke(data_app, ["show-labels", str(tmp_path), "--out", str(tmp_path / "l.png")])
    assert r.exit_code == 1
    assert r.output.strip().splitlines() == [
        f"error: {tmp_path}: no states.parquet (the traction labels): run ctl-data extract BAG "
        "--out DIR first"]
    assert not (tmp_path / "l.png").exists()
