"""Extraction outputs: content hashes in the manifest, one run per folder, another bag's folder
refused, kill -9 then rerun gives the same bytes."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ctl_data.cli import data_app
from ctl_data.datasets import build_dataset
from ctl_data.errors import DatasetError
from ctl_data.extract import extract_bag, parse_stages
from ctl_data.locks import lock_path, output_lock
from ctl_data.pipeline_file import load_pipeline
from tests.conftest import SimBags

ROOT = Path(__file__).resolve().parents[2]
runner = CliRunner()
GEOMETRY = "traction,elevation,snapshots,contacts"
GEO_ONLY = ["contacts.layers=[geo_trav]"]  # no encoder here: geometry layers only


@pytest.fixture(scope="module")
def bag(sim_bags: SimBags) -> Path:
    return sim_bags.get("park", 8, seed=1)  # the one tests/extract uses


@pytest.fixture(scope="module")
def other_bag(sim_bags: SimBags) -> Path:
    return sim_bags.get("park", 4, seed=3)  # tests/extract/test_products' small bag


def _digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.iterdir()) if p.suffix == ".parquet"}


def _error_line(output: str) -> str:
    lines = [ln for ln in output.splitlines() if ln.strip()]
    assert len(lines) == 1, output
    assert lines[0].startswith("error: "), output
    return lines[0]


def test_the_cache_checks_content_hashes(bag: Path, tmp_path: Path,
                                         caplog: pytest.LogCaptureFixture) -> None:
    cfg, stages = load_pipeline("sim", GEO_ONLY), parse_stages(GEOMETRY)
    out = tmp_path / "ex"
    extract_bag(bag, cfg, out, stages)
    first = _digests(out)
    manifest = json.loads((out / "manifest.json").read_text())
    for entry in manifest["products"].values():  # the sha256 of each file as written
        assert entry["sha256"] == first[entry["file"]]
    # states.parquet changed behind the manifest's back (a byte flipped, same size and name)
    states = out / "states.parquet"
    data = bytearray(states.read_bytes())
    data[len(data) // 2] ^= 0xFF
    states.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="ctl_data"):
        res = extract_bag(bag, cfg, out, stages)
    assert res.ran == ["traction", "contacts"]  # recomputed, and what depends on it
    assert res.cached == ["gridmaps"]
    assert f"{states}: its content does not match the sha256 recorded in" in caplog.text
    assert _digests(out) == first
    # an entry without its hash is not trusted: recomputed once
    m = json.loads((out / "manifest.json").read_text())
    del m["products"]["gridmaps"]["sha256"]
    (out / "manifest.json").write_text(json.dumps(m))
    res = extract_bag(bag, cfg, out, stages)
    assert res.ran == ["gridmaps", "contacts"]
    assert _digests(out) == first
    # build-dataset given the extracted folder checks its samples against the manifest too
    samples = out / "samples.parquet"
    samples.write_bytes(samples.read_bytes()[:-1] + b"\x00")
    with pytest.raises(DatasetError, match=rf"^{samples}: its content does not match the sha256 "
                                           rf"in {out / 'manifest.json'} .*re-extract"):
        build_dataset(tmp_path / "ds", {"d1": [str(out)]}, cfg)
    assert not (tmp_path / "ds").exists()


def test_another_bag_into_an_extraction_folder_needs_overwrite(bag: Path, other_bag: Path,
                                                               tmp_path: Path) -> None:
    out = tmp_path / "ex"
    args = ["--out", str(out), "--stages", "traction", "-q"]
    r = runner.invoke(data_app, ["extract", str(bag), *args])
    assert r.exit_code == 0, r.output
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    r = runner.invoke(data_app, ["extract", str(other_bag), *args])
    assert r.exit_code == 1
    line = _error_line(r.output)
    assert f"{out}: holds the extraction of another bag ({bag.resolve()}" in line
    assert "pass --overwrite to replace it" in line
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # untouched
    r = runner.invoke(data_app, ["extract", str(other_bag), *args, "--overwrite"])
    assert r.exit_code == 0, r.output
    assert json.loads((out / "manifest.json").read_text())["bag_id"] == other_bag.stem


def test_a_folder_in_use_is_refused(bag: Path, tmp_path: Path) -> None:
    out = tmp_path / "ex"
    with output_lock(out, "extract park"):  # as another extract into the same --out
        r = runner.invoke(data_app, ["extract", str(bag), "--out", str(out), "--stages",
                                     "traction", "-q"])
        assert r.exit_code == 1
        line = _error_line(r.output)
        assert line.startswith(f"error: extract {bag.stem}: {out} is in use by another run "
                               f"(pid {os.getpid()} on ")
        assert not out.exists()  # nothing written
        r = runner.invoke(data_app, ["build-dataset", f"d1={bag}", "--out", str(out), "-q"])
        assert r.exit_code == 1
        assert "error: build-dataset: " in _error_line(r.output)


def test_concurrent_extract_then_kill_9_then_rerun_gives_the_same_bytes(
        bag: Path, other_bag: Path, tmp_path: Path) -> None:
    cfg, stages = load_pipeline("sim", GEO_ONLY), parse_stages(GEOMETRY)
    clean = tmp_path / "clean"
    extract_bag(bag, cfg, clean, stages)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "ctl_data.cli", "extract", str(bag), "--out", str(out), "--stages",
           GEOMETRY, "--set", GEO_ONLY[0], "-q"]
    proc = subprocess.Popen(cmd, env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        # once it holds the folder, a second extract (another bag, same --out) is refused
        while proc.poll() is None and not (lock_path(out).exists()
                                           and lock_path(out).read_text().strip()):
            time.sleep(0.01)
        r = runner.invoke(data_app, ["extract", str(other_bag), "--out", str(out), "--stages",
                                     "traction", "-q"])
        assert r.exit_code == 1
        assert f"is in use by another run (pid {proc.pid} on " in _error_line(r.output)
        # kill it once its first product is written, while the maps are being made
        while proc.poll() is None and not (out / "states.parquet").exists():
            time.sleep(0.01)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    res = extract_bag(bag, cfg, out, stages)
    assert "contacts" in res.ran
    assert _digests(out) == _digests(clean)
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in clean.iterdir())
    assert not lock_path(out).exists()
