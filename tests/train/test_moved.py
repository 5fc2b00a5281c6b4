"""A run whose dataset moved: ``continual --resume --data NEW`` continues it when the finished
stages' fingerprints match, and refuses a different dataset at the same place."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from typer.testing import CliRunner

from ctl_data.cli import train_app
from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.train.moved import run_dataset

TINY = ["--budget", "quick", "--set", "train.t_budget.max_epochs=2", "--set",
        "train.t_budget.check_every=1", "--set", "train.r_budget.max_epochs=2", "--set",
        "train.r_budget.check_every=1", "--set", "train.batch_size=64", "--set",
        "train.recall.samples_saved=16"]
runner = CliRunner()


def _continual(data: Path, out: Path, *extra: str):  # type: ignore[no-untyped-def]
    return runner.invoke(train_app, ["continual", "--data", str(data), "--seq", "d1..d2",
                                     "--method", "wvn", "--seeds", "1", "--out", str(out),
                                     "--run-id", "r", *TINY, *extra])


def test_resume_on_a_moved_dataset(tmp_path: Path) -> None:
    data = make_synthetic_dataset(tmp_path / "a" / "data", envs=2, n=200, seed=4)
    res = _continual(data, tmp_path / "a" / "runs")
    assert res.exit_code == 0, res.output
    shutil.move(tmp_path / "a", tmp_path / "b")  # the project folder moved
    run, moved = tmp_path / "b" / "runs" / "r", tmp_path / "b" / "data"
    last = run / "wvn" / "seed-0" / "stage-2-d2" / "meta.json"
    before = json.loads(last.read_text())["test_nll"]
    last.unlink()  # interrupted during stage 2
    meta1 = json.loads((run / "wvn" / "seed-0" / "stage-1-d1" / "meta.json").read_text())
    assert run_dataset(last.parent.parent / "stage-1-d1", meta1["dataset"]["path"], "d1",
                       meta1["dataset"]["fingerprint"]) is None  # config.json not yet moved
    res = _continual(moved, tmp_path / "b" / "runs", "--resume")
    assert res.exit_code == 0, res.output
    assert "is not there" in res.output
    assert "same Parquet fingerprints" in res.output
    assert json.loads(last.read_text())["test_nll"] == before
    assert json.loads((run / "config.json").read_text())["data"] == str(moved.resolve())
    # the stage's meta.json still names the old path; the run's config finds the moved data
    assert run_dataset(last.parent.parent / "stage-1-d1", meta1["dataset"]["path"], "d1",
                       meta1["dataset"]["fingerprint"]) == moved.resolve()


def test_resume_refuses_other_data_for_a_moved_run(tmp_path: Path) -> None:
    data = make_synthetic_dataset(tmp_path / "a" / "data", envs=2, n=200, seed=4)
    res = _continual(data, tmp_path / "runs")
    assert res.exit_code == 0, res.output
    shutil.rmtree(data)
    other = make_synthetic_dataset(tmp_path / "c" / "data", envs=2, n=200, seed=5)
    res = _continual(other, tmp_path / "runs", "--resume")
    assert res.exit_code == 1
    assert "cannot resume, incompatible changes: data:" in res.output
