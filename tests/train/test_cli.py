"""End to end through ``ctl-train`` in-process on a tiny generated dataset, plus bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from ctl_data.checked import write_manifest
from ctl_data.cli import train_app
from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.errors import CheckpointError, ConfigError, DatasetError
from ctl_data.train.checkpoints import load_stage, parent_folder
from ctl_data.train.config import build_train_config
from ctl_data.train.continual import RunRequest, run_continual
from ctl_data.train.data import load_training_split

TINY = ["--budget", "quick", "--set", "train.t_budget.max_epochs=2", "--set",
        "train.t_budget.check_every=1", "--set", "train.r_budget.max_epochs=2", "--set",
        "train.r_budget.check_every=1", "--set", "train.batch_size=64", "--set",
        "train.recall.samples_saved=16"]
runner = CliRunner()


def invoke(*args: str):  # type: ignore[no-untyped-def]
    return runner.invoke(train_app, [str(a) for a in args])


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "data", envs=3, n=300, seed=3)


@pytest.fixture(scope="module")
def run(data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("runs")
    res = invoke("continual", "--data", data, "--seq", "d1..d3", "--method", "all", "--seeds",
                 "1", "--out", out, "--run-id", "r1", *TINY)
    assert res.exit_code == 0, res.output
    assert "stage 3 d3" in res.output
    return out / "r1"


def test_run_layout_and_metrics(run: Path) -> None:
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["seq"] == ["d1", "d2", "d3"]
    assert cfg["train"]["budget"] == "quick"
    m = json.loads((run / "metrics.json").read_text())
    assert set(m) == {"format_version", "envs", "statistics", "methods", "paired"}
    assert m["format_version"] == "2.0"
    assert m["envs"] == ["d1", "d2", "d3"]
    assert set(m["methods"]) == {"proposed", "ngr", "lwf", "wvn", "imost", "cm"}
    s = m["methods"]["proposed"]["seeds"]["0"]
    assert {"nll", "fm", "coverage95", "s2_epi_median", "s2_ale_median", "kept_fraction",
            "first_stage"} <= set(s)
    assert s["nll"][1][0] is None
    assert s["nll"][0][2] is not None
    assert s["fm"][0][0] is None
    assert s["fm"][0][1] is not None
    assert s["fm"][2][2] is None
    stage = run / "proposed" / "seed-0" / "stage-2-d2"
    for f in ("traversability.safetensors", "recall.safetensors", "meta.json",
              "recall_samples.safetensors"):
        assert (stage / f).exists(), f
    meta = json.loads((stage / "meta.json").read_text())
    assert meta["parent"].endswith("stage-1-d1")
    assert meta["normalised_at"] == "d1"
    assert "fingerprint" in meta["dataset"]
    assert meta["memory_bytes"]["data"] == 0
    assert meta["memory_bytes"]["models"] > 0
    assert "pipeline.yaml" in meta["velocity_limits"]["source"]
    cm = json.loads((run / "cm" / "seed-0" / "stage-2-d2" / "meta.json").read_text())
    assert cm["memory_bytes"]["data"] > 0
    assert cm["has_memory"]
    assert not (run / "wvn" / "seed-0" / "stage-2-d2" / "recall.safetensors").exists()
    report = (run / "report.md").read_text()
    assert "Table II" in report
    assert "Table III" in report
    assert "What this shows" in report
    assert "MMD² / threshold" in report  # R's two-sample test per stage (issue 26)
    assert "spread, seen envs" in report  # ... and on every environment seen, pooled
    assert "MMD² / threshold, seen envs" in report
    assert s["recall_seen_spread"][1] is not None
    assert "Split: synthetic dataset" in report  # held out or in-sample, said up front
    assert (run / "nll_heatmap.png").exists()
    assert (run / "recall_pca.png").exists()


def test_resume_is_noop_then_redoes_unfinished_stage(run: Path, data: Path) -> None:
    args = ("continual", "--data", data, "--seq", "d1..d3", "--method", "all", "--seeds", "1",
            "--out", run.parent, "--run-id", "r1", *TINY)
    res = invoke(*args, "--resume")
    assert res.exit_code == 0, res.output
    assert res.output.count("finished earlier") == 18
    last = run / "wvn" / "seed-0" / "stage-3-d3" / "meta.json"
    before = json.loads(last.read_text())["test_nll"]
    last.unlink()  # as if interrupted during stage 3
    res = invoke(*args, "--resume")
    assert res.exit_code == 0, res.output
    assert res.output.count("finished earlier") == 17
    assert json.loads(last.read_text())["test_nll"] == before  # deterministic redo
    res = invoke(*args)
    assert res.exit_code == 1
    assert "run exists" in res.output
    res = invoke(*args[:-2], "--set", "train.method.tau=9", "--resume")
    assert res.exit_code == 1
    assert "train.method.tau: 1.5 -> 9" in res.output
    # a config that lacks a key this ctl writes is of no version it resumes: refused
    cfg_path = run / "config.json"
    text = cfg_path.read_text()
    cfg = json.loads(text)
    del cfg["train"]["method"]["epi_ratio"]
    cfg_path.write_text(json.dumps(cfg))
    res = invoke(*args, "--resume")
    assert res.exit_code == 1
    assert "train.method.epi_ratio: (absent) -> 1.0" in res.output
    cfg_path.write_text(text)
    res = invoke(*args, "--resume")
    assert res.exit_code == 0, res.output
    assert res.output.count("finished earlier") == 18


def test_bad_options_are_refused_before_anything_is_written(data: Path, tmp_path: Path
                                                            ) -> None:
    out = tmp_path / "runs"
    base = ("continual", "--data", data, "--seq", "d1..d2", "--method", "wvn", "--seeds", "1",
            "--out", out, "--run-id", "bad", *TINY)
    res = invoke(*base, "--seed-mode", "sideways")
    assert res.exit_code == 1
    assert "--seed-mode 'sideways': expected one of vectorised, per-seed" in res.output
    assert not (out / "bad").exists()
    assert not out.exists()
    res = invoke(*base, "--method", "nonesuch")  # --method repeats: every one is read
    assert res.exit_code == 1
    assert "--method 'wvn,nonesuch': unknown nonesuch" in res.output
    assert not out.exists()
    cfg = build_train_config("quick")
    for req, message in (
            (RunRequest(data, ["d1"], ["nonesuch"], [0], cfg, out=out), "unknown method"),
            (RunRequest(data, ["d1"], ["wvn"], [], cfg, out=out), "seeds"),
            (RunRequest(data, ["d1"], ["wvn"], [0, 0], cfg, out=out), "seeds"),
            (RunRequest(data, ["d1"], ["wvn"], [-1], cfg, out=out), "seeds"),
            (RunRequest(data, ["d1"], ["wvn"], [0], cfg, out=out, workers=0), "--workers"),
            (RunRequest(data, ["d1"], ["wvn"], [0], cfg, out=out, seed_block=0),
             "--seed-block must be >= 1, got 0"),
            (RunRequest(data, ["d1"], None, [0], cfg, out=out), "--method is required")):
        with pytest.raises(ConfigError, match=message):
            run_continual(req)
        assert not out.exists()


def test_same_seed_same_metrics(run: Path, data: Path) -> None:
    res = invoke("continual", "--data", data, "--seq", "d1..d3", "--method", "proposed,imost",
                 "--seeds", "1", "--out", run.parent, "--run-id", "r2", *TINY)
    assert res.exit_code == 0, res.output
    a = json.loads((run / "metrics.json").read_text())["methods"]
    b = json.loads((run.parent / "r2" / "metrics.json").read_text())["methods"]
    assert a["proposed"] == b["proposed"]
    assert a["imost"] == b["imost"]


def test_from_checkpoint_and_its_refusals(run: Path, data: Path, tmp_path: Path) -> None:
    ck = run / "proposed" / "seed-0" / "stage-2-d2"
    res = invoke("continual", "--data", data, "--seq", "d3", "--from", ck, "--out", tmp_path,
                 "--run-id", "f", *TINY)
    assert res.exit_code == 0, res.output
    meta = json.loads((tmp_path / "f" / "proposed" / "seed-0" / "stage-3-d3" / "meta.json")
                      .read_text())
    stage = tmp_path / "f" / "proposed" / "seed-0" / "stage-3-d3"
    assert not Path(meta["parent"]).is_absolute()  # relative to the run: a moved run chains
    assert parent_folder(stage, meta["parent"]).resolve() == ck.resolve()  # type: ignore[union-attr]
    m = json.loads((tmp_path / "f" / "metrics.json").read_text())
    assert m["envs"] == ["d1", "d2", "d3"]
    nll = m["methods"]["proposed"]["seeds"]["0"]["nll"]
    assert nll[0][0] is not None
    assert nll[0][2] is not None
    res = invoke("continual", "--data", data, "--seq", "d3", "--from", ck, "--method", "cm",
                 "--out", tmp_path, *TINY)
    assert res.exit_code == 1
    assert "method: checkpoint is 'proposed'" in res.output
    other = tmp_path / "other"
    shutil.copytree(data, other)
    card = json.loads((other / "_card.json").read_text())
    card["phi_columns"] = card["phi_columns"][:-1]
    (other / "_card.json").write_text(json.dumps(card))
    write_manifest(other)  # a dataset rebuilt with a column less, as far as its manifest says
    res = invoke("continual", "--data", other, "--seq", "d3", "--from", ck, "--out", tmp_path,
                 *TINY)
    assert res.exit_code == 1
    assert "phi_columns: checkpoint has 16" in res.output
    assert "data has 15" in res.output


def test_evaluate_predict_compare(run: Path, data: Path, tmp_path: Path) -> None:
    ck = run / "cm" / "seed-0" / "stage-3-d3"
    res = invoke("evaluate", ck, "--data", data, "--env", "d1,d3")
    assert res.exit_code == 0, res.output
    lines = res.output.strip().splitlines()
    assert [ln.split("\t")[0] for ln in lines] == ["d1", "d3"]
    stored = json.loads((ck / "meta.json").read_text())["test_nll"]["d1"]
    assert float(lines[0].split("\t")[1]) == pytest.approx(stored, abs=1e-3)
    samples = next((data / "env=d1" / "split=test").glob("*.parquet"))
    res = invoke("predict", ck, samples, "--out", tmp_path / "pred.parquet")
    assert res.exit_code == 0, res.output
    t = pq.read_table(tmp_path / "pred.parquet")
    for c in ("mu_x", "mu_z", "s2_ale_x", "s2_ale_z", "s2_epi_x", "s2_epi_z"):
        assert c in t.column_names
    assert (np.asarray(t.column("s2_ale_x")) > 0).all()
    res = invoke("compare", run, run.parent / "r2")
    assert res.exit_code == 0, res.output
    assert "proposed" in res.output
    assert "A adapt" in res.output


def test_bad_input(run: Path, data: Path, tmp_path: Path) -> None:
    res = invoke("continual", "--data", data, "--seq", "d1,d9", "--method", "wvn", "--out",
                 tmp_path, *TINY)
    assert res.exit_code == 1
    assert "d9 not in the card (it has: d1, d2, d3)" in res.output
    bad = tmp_path / "bad"
    shutil.copytree(data, bad)
    for f in (bad / "env=d2" / "split=val").glob("*.parquet"):
        f.unlink()
    with pytest.raises(DatasetError, match="empty split"):
        load_training_split(bad, "d2", "val")
    res = invoke("continual", "--data", bad, "--seq", "d1..d2", "--method", "wvn", "--out",
                 tmp_path, "--run-id", "e", *TINY)
    assert res.exit_code == 1
    assert "empty split" in res.output
    f = next((bad / "env=d1" / "split=train").glob("*.parquet"))
    t = pq.read_table(f)
    col = np.asarray(t.column("phi_fl_feat_0")).copy()
    col[3] = np.nan
    pq.write_table(t.set_column(t.column_names.index("phi_fl_feat_0"), "phi_fl_feat_0",
                                pa.array(col)), f)
    write_manifest(bad)  # as if built so: the NaN check, not the manifest, is under test
    with pytest.raises(DatasetError, match="column 'phi_fl_feat_0' has 1 NaN"):
        load_training_split(bad, "d1", "train")
    ck = tmp_path / "ck"
    shutil.copytree(run / "wvn" / "seed-0" / "stage-1-d1", ck)
    (ck / "traversability.safetensors").write_bytes(b"\x10\x00garbage" * 8)
    with pytest.raises(CheckpointError, match=r"traversability\.safetensors: corrupt"):
        load_stage(ck)
    res = invoke("evaluate", ck, "--data", data, "--env", "d1")
    assert res.exit_code == 1
    assert "traversability.safetensors: corrupt: its sha256" in res.output


def test_workers_and_limits_fallback(data: Path, tmp_path: Path) -> None:
    nopipe = tmp_path / "nopipe"
    shutil.copytree(data, nopipe)
    (nopipe / "_pipeline.yaml").unlink()
    res = invoke("continual", "--data", nopipe, "--seq", "d1..d2", "--method", "proposed,wvn",
                 "--seeds", "1", "--workers", "2", "--out", tmp_path, "--run-id", "w", *TINY)
    assert res.exit_code == 0, res.output
    meta = json.loads((tmp_path / "w" / "proposed" / "seed-0" / "stage-1-d1" / "meta.json")
                      .read_text())
    assert "data min/max" in meta["velocity_limits"]["source"]
    assert (tmp_path / "w" / "wvn" / "seed-0" / "stage-2-d2" / "meta.json").exists()
