"""Checkpoint integrity: sha256 per tensor file, a validated meta.json, parent loops; the
trainer's run files (config.json, metrics.json) and outputs give one error line when bad."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from ctl_data.checked import write_manifest
from ctl_data.cli import train_app
from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.errors import CheckpointError
from ctl_data.locks import output_lock
from ctl_data.train.checkpoints import MEM_FILE, R_FILE, T_FILE, lineage, load_stage, read_meta

TINY = ["--budget", "quick", "--set", "train.t_budget.max_epochs=2", "--set",
        "train.t_budget.check_every=1", "--set", "train.r_budget.max_epochs=2", "--set",
        "train.r_budget.check_every=1", "--set", "train.batch_size=64", "--set",
        "train.recall.samples_saved=16"]
runner = CliRunner()


def invoke(*args: object):  # type: ignore[no-untyped-def]
    return runner.invoke(train_app, [str(a) for a in args])


def error_line(res: Any) -> str:
    """The one line of a failed command (exit 1, no traceback)."""
    assert res.exit_code == 1, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert lines[-1].startswith("error: "), res.output
    assert [ln for ln in lines if ln.startswith("error")] == [lines[-1]], res.output
    assert "Traceback" not in res.output
    return str(lines[-1])


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "data", envs=2, n=200, seed=5)


@pytest.fixture(scope="module")
def run(data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("runs")
    res = invoke("continual", "--data", data, "--seq", "d1..d2", "--method", "proposed,cm",
                 "--seeds", "1", "--out", out, "--run-id", "r", *TINY)
    assert res.exit_code == 0, res.output
    return out / "r"


def _copy(run: Path, tmp_path: Path, method: str = "proposed", stage: str = "stage-2-d2"
          ) -> Path:
    ck = tmp_path / "ck"
    shutil.copytree(run / method / "seed-0" / stage, ck)
    return ck


def _edit(ck: Path, change: Callable[[dict[str, Any]], object]) -> None:
    meta = json.loads((ck / "meta.json").read_text())
    change(meta)
    (ck / "meta.json").write_text(json.dumps(meta))
    write_manifest(ck, ["meta.json"])  # an edit the manifest vouches for: meta.json's checks


def test_meta_records_a_sha256_per_tensor_file(run: Path) -> None:
    import hashlib

    for method, files in (("proposed", {T_FILE, R_FILE, "recall_samples.safetensors"}),
                          ("cm", {T_FILE, MEM_FILE})):
        folder = run / method / "seed-0" / "stage-2-d2"
        meta = read_meta(folder)
        assert meta["meta_version"] == 2
        assert set(meta["files"]) == files
        for name, digest in meta["files"].items():
            assert hashlib.sha256((folder / name).read_bytes()).hexdigest() == digest


@pytest.mark.parametrize("name", [T_FILE, R_FILE])
def test_flipped_bytes_in_a_tensor_are_refused(run: Path, data: Path, tmp_path: Path,
                                               name: str) -> None:
    ck = _copy(run, tmp_path)
    raw = bytearray((ck / name).read_bytes())
    header = 8 + int.from_bytes(raw[:8], "little")  # safetensors: u64 header size, then JSON
    for i in range(20):  # 20 bytes in the tensor region: the file still parses
        raw[header + 7 * i] ^= 0x5A
    (ck / name).write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match=rf"{name}: corrupt: its sha256 is"):
        load_stage(ck)
    line = error_line(invoke("evaluate", ck, "--data", data, "--env", "d1"))
    assert f"{ck / name}: corrupt: its sha256 is" in line
    samples = next((data / "env=d1" / "split=test").glob("*.parquet"))
    pred = tmp_path / "pred.parquet"
    pred.write_bytes(b"an older prediction")
    assert f"{ck / name}: corrupt" in error_line(invoke("predict", ck, samples, "--out", pred))
    assert pred.read_bytes() == b"an older prediction"  # untouched
    error_line(invoke("continual", "--data", data, "--seq", "d2", "--from", ck, "--out",
                      tmp_path / "runs", *TINY))


@pytest.mark.parametrize(("change", "message"), [
    (lambda m: m.__setitem__("normalisation", "z-scores"),
     r"normalisation: Input should be a valid dictionary"),
    (lambda m: m["normalisation"].__setitem__("x_std", ["1.0"] * len(m["normalisation"]["x_std"])),
     r"normalisation\.x_std\.0: Input should be a valid number \(got '1\.0'\)"),
    (lambda m: m["normalisation"]["x_mean"].pop(),
     r"normalisation\.x_mean has (\d+) values, the checkpoint has (?!\1)\d+ phi \+ v columns"),
    (lambda m: m["normalisation"]["y_std"].__setitem__(0, 0.0),
     r"normalisation\.y_std\.0: Input should be greater than 0"),
    (lambda m: m.__setitem__("method", "bogus"),
     r"method: unknown method 'bogus' \(this ctl knows: proposed, "),
    (lambda m: m.__setitem__("meta_version", "two"),
     r"written with checkpoint format vtwo, this ctl reads v2"),
    (lambda m: m.__setitem__("meta_version", [2]),
     r"meta_version: expected an integer, got \[2\]"),
    (lambda m: m.__setitem__("seed", "0"), r"seed: Input should be a valid integer"),
    (lambda m: m.pop("columns"), r"columns: Field required"),
    (lambda m: m["files"].pop(R_FILE), r"files: no sha256 for recall\.safetensors"),
    (lambda m: m["files"].__setitem__(T_FILE, "0" * 10), r"files\.traversability\.safetensors: "
                                                          r"String should match pattern"),
    (lambda m: m.pop("files"), r"files: missing \(the sha256 of each tensor file\)"),
    (lambda m: m["velocity_limits"]["low"].pop(),
     r"velocity_limits\.low has (\d+) values for (?!\1)\d+ v columns"),
])
def test_meta_json_schema(run: Path, data: Path, tmp_path: Path,
                          change: Callable[[dict[str, Any]], object], message: str) -> None:
    ck = _copy(run, tmp_path)
    _edit(ck, change)
    with pytest.raises(CheckpointError, match=rf"^{ck / 'meta.json'}: .*{message}"):
        load_stage(ck)
    assert "meta.json: " in error_line(invoke("evaluate", ck, "--data", data, "--env", "d1"))


@pytest.mark.parametrize(("text", "message"), [
    ("[1, 2]", r"not a stage checkpoint's meta\.json: expected a JSON object, found list"),
    ('{"meta_version": 2,', r"not valid JSON"),
    ("\xe9t\xe9".encode("latin-1"), r"not UTF-8 text"),
    ("[" * 100_000 + "]" * 100_000, r"nested too deeply"),
])
def test_unreadable_meta_json(run: Path, data: Path, tmp_path: Path, text: str | bytes,
                              message: str) -> None:
    ck = _copy(run, tmp_path)
    (ck / "meta.json").write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(CheckpointError, match=message):
        load_stage(ck)
    assert message.split("\\")[0].split(":")[0] in error_line(
        invoke("evaluate", ck, "--data", data, "--env", "d1"))


def test_format_1_checkpoints_are_refused(run: Path, data: Path, tmp_path: Path) -> None:
    ck = _copy(run, tmp_path)
    _edit(ck, lambda m: (m.pop("files"), m.__setitem__("meta_version", 1)))
    message = (rf"^{ck}/meta\.json: written with checkpoint format v1, this ctl reads v2; "
               r"retrain")
    with pytest.raises(CheckpointError, match=message):
        load_stage(ck)
    assert "written with checkpoint format v1" in error_line(
        invoke("evaluate", ck, "--data", data, "--env", "d1"))


def test_parent_chains_that_loop_are_refused(run: Path, data: Path, tmp_path: Path) -> None:
    ck = _copy(run, tmp_path)
    _edit(ck, lambda m: m.__setitem__("parent", str(ck.resolve())))  # its own parent
    with pytest.raises(CheckpointError, match=rf"^{ck}/meta\.json: its parent {ck.resolve()} "
                                              r"loops back to a stage of the chain"):
        lineage(ck)
    line = error_line(invoke("continual", "--data", data, "--seq", "d2", "--from", ck, "--out",
                             tmp_path / "runs", *TINY))
    assert "loops back to a stage of the chain" in line
    # a longer loop: stage 1's parent is stage 2
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(run / "cm" / "seed-0" / "stage-1-d1", a)
    shutil.copytree(run / "cm" / "seed-0" / "stage-2-d2", b)
    _edit(a, lambda m: m.__setitem__("parent", str(b)))
    _edit(b, lambda m: m.__setitem__("parent", str(a)))
    with pytest.raises(CheckpointError, match=r"/a/meta\.json: its parent .*/b loops back to a "
                                              r"stage of the chain \(after 2 stage\(s\)\)"):
        lineage(b)


def test_resume_with_a_corrupt_config(run: Path, data: Path, tmp_path: Path) -> None:
    r = tmp_path / "runs" / "r"
    shutil.copytree(run, r)
    args = ("continual", "--data", data, "--seq", "d1..d2", "--method", "proposed,cm",
            "--seeds", "1", "--out", r.parent, "--run-id", "r", "--resume", *TINY)
    for text, message in ((b'{"run_id": "r", "seq": [', "not valid JSON"),
                          (b"[]", "expected a JSON object, found list"),
                          (b"\xff\xfe{}", "not UTF-8 text")):
        (r / "config.json").write_bytes(text)
        line = error_line(invoke(*args))
        assert f"{r / 'config.json'}: " in line
        assert message in line


def test_compare_with_a_corrupt_metrics_json(run: Path, tmp_path: Path) -> None:
    r = tmp_path / "r"
    shutil.copytree(run, r)
    good = (r / "metrics.json").read_text()
    m = json.loads(good)
    for text, message in (('{"envs": ["d1"', "not valid JSON"),
                          ('"metrics"', "expected a JSON object, found str"),
                          ('{"envs": 3, "methods": {}}', "no envs list and methods mapping"),
                          (json.dumps({**m, "methods": {"cm": {"seeds": {"0": {"nll": 1}}}}}),
                           "method cm: not the shape ctl writes"),
                          (json.dumps({**m, "methods": {"cm": []}}),
                           "method cm: not the shape ctl writes")):
        (r / "metrics.json").write_text(text)
        line = error_line(invoke("compare", run, r))
        assert f"{r / 'metrics.json'}: " in line
        assert message in line


def test_predict_out_a_folder_and_a_run_in_use(run: Path, data: Path, tmp_path: Path) -> None:
    ck = run / "cm" / "seed-0" / "stage-2-d2"
    samples = next((data / "env=d1" / "split=test").glob("*.parquet"))
    (tmp_path / "preds").mkdir()
    line = error_line(invoke("predict", ck, samples, "--out", tmp_path / "preds"))
    assert line == f"error: --out {tmp_path / 'preds'}: is a folder; give the Parquet file to write"
    assert list((tmp_path / "preds").iterdir()) == []
    runs = tmp_path / "runs"
    with output_lock(runs / "busy", "continual"):  # another continual writing that run
        line = error_line(invoke("continual", "--data", data, "--seq", "d1", "--method", "cm",
                                 "--seeds", "1", "--out", runs, "--run-id", "busy", *TINY))
    assert f"continual: {runs / 'busy'} is in use by another run (pid " in line
    assert not (runs / "busy").exists()
