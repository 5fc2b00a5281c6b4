"""Fuzzing, second campaign (issue 30): the cases that were left, each a test here (seeded,
small, in the normal suite). ``tests/test_fuzz.py`` holds the first campaign's (and is near the
module size limit); the orphaned-workers case is in ``tests/test_workers.py``.

- files a command trusts: a FIFO card, a card linked to an endless device, a card over the size
  limit, a partition linked to another dataset's, flipped bytes in ``recall_samples``, an edited
  ``meta.json``;
- values: card counts of 1e308, 10**30, a string or -1, a std of -1, a negative variance, a
  NaN statistic, a label column that is not a name; Parquet labels stored as strings, negative
  label variances, an infinite label, a phi column of strings;
- names: a dataset folder named with a newline (or CR, U+2028, NEL, a tab) in _pipeline.yaml;
- a full disk (a mocked write), a shared ``--work``, a NaN transform, Ray's lines under ``-q``
  (slow: it starts Ray);
- scale: a dataset too large for the memory available is refused before training.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import random
import re
import shutil
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import typer
import yaml
from typer.testing import CliRunner

from ctl_data import checked
from ctl_data.atomic import atomic_write_text
from ctl_data.bags.decode import Cloud
from ctl_data.cli import train_app
from ctl_data.cli.app import domain_errors
from ctl_data.config import PipelineConfig
from ctl_data.datasets import build as build_module
from ctl_data.datasets import load_split, open_dataset
from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.errors import CheckpointError, ConfigError, DatasetError, MessageError, OutputError
from ctl_data.layout import CARD_FILE
from ctl_data.locks import output_lock
from ctl_data.maps.mapper import _matrix
from ctl_data.train import footprint
from ctl_data.train.checkpoints import SAMPLES_FILE, load_stage
from ctl_data.train.report import write_report
from ctl_data.yamlio import one_line
from tests.test_fuzz import TINY, _flip, _ok_or_one_error

SEED = 30
runner = CliRunner()


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("fuzz30") / "data", envs=2, n=120,
                                  seed=7)


@pytest.fixture(scope="module")
def run(data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fuzz30-runs")
    res = runner.invoke(train_app, ["continual", "--data", str(data), "--seq", "d1..d2",
                                    "--method", "proposed", "--seeds", "1", "--out", str(out),
                                    "--run-id", "r", *TINY])
    assert res.exit_code == 0, res.output
    return out / "r"


def _continual(ds: Path, tmp_path: Path) -> Any:
    return runner.invoke(train_app, ["continual", "--data", str(ds), "--seq", "d1", "--method",
                                     "wvn", "--out", str(tmp_path / f"runs-{ds.name}"), *TINY])


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True)
    return dst


# ---------------------------------------------------------------- files a command trusts

def test_a_fifo_card_is_refused_not_waited_on(data: Path, tmp_path: Path) -> None:
    ds = _copy(data, tmp_path / "ds")
    (ds / CARD_FILE).unlink()
    os.mkfifo(ds / CARD_FILE)
    with pytest.raises(DatasetError, match=r"_card\.json: cannot read the dataset card: a FIFO"):
        open_dataset(ds)
    res = _continual(ds, tmp_path)
    assert "a FIFO (named pipe), not a regular file" in str(_ok_or_one_error(res, "fifo card"))


def test_an_endless_or_huge_card_is_refused(data: Path, tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    ds = _copy(data, tmp_path / "ds")
    (ds / CARD_FILE).unlink()
    (ds / CARD_FILE).symlink_to("/dev/zero")
    with pytest.raises(DatasetError, match=r"_card\.json: the dataset card leads outside"):
        open_dataset(ds)
    monkeypatch.setattr(checked, "MAX_TEXT_BYTES", 1000)  # a card over the limit, kept small
    shutil.copy(data / CARD_FILE, tmp_path / "card")
    (ds / CARD_FILE).unlink()
    (ds / CARD_FILE).write_text(json.dumps({"pad": "x" * 2000}))
    with pytest.raises(DatasetError, match=r"larger than 1000 bytes: not read"):
        open_dataset(ds)
    with pytest.raises(DatasetError, match=r"a device, not a regular file"):
        checked.read_json("/dev/zero", "a device", DatasetError)


def test_a_partition_linked_to_another_dataset_is_refused(data: Path, tmp_path: Path) -> None:
    """env=d1 a link to another dataset's env=d2: evaluate read d2's rows as d1's."""
    ds = _copy(data, tmp_path / "ds")
    other = _copy(data, tmp_path / "other")
    shutil.rmtree(ds / "env=d1")
    (ds / "env=d1").symlink_to(other / "env=d2")
    with pytest.raises(DatasetError, match=r"env=d1/split=test: the partition leads outside "
                                           rf".*ds \(to {other.resolve()}/env=d2/split=test\)"):
        load_split(ds, "d1", "test")


