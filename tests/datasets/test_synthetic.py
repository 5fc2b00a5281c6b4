"""The synthetic dataset is written in the real format: open_dataset takes it with every check,
its parts are samples tables, and its seeded numbers are those the trainer's tests were built on."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ctl_data.arrow_schemas import schema_version
from ctl_data.datasets import Dataset, load_split, make_synthetic_dataset, open_dataset
from ctl_data.errors import DatasetError
from ctl_data.layout import CARD_FILE, PIPELINE_FILE, SPLITS, partition_dir
from ctl_data.tables import conform, read_table, table_metadata
from ctl_data.train.data import load_training_split as train_split
from ctl_data.versions import FORMATS


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("syn") / "data", envs=2, n=300, seed=3)


def test_opens_with_the_real_reader(data: Path) -> None:
    ds = open_dataset(data)
    assert isinstance(ds, Dataset)
    assert ds.envs == ["d1", "d2"]
    card = ds.card
    assert card["format"] == "ctl-dataset"
    assert card["format_version"] == FORMATS["dataset"].current
    assert card["schema"] == "samples"
    assert card["schema_version"] == schema_version("samples")
    assert card["pipeline"] == PIPELINE_FILE
    assert (data / PIPELINE_FILE).exists()
    assert ds.v_columns == ["vx", "wz", "v_cmd", "w_cmd"]  # contacts.state_inputs' names
    assert ds.label_columns == ["xi_x", "xi_z"]
    assert len(ds.phi_columns) == 16
    assert sorted(p.name for p in data.iterdir()) == [CARD_FILE, PIPELINE_FILE, "env=d1",
                                                      "env=d2"]
    extra = [(c, "float32") for c in ds.phi_columns] + [(c, "float64") for c in ds.v_columns]
    for env in ds.envs:
        for split in SPLITS:
            part = partition_dir(data, env, split) / "part-0.parquet"
            t = read_table(part, "samples")  # schema kind and version checked
            conform(t.replace_schema_metadata(None), "samples", extra, where=str(part))
            md = table_metadata(part)
            assert md["ctl.env"] == env
            assert md["ctl.split"] == split
            assert t.num_rows == card["envs"][env]["samples"][split]
            assert load_split(ds, env, split).num_rows == t.num_rows
    assert card["envs"]["d1"]["samples"] == {"train": 240, "val": 30, "test": 30}


def test_seeded_numbers_are_unchanged(data: Path) -> None:
    # values drawn by the generator before it moved to the real format (same seed, same laws)
    d1, d2 = train_split(data, "d1", "train"), train_split(data, "d2", "train")
    assert d1.y[:3, 0].tolist() == [0.9224023222923279, 0.856298565864563, 0.9650363922119141]
    assert d2.y[:3, 0].tolist() == [0.42251476645469666, 0.6010915637016296,
                                    0.5567825436592102]
    assert float(d1.phi[:, 15].astype(np.float64).sum()) == pytest.approx(303.4552486659959,
                                                                           abs=1e-9)
    assert float(d2.v[-1, 3]) == pytest.approx(0.04578644409775734, abs=0)
    assert d1.phi.dtype == d1.v.dtype == d1.y.dtype == np.float32


def test_deterministic_and_without_pipeline(data: Path, tmp_path: Path) -> None:
    again = make_synthetic_dataset(tmp_path / "data", envs=2, n=300, seed=3)
    for f in sorted(data.rglob("*.parquet")):
        assert (again / f.relative_to(data)).read_bytes() == f.read_bytes()
    bare = make_synthetic_dataset(tmp_path / "bare", envs=1, n=50, seed=3, pipeline=False)
    assert not (bare / PIPELINE_FILE).exists()
    assert json.loads((bare / CARD_FILE).read_text())["pipeline"] is None
    assert open_dataset(bare).envs == ["d1"]
    # rewriting replaces the folder as a whole, leaving no temporary sibling
    make_synthetic_dataset(tmp_path / "bare", envs=2, n=50, seed=4, pipeline=False)
    assert open_dataset(bare).envs == ["d1", "d2"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bare", "data"]


def test_trainer_reads_only_through_the_checked_reader(data: Path, tmp_path: Path) -> None:
    import shutil

    old = tmp_path / "old"
    shutil.copytree(data, old)
    card = json.loads((old / CARD_FILE).read_text())
    # the card the synthetic generator used to write: no format, no versions
    legacy = {k: card[k] for k in ("phi_columns", "v_columns", "label_columns", "envs")}
    (old / CARD_FILE).write_text(json.dumps(legacy))
    with pytest.raises(DatasetError, match=r"_card\.json: not a ctl dataset card"):
        train_split(old, "d1", "train")
    (old / CARD_FILE).write_text(json.dumps({**card, "schema_version": "2.0"}))
    with pytest.raises(DatasetError, match=r"samples schema v2\.0, this ctl reads v1\.1; "
                                           "rebuild the dataset"):
        train_split(old, "d1", "train")


def test_rows_carry_the_provenance_hash_extraction_would_stamp(data: Path) -> None:
    """Like extracted samples, synthetic rows carry the contacts product's hash of the dataset's
    own pipeline, not the whole-config hash."""
    from ctl_data.extract.cache import product_hashes
    from ctl_data.extract.products import PRODUCTS, STAGES
    from ctl_data.pipeline_file import load_pipeline

    cfg = load_pipeline(data / PIPELINE_FILE)
    want = product_hashes({p.name: p.view(cfg, set(STAGES)) for p in PRODUCTS})["contacts"]
    rows = load_split(data, "d1", "train").column("pipeline_hash").to_pylist()
    assert set(rows) == {want}
    assert want != cfg.hash()
