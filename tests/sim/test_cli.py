"""`ctl-data simulate`: the happy path and every error path (one line, exit 1, nothing written)."""

from __future__ import annotations

import re

import pytest
from typer.testing import CliRunner

from ctl_data.cli import data_app

runner = CliRunner()


def _run(*args: str):
    return runner.invoke(data_app, ["simulate", *args])


def _error_line(result) -> str:
    text = (result.stderr if result.stderr_bytes is not None else result.output).strip()
    assert len(text.splitlines()) == 1, text
    return text


def test_writes_a_bag_and_its_truth(tmp_path):
    out = tmp_path / "park.mcap"
    r = _run("--env", "park", "--duration", "1", "--seed", "0", "--out", str(out))
    assert r.exit_code == 0, r.output
    assert out.exists()
    assert (tmp_path / "park.mcap.truth.npz").exists()
    assert "park.mcap" in r.output
    assert not list(tmp_path.glob(".*partial"))


@pytest.mark.parametrize(
    ("args", "pattern"),
    [
        (["--env", "moon"], r"^error: unknown environment 'moon': expected one of park, gravel"),
        (["--duration", "0"], r"^error: --duration '0': must be a positive number of seconds$"),
        (["--duration", "-3"], r"^error: --duration '-3': must be a positive number"),
        (["--duration", "soon"], r"^error: --duration 'soon': not a number of seconds$"),
        (["--duration", "nan"], r"^error: --duration 'nan': must be a positive number"),
        (["--route", "-1"], r"^error: --route -1: a drive number is 0 .* or more$"),
        (["--routes", "3"], r"^error: simulate: --routes 3 records several drives with --all"),
    ],
)
def test_bad_arguments(tmp_path, args, pattern):
    out = tmp_path / "x.mcap"
    r = _run("--out", str(out), *args)
    assert r.exit_code == 1
    assert re.search(pattern, _error_line(r))
    assert not any(tmp_path.iterdir())


def test_missing_out(tmp_path):
    r = _run("--env", "park", "--duration", "1")
    assert r.exit_code == 1
    assert re.search(r"^error: simulate: give --out FILE\.mcap", _error_line(r))


def test_existing_output_needs_overwrite(tmp_path):
    out = tmp_path / "sand.mcap"
    out.write_bytes(b"keep me")
    r = _run("--env", "sand", "--duration", "1", "--out", str(out))
    assert r.exit_code == 1
    assert re.search(r"^error: .*sand\.mcap: already exists \(use --overwrite to replace it\)$",
                     _error_line(r))
    assert out.read_bytes() == b"keep me"
    assert not (tmp_path / "sand.mcap.truth.npz").exists()


def test_all_refuses_before_writing_anything(tmp_path):
    (tmp_path / "forest.mcap").write_bytes(b"old")
    r = _run("--all", str(tmp_path), "--duration", "1")
    assert r.exit_code == 1
    assert re.search(r"forest\.mcap: already exists", _error_line(r))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["forest.mcap"]


def test_unknown_set_key(tmp_path):
    r = _run("--out", str(tmp_path / "a.mcap"), "--duration", "1", "--set", "robot.wheels=1")
    assert r.exit_code == 1
    assert re.search(r"unknown key 'robot\.wheels'", _error_line(r))


def test_existing_truth_sidecar_needs_overwrite(tmp_path):
    out = tmp_path / "gravel.mcap"
    (tmp_path / "gravel.mcap.truth.npz").write_bytes(b"old truth")
    r = _run("--env", "gravel", "--duration", "1", "--out", str(out))
    assert r.exit_code == 1
    assert re.search(r"gravel\.mcap\.truth\.npz: already exists \(use --overwrite", _error_line(r))
    assert not out.exists()


def test_route_is_for_one_bag(tmp_path):
    r = _run("--all", str(tmp_path), "--route", "2", "--duration", "1")
    assert r.exit_code == 1
    assert re.search(r"^error: simulate: --route 2 is for one bag \(--out\); with --all give "
                     r"--routes N$", _error_line(r))
    assert not any(tmp_path.iterdir())