def test_flipped_parts_and_cards_are_refused(data: Path, tmp_path: Path) -> None:
    rng = random.Random(SEED)
    ds = _copy(data, tmp_path / "ds")
    part = ds / "env=d2" / "split=val" / "part-0.parquet"
    part.write_bytes(_flip(part.read_bytes(), rng, 3, start=8))
    with pytest.raises(DatasetError, match=r"part-0\.parquet: corrupt: its sha256 is .* the "
                                           r"_manifest\.json records .*rebuild the dataset"):
        load_split(ds, "d2", "val")
    card = json.loads((ds / CARD_FILE).read_text())
    card["envs"]["d1"]["samples_total"] += 1
    (ds / CARD_FILE).write_text(json.dumps(card, indent=2, sort_keys=True) + "\n")
    with pytest.raises(DatasetError, match=r"_card\.json: corrupt: its sha256"):
        open_dataset(ds)


def test_an_edited_meta_json_is_refused(run: Path, data: Path, tmp_path: Path) -> None:
    """0.5 added to normalisation.y_mean[0] changed evaluate's NLL silently, rc 0."""
    ck = _copy(run / "proposed" / "seed-0" / "stage-1-d1", tmp_path / "ck")
    meta = json.loads((ck / "meta.json").read_text())
    meta["normalisation"]["y_mean"][0] += 0.5
    (ck / "meta.json").write_text(json.dumps(meta, indent=2))
    with pytest.raises(CheckpointError, match=r"meta\.json: corrupt: its sha256 is .*the "
                                              r"stage's _manifest\.json records"):
        load_stage(ck)
    res = runner.invoke(train_app, ["evaluate", str(ck), "--data", str(data), "--env", "d1"])
    assert "meta.json: corrupt" in str(_ok_or_one_error(res, "edited meta.json"))
    (ck / checked.MANIFEST_FILE).unlink()  # an older stage: read, with a warning
    assert load_stage(ck).meta["normalisation"]["y_mean"][0] == meta["normalisation"]["y_mean"][0]


def test_flipped_recall_samples_are_refused_by_the_report(run: Path, tmp_path: Path) -> None:
    """5 flipped bytes gave a recalled spread of 1.97e49 in the report, rc 0."""
    rng = random.Random(SEED + 1)
    r = _copy(run, tmp_path / "r")
    f = r / "proposed" / "seed-0" / "stage-2-d2" / SAMPLES_FILE
    raw = f.read_bytes()
    f.write_bytes(_flip(raw, rng, 5, start=8 + int.from_bytes(raw[:8], "little")))
    with pytest.raises(CheckpointError, match=rf"{SAMPLES_FILE}: corrupt: its sha256 is .*"
                                              r"meta\.json records"):
        write_report(r)


# ---------------------------------------------------------------- values a dataset holds

CARD_CASES = [
    (("envs", "d1", "samples_total"), 1e308, r"envs\.d1\.samples_total: a count must be a "
                                             r"non-negative integer .*got 1e\+308"),
    (("envs", "d1", "samples", "train"), 10**30, r"envs\.d1\.samples\.train: a count .*got 10+"),
    (("envs", "d1", "samples", "val"), "4", r"envs\.d1\.samples\.val: a count .*got '4'"),
    (("envs", "d1", "samples", "test"), -1, r"envs\.d1\.samples\.test: a count .*got -1"),
    (("envs", "d1", "features", "vx"), {"mean": 0.1, "std": -1.0, "min": -1.0, "max": 1.0},
     r"envs\.d1\.features\.vx\.std: a standard deviation must be positive .*got -1\.0"),
    (("envs", "d1", "features", "xi_x_var"), {"mean": 0.1, "std": 0.2, "min": -0.5, "max": 1.0},
     r"envs\.d1\.features\.xi_x_var\.min: a variance cannot be negative, got -0\.5"),
    (("envs", "d1", "features", "wz"), {"mean": float("nan"), "std": 1.0, "min": 0, "max": 1},
     r"envs\.d1\.features\.wz\.mean: a statistic must be a finite number or null, got nan"),
    (("label_columns",), ["xi_x", 3], r"label_columns: expected a list of column names"),
]


@pytest.mark.parametrize(("key", "value", "message"), CARD_CASES,
                         ids=[".".join(c[0]) for c in CARD_CASES])
