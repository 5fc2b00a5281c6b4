"""Fuzzing, second campaign (issue 30): the cases that were left, each a test here (seeded,
small, in the normal suite). ``tests/test_fuzz.py`` holds the first campaign's (and is near the
module size limit); the orphaned-workers case is in ``tests/test_workers.py``.

- files a command trusts: a FIFO card, a card linked to an endless device, a card over the size
  limit, a partition linked to another dataset's, flipped bytes in ``recall_samples``, an edited
  ``meta.json``;
"""

from __future__ import annotations

import json
import os
import random
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ctl_data import checked
from ctl_data.cli import train_app
from ctl_data.datasets import load_split, open_dataset
from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.errors import CheckpointError, DatasetError
from ctl_data.layout import CARD_FILE
from ctl_data.train.checkpoints import SAMPLES_FILE, load_stage
from ctl_data.train.report import write_report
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
    res = runner.invoke(train_app, ["continual", "--data", str(ds), "--seq", "d1", "--out",
                                    str(tmp_path / "runs"), *TINY])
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
