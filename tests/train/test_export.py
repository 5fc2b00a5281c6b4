"""``ctl-train export``: the ONNX graph against ``ctl-train predict`` on a built dataset's rows,
its metadata, and bad input."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from ctl_data.cli import train_app
from ctl_data.config import PipelineConfig
from ctl_data.datasets import build_dataset, open_dataset
from ctl_data.errors import ConfigError, OutputError
from ctl_data.layout import partition_dir
from ctl_data.train.config import build_train_config
from ctl_data.train.continual import RunRequest, run_continual
from ctl_data.train.export import export_checkpoint
from tests.datasets.test_build import make_folder

ort = pytest.importorskip("onnxruntime")
pytestmark = pytest.mark.usefixtures("one_thread")
runner = CliRunner()
TINY = ["train.t_budget.max_epochs=3", "train.t_budget.check_every=1",
        "train.r_budget.max_epochs=1", "train.r_budget.check_every=1",
        "train.recall.samples_saved=0"]


@pytest.fixture(scope="module")
def stage(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A dataset built by build-dataset from extracted folders (two drives of d1, one of d2),
    and the wvn checkpoint of its second stage."""
    root = tmp_path_factory.mktemp("export")
    ex = root / "extracted"
    folders = {"d1": [make_folder(ex, "park_01"), make_folder(ex, "park_02", t0=500.0)],
               "d2": [make_folder(ex, "river_01", seconds=40.0, speed=0.8)]}
    data = root / "ds"
    build_dataset(data, folders, PipelineConfig())
    cfg = build_train_config("quick", TINY)
    run = run_continual(RunRequest(data, ["d1", "d2"], ["wvn"], [0], cfg, out=root / "runs",
                                   run_id="r"))
    return data, run / "wvn" / "seed-0" / "stage-2-d2"


def test_onnx_matches_predict_on_dataset_rows(stage: tuple[Path, Path], tmp_path: Path) -> None:
    data, ck = stage
    res = runner.invoke(train_app, ["export", str(ck), "--out", str(tmp_path / "m.onnx")])
    assert res.exit_code == 0, res.output
    assert "sha256" in res.output
    sess = ort.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["phi", "v"]
    assert [o.name for o in sess.get_outputs()] == ["mean", "var_ale", "var_epi"]
    props = {k: json.loads(v) for k, v in sess.get_modelmeta().custom_metadata_map.items()}
    card = open_dataset(data)
    phi_cols, v_cols = props["ctl.inputs"]["phi"], props["ctl.inputs"]["v"]
    assert phi_cols == card.phi_columns
    assert len(phi_cols) == 16
    assert v_cols == ["vx", "wz"]
    assert props["ctl.outputs"]["mean"] == ["xi_x", "xi_z"]
    assert props["ctl.units"]["vx"] == "m/s"
    assert props["ctl.units"]["wz"] == "rad/s"
    assert props["ctl.tau"] == 1.5
    meta = json.loads((ck / "meta.json").read_text())
    assert props["ctl.velocity_limits"]["low"] == meta["velocity_limits"]["low"]
    worst = 0.0
    for env in ("d1", "d2"):
        rows = partition_dir(data, env, "test") / "part-0.parquet"
        pred = tmp_path / f"pred-{env}.parquet"
        res = runner.invoke(train_app, ["predict", str(ck), str(rows), "--out", str(pred)])
        assert res.exit_code == 0, res.output
        table = pq.read_table(pred)
        phi = np.stack([table.column(c).to_numpy() for c in phi_cols], 1).astype(np.float32)
        v = np.stack([table.column(c).to_numpy() for c in v_cols], 1).astype(np.float32)
        assert len(phi) > 20
        mean, ale, epi = sess.run(None, {"phi": phi, "v": v})
        for out, prefix in ((mean, "mu"), (ale, "s2_ale"), (epi, "s2_epi")):
            want = np.stack([table.column(f"{prefix}_{s}").to_numpy() for s in ("x", "z")], 1)
            assert out.shape == want.shape
            worst = max(worst, float(np.abs(out - want).max()))
        assert np.all(epi >= 0)
        assert np.all(ale > 0)
        one = sess.run(None, {"phi": phi[:1], "v": v[:1]})  # any batch size, row by row equal
        assert np.abs(one[0] - mean[:1]).max() <= 1e-5
    assert worst <= 1e-5


def test_export_refusals(stage: tuple[Path, Path], tmp_path: Path,
                         monkeypatch: pytest.MonkeyPatch) -> None:
    _, ck = stage
    with pytest.raises(ConfigError, match="--format 'tflite': expected one of onnx"):
        export_checkpoint(ck, tmp_path / "m.tflite", "tflite")
    with pytest.raises(OutputError, match="is a folder"):
        export_checkpoint(ck, tmp_path, "onnx")
    res = runner.invoke(train_app, ["export", str(tmp_path / "nope"), "--out",
                                    str(tmp_path / "m.onnx")])
    assert res.exit_code == 1
    assert "not a finished stage checkpoint" in res.output
    monkeypatch.setitem(sys.modules, "onnx", None)  # as if not installed
    res = runner.invoke(train_app, ["export", str(ck), "--out", str(tmp_path / "m.onnx")])
    assert res.exit_code == 1
    assert res.output.strip().splitlines() == [
        "error: --format onnx needs the onnx package: pip install 'ctl[export]' (or pip "
        "install onnx==1.24.0)"]
    assert not (tmp_path / "m.onnx").exists()