def test_card_values_are_validated(data: Path, tmp_path: Path, key: tuple[str, ...],
                                   value: object, message: str) -> None:
    ds = _copy(data, tmp_path / "ds")
    card = json.loads((ds / CARD_FILE).read_text())
    node = card
    for k in key[:-1]:
        node = node.setdefault(k, {})
    node[key[-1]] = value
    (ds / CARD_FILE).write_text(json.dumps(card))
    checked.write_manifest(ds)  # vouched for: the values, not the sha256, are under test
    with pytest.raises(DatasetError, match=rf"_card\.json: {message}"):
        open_dataset(ds)
    res = _continual(ds, tmp_path)
    assert "_card.json: " in str(_ok_or_one_error(res, f"card {key}"))


def _rewrite_part(ds: Path, change: Any) -> Path:
    part = ds / "env=d1" / "split=train" / "part-0.parquet"
    t = pq.read_table(part)
    pq.write_table(change(t), part)
    checked.write_manifest(ds)
    return part


def _set(t: pa.Table, name: str, col: pa.Array) -> pa.Table:
    return t.set_column(t.column_names.index(name), name, col)


def test_part_values_are_validated(data: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(SEED)
    cases = [
        ("labels as strings", lambda t: _set(t, "xi_x", pa.array(
            [str(v) for v in t.column("xi_x").to_pylist()])),
         r"column 'xi_x': the schema declares a number, the file has string \(first value '"),
        ("negative variance", lambda t: _set(t, "xi_z_var", pa.array(
            -np.abs(rng.normal(size=t.num_rows)))),
         r"column 'xi_z_var': a variance cannot be negative \(\d+ value\(s\); row 0: -"),
        ("inf label", lambda t: _set(t, "xi_z", pa.array(
            np.where(np.arange(t.num_rows) == 5, np.inf, t.column("xi_z").to_numpy()))),
         r"column 'xi_z' has 1 NaN/inf value\(s\) \(row 5: inf\)"),
        ("phi as strings", lambda t: _set(t, "phi_fl_feat_1", pa.array(
            ["x"] * t.num_rows)), r"column 'phi_fl_feat_1': the schema declares a number"),
    ]
    for i, (case, change, message) in enumerate(cases):
        ds = _copy(data, tmp_path / f"ds{i}")
        _rewrite_part(ds, change)
        with pytest.raises(DatasetError, match=rf"split=train/part-0\.parquet: {message}"):
            load_split(ds, "d1", "train")
        res = _continual(ds, tmp_path)
        assert "part-0.parquet: column" in str(_ok_or_one_error(res, case)), case


# ---------------------------------------------------------------- names in YAML and reports

NAMES = ["d\nname: evil", "d\r\nrobot: {}", "d\u2028x: 1", "d\x85y: 2", "d # c\ttab", "dé"]


@pytest.mark.parametrize("name", NAMES, ids=[ascii(n) for n in NAMES])
def test_a_dataset_name_cannot_break_its_pipeline_yaml(tmp_path: Path, name: str) -> None:
    """A newline in the dataset folder's name went unescaped into _pipeline.yaml's comment."""
    ds = make_synthetic_dataset(tmp_path / name, envs=1, n=40, seed=3)
    text = (ds / "_pipeline.yaml").read_text()
    plain = (make_synthetic_dataset(tmp_path / "plain", envs=1, n=40, seed=3)
             / "_pipeline.yaml").read_text()
    assert text.splitlines()[0].startswith(f"# Resolved pipeline of dataset {one_line(name)} (")
    assert len(text.splitlines()) == len(plain.splitlines())  # the name added no line
    assert yaml.safe_load(text) == yaml.safe_load(plain)
    res = _continual(ds, tmp_path)
    assert _ok_or_one_error(res, f"continual on {name!r}") is None, res.output


def test_one_line_escapes_every_line_break() -> None:
    rng = random.Random(SEED + 2)
    for _ in range(200):
        text = "".join(chr(rng.choice([rng.randrange(0, 0x250), 0x2028, 0x2029, 0x85, 0x0b]))
                       for _ in range(12))
        out = one_line(text)
        assert len(out.splitlines()) <= 1, ascii(text)
        assert len(yaml.safe_load(f"a: 1 # {out}\n")) == 1


# ---------------------------------------------------------------- disk, --work, transforms, -q

@pytest.mark.parametrize("err", [OSError(errno.ENOSPC, "No space left on device"),
                                 OSError("IOError: No space left on device. Detail: [errno 28]")],
                         ids=["errno", "arrow"])
def test_a_full_disk_is_one_line_naming_the_file(tmp_path: Path, err: OSError,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "card.json"
    target.write_text("old")

    def full(self: Path, *args: object, **kwargs: object) -> int:
        raise err

    monkeypatch.setattr(Path, "write_text", full)
    with pytest.raises(OutputError, match=rf"^{target}: cannot write: no space left on the "
                                          r"device \(free some, or write elsewhere; the file "
                                          r"there before is kept\)$"):
        atomic_write_text(target, "new")
    monkeypatch.undo()
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["card.json"]  # no temporary left


def test_a_full_disk_elsewhere_is_one_line_too(capsys: pytest.CaptureFixture[str]) -> None:
    @domain_errors
    def command() -> None:
        raise OSError(errno.ENOSPC, "No space left on device", "runs/r/metrics.json")

    with pytest.raises(typer.Exit) as exit_:
        command()
    assert exit_.value.exit_code == 1
    assert capsys.readouterr().err == ("error: runs/r/metrics.json: no space left on the device "
                                       "(free some, or write elsewhere)\n")


def test_a_shared_work_folder_is_waited_for_then_named(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch,
                                                       caplog: pytest.LogCaptureFixture) -> None:
    """Two builds with different --out and one --work failed on each other's bag locks."""
    work = tmp_path / "work"
    monkeypatch.setattr(build_module, "WORK_WAIT_S", 0.6)
    with output_lock(work, "build-dataset --work"), caplog.at_level(logging.WARNING), \
            pytest.raises(OutputError, match=rf"build-dataset --work: {work} is in use by another "
                                             rf"run \(pid {os.getpid()} on "):
        build_module.build_dataset(tmp_path / "b", {"d1": [tmp_path / "none.mcap"]},
                                   PipelineConfig(), work=work)
    assert f"{work} is in use by another run (pid {os.getpid()}" in caplog.text
    assert "waiting for it (at most 1 s)" in caplog.text
    monkeypatch.setattr(build_module, "WORK_WAIT_S", 30.0)
    held = output_lock(work, "build-dataset --work")
    held.__enter__()
    threading.Timer(0.5, held.__exit__, (None, None, None)).start()
    with pytest.raises(ConfigError, match=r"none\.mcap does not exist"):  # got the lock: on
        build_module.build_dataset(tmp_path / "b", {"d1": [tmp_path / "none.mcap"]},
                                   PipelineConfig(), work=work)


def test_the_transform_message_says_what_is_not_finite() -> None:
    cloud = Cloud("lidar", 77, np.zeros((1, 3), np.float32), None, 0)
    m = np.eye(4)
    m[1, 3] = np.nan
    with pytest.raises(MessageError, match=r"stamp 77 ns \(frame 'lidar'\): odom_T_base must be "
                                           r"a finite 4x4 transform: 1 of its 16 entries are not "
                                           r"finite \(row 1, column 3: nan\)"):
        _matrix(m, "odom_T_base", cloud)


@pytest.mark.slow
def test_quiet_silences_rays_own_lines() -> None:
    """Under -q, Ray printed 2-8 lines of its own (its workers' output among them)."""
    pytest.importorskip("ray")
    script = ("from ctl_data import logs\nfrom ctl_data.executor import ExecutorSpec, run_jobs\n"
              "logs.configure(logs.Verbosity(0, True))\n"
              "out = run_jobs(print, ['job a', 'job b'], ['a', 'b'], ExecutorSpec('ray', 2))\n"
              "assert all(o.ok for o in out)\n")
    root = str(Path(__file__).resolve().parents[1])
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": root}, timeout=300, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout + res.stderr == ""


# ---------------------------------------------------------------- scale

def test_a_dataset_too_large_for_memory_is_refused_before_training(
        data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    card = open_dataset(data)
    need, rows = footprint.need_bytes(card, ["d1", "d2"])
    assert rows == 240
    assert footprint.need_bytes(card, ["d1", "d2"], workers=2)[0] == 2 * need
    monkeypatch.setattr(footprint, "available_bytes", lambda: need / 3)
    res = _continual(data, tmp_path)
    line = str(_ok_or_one_error(res, "too large"))
    assert re.search(r"data: training on 120 rows \(1 environment\(s\)\) would need about "
                     r"[\d.]+ GiB of memory, and [\d.]+ GiB is available; use fewer", line), line
    assert not (tmp_path / "runs-data").exists()  # refused before anything was written
    monkeypatch.setattr(footprint, "available_bytes", lambda: None)  # unknown: not checked
    footprint.check_fits(card, ["d1", "d2"])
