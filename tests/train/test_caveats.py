"""Reports that refuse nonsense: a tiny dataset's run warns at the top of its report (and in
its log), and degenerate statistics are shown as warnings, never as numbers in the tables."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from ctl_data.cli import train_app
from ctl_data.config import PipelineConfig
from ctl_data.datasets import build_dataset, open_dataset
from ctl_data.train import caveats, report
from tests.datasets.test_build import make_folder

pytestmark = pytest.mark.usefixtures("one_thread")
runner = CliRunner()
TINY = ["--budget", "quick", *(x for k in ("t_budget", "r_budget") for x in (
    "--set", f"train.{k}.max_epochs=2", "--set", f"train.{k}.check_every=1")),
    "--set", "train.recall.samples_saved=8"]


def test_a_tiny_dataset_warns_at_the_top_of_the_report(tmp_path: Path) -> None:
    ex = tmp_path / "extracted"
    cfg = PipelineConfig()
    cfg.dataset.split = "random"
    data = tmp_path / "tiny"
    card = build_dataset(data, {"d1": [make_folder(ex, "park_01", seconds=3)],
                                "d2": [make_folder(ex, "river_01", seconds=25, speed=0.8)]}, cfg)
    test_rows = card["envs"]["d1"]["samples"]["test"]
    assert test_rows < caveats.MIN_SPLIT_ROWS
    res = runner.invoke(train_app, ["continual", "--data", str(data), "--seq", "d1..d2",
                                    "--method", "wvn", "--seeds", "1", "--out",
                                    str(tmp_path / "runs"), "--run-id", "r", *TINY])
    assert res.exit_code == 0, res.output
    # the log names the split it scored, and repeats the warning
    assert "val NLL " in res.output
    assert "test NLL on the test split d1=" in res.output
    assert "report r: d1 has splits of a handful of rows" in res.output
    md = (tmp_path / "runs" / "r" / "report.md").read_text()
    head, _, rest = md.partition("## What this shows")
    assert "## Warnings: read these first" in head
    assert f"test {test_rows}; at least 50 are needed" in head
    assert "Read with the warnings above" in rest
    assert f"| method | d1 ({test_rows} test rows) | d2 |" in rest


def test_splits_far_from_their_fractions(tmp_path: Path) -> None:
    ex = tmp_path / "extracted"
    data = tmp_path / "blocks"
    build_dataset(data, {"d1": [make_folder(ex, "park_01", seconds=25)]}, PipelineConfig())
    found = caveats.split_caveats(open_dataset(data), ["d1"])
    assert len(found) == 1
    assert found[0].what.startswith("d1's splits are far from their fractions: ")
    assert "(asked 0.10)" in found[0].what
    assert "block_seconds" in found[0].todo


def _stat(v: float | None) -> dict[str, Any]:
    return {"mean": v, "std": 0.0, "n": 1, "ci95": [v, v]}


def _metrics(spread: float, reference: float) -> dict[str, Any]:
    first = {"env": "d1", **{sp: {"nll": _stat(n), "coverage95": _stat(c),
                                  "s2_epi_median": _stat(0.1), "s2_ale_median": _stat(0.1)}
                             for sp, n, c in (("train", 1.1, 0.9), ("val", 1.296, 0.93),
                                              ("test", 9.45, 0.20))}}
    summary = {"first_stage": first, "kept_fraction": [None, _stat(0.5)],
               "recall_reconstruction": [_stat(3.0), _stat(4.0)],
               "recall_mean_reference": [_stat(8.0), _stat(reference)],
               "recall_spread": [_stat(0.9), _stat(spread)]}
    return {"envs": ["d1", "d2"], "methods": {"proposed": {"summary": summary}}}


def test_degenerate_numbers_are_warnings_not_results() -> None:
    metrics = _metrics(spread=47225800.0, reference=1e-12)
    found = caveats.first_stage_caveats(metrics) + caveats.recall_caveats(metrics)
    assert [c.what.split(":")[0] for c in found] == [
        "proposed's first stage did not fit d1", "proposed's recall numbers divide by a "
        "feature that barely varies in an environment's val split (spread d2 4.72e+07; "
        "predict-the-mean reference d2 1e-12)"]
    assert "covers 0.20 of the test values; test NLL 9.45 against val NLL 1.30" in found[0].what
    table = "\n".join(report._recall_section(metrics))
    assert "47225800" not in table
    assert table.split("reconstruction / mean")[1].split("|")[2].strip() == report.DEGENERATE
    assert table.count(report.DEGENERATE) == 2
    assert "| proposed | reconstruction / mean | 38% |" in table  # d1's, a real one, stays
    sane = _metrics(spread=0.8, reference=8.0)
    sane["methods"]["proposed"]["summary"]["first_stage"]["test"]["nll"] = _stat(1.4)
    sane["methods"]["proposed"]["summary"]["first_stage"]["test"]["coverage95"] = _stat(0.9)
    assert caveats.first_stage_caveats(sane) + caveats.recall_caveats(sane) == []
    ran_away = caveats.training_caveats({"lwf": [
        {"stage": 1, "env": "d1", "seed": 0, "traversability": {"train_losses": [2.0, 1.0]}},
        {"stage": 2, "env": "d2", "seed": 0, "traversability": {"train_losses": [3e9]}}]})
    assert len(ran_away) == 1
    assert "(stage 2 d2: 3e+09; seed 0" in ran_away[0].what


def test_the_log_names_the_val_nll_of_the_weights_kept() -> None:
    from ctl_data.train.fit import FitResult
    from ctl_data.train.stage import _val_text

    res = FitResult([2.0, 1.5, 1.4], [1.3, 1.2, 1.25], 3, 1.2)
    assert _val_text(res, restore_best=False) == "val NLL 1.250 (last check, kept; best 1.200)"
    assert _val_text(res, restore_best=True) == "val NLL 1.200 (best check, kept)"


def test_a_bag_split_far_from_its_fractions_names_the_drives() -> None:
    from types import SimpleNamespace

    card = SimpleNamespace(card={"split": {"split": "bag", "fractions": [0.8, 0.1, 0.1]},
                                 "envs": {"d5": {"samples": {"train": 451, "val": 288,
                                                             "test": 4446}}}})
    (c,) = caveats.split_caveats(card, ["d5"])  # type: ignore[arg-type]
    assert "train 0.09 (asked 0.80)" in c.what
    assert "bag split; whole drives are dealt by count" in c.what
    assert "drives of more similar length" in c.todo
    assert "block_seconds" not in c.todo
