"""One version check for every file ctl reads back: each kind refuses another major version
(naming the file and the fix) and warns on another minor one."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ctl_data.arrow_schemas import schema_version
from ctl_data.datasets import make_synthetic_dataset, open_dataset
from ctl_data.errors import CheckpointError, DatasetError, SchemaError
from ctl_data.tables import read_table
from ctl_data.train.checkpoints import read_meta
from ctl_data.versions import FORMATS, check_format, current_version
from ctl_data.visual.encoder import LatentEncoder, fit_encoder


@pytest.mark.parametrize(("kind", "error", "fix"), [
    ("dataset", DatasetError, r"rebuild it .*build-dataset"),
    ("manifest", DatasetError, r"re-extract its bag .*ctl-data extract BAG --out DIR"),
    ("encoder", CheckpointError, "retrain the encoder"),
    ("checkpoint", CheckpointError, "retrain"),
    ("samples", SchemaError, "re-run the command"),
    ("states", SchemaError, "re-run the command"),
])
def test_check_format_refuses_major_warns_minor(kind: str, error: type, fix: str) -> None:
    want = current_version(kind)
    major = int(want.partition(".")[0])
    with pytest.raises(error, match=rf"^f\.json: written with .* v{major + 1}\.0, this ctl "
                                    rf"reads v{re.escape(want)}; {fix}"):
        check_format(kind, f"{major + 1}.0", "f.json")
    with pytest.warns(UserWarning, match=rf"f\.json: .* v{major}\.7 differs from v{want} "
                                         r"\(minor\)"):
        check_format(kind, f"{major}.7", "f.json")
    check_format(kind, want, "f.json")  # the current version passes silently


def test_check_format_integer_versions_and_garbage() -> None:
    check_format("checkpoint", 2, "meta.json")  # integers on disk read as MAJOR.0
    with pytest.raises(CheckpointError, match=r"checkpoint format v1, this ctl reads v2"):
        check_format("checkpoint", 1, "meta.json")  # an older major version is refused
    check_format("encoder", "1.0", "encoder.json")
    with pytest.raises(CheckpointError, match=r"checkpoint format v0, this ctl reads v2"):
        check_format("checkpoint", 0, "meta.json")
    with pytest.raises(DatasetError, match=r"dataset format vbanana"):
        check_format("dataset", "banana", "_card.json")
    with pytest.raises(DatasetError, match=r"v9\.0, this ctl reads v1\.1; rebuild it"):
        check_format("samples", "9.0", "_card.json", fix="rebuild it", error=DatasetError)
    assert current_version("samples") == schema_version("samples")
    assert set(FORMATS) == {"manifest", "dataset", "encoder", "checkpoint", "metrics", "nav"}


def test_every_reader_checks(tmp_path: Path) -> None:
    # a Parquet table
    t = pa.table({c: pa.array(np.zeros(1)) for c in ["x"]})
    f = tmp_path / "t.parquet"
    pq.write_table(t.replace_schema_metadata({"ctl.schema": "states",
                                              "ctl.schema_version": "7.0"}), f)
    with pytest.raises(SchemaError, match=r"t\.parquet: written with states schema v7\.0"):
        read_table(f, "states")
    # a dataset card
    data = make_synthetic_dataset(tmp_path / "data", envs=1, n=20)
    card = json.loads((data / "_card.json").read_text())
    (data / "_card.json").write_text(json.dumps({**card, "format_version": "3.0"}))
    with pytest.raises(DatasetError, match=r"_card\.json: written with dataset format v3\.0"):
        open_dataset(data)
    # a checkpoint's meta.json
    stage = tmp_path / "stage"
    stage.mkdir()
    (stage / "meta.json").write_text(json.dumps({"meta_version": 3}))
    with pytest.raises(CheckpointError, match=r"meta\.json: written with checkpoint format v3, "
                                              r"this ctl reads v2; retrain"):
        read_meta(stage)
    (stage / "meta.json").write_text(json.dumps({"meta_version": "2.1"}))
    with pytest.warns(UserWarning, match=r"checkpoint format v2\.1 differs from v2 \(minor\)"), \
            pytest.raises(CheckpointError, match=r"invalid stage checkpoint: method: Field "
                                                 r"required"):
        read_meta(stage)  # the version passes (with a warning), the schema does not
    # an encoder folder
    toks = np.random.default_rng(0).normal(size=(64, 8)).astype(np.float32)
    enc, _ = fit_encoder(toks, 2, "pca")
    enc.save(tmp_path / "enc", {})
    meta_path = tmp_path / "enc" / "encoder.json"
    meta = json.loads(meta_path.read_text())
    assert meta["format_version"] == 1  # the on-disk convention is kept
    meta_path.write_text(json.dumps({**meta, "format_version": 2}))
    with pytest.raises(CheckpointError, match=r"encoder\.json: written with encoder format v2, "
                                              r"this ctl reads v1; retrain the encoder"):
        LatentEncoder.load(tmp_path / "enc")
    meta_path.write_text(json.dumps({**meta, "format_version": "1.2"}))
    with pytest.warns(UserWarning, match=r"encoder format v1\.2 differs from v1 \(minor\)"):
        LatentEncoder.load(tmp_path / "enc")

