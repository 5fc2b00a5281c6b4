"""De-duplication (``dataset.dedupe``) and the held-out splits (state, block, bag, random)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from ctl_data.config import PipelineConfig
from ctl_data.datasets import build_dataset, load_split, open_dataset
from ctl_data.datasets.dedupe import (
    check_held_out,
    dedupe_rows,
    feature_keys,
    held_out_stats,
    state_keys,
)
from ctl_data.datasets.read import split_note
from ctl_data.datasets.splits import bag_counts, bag_split
from ctl_data.errors import DatasetError
from ctl_data.layout import SPLITS
from tests.datasets.test_build import make_folder


def _cfg(**dataset) -> PipelineConfig:
    return PipelineConfig.model_validate({"dataset": dataset})


def test_dedupe_collapses_identical_rows_of_a_state_with_their_count():
    # state 0: rows 0, 1, 3 identical, row 2 differs (the map changed); state 1: row 4 has
    # row 0's features but another state, so it stays
    t = pa.table({"phi": [1.0, 1.0, 2.0, 1.0, 1.0], "v": [0.5] * 5})
    state = state_keys(np.array([0, 0, 0, 0, 0]), np.array([7, 7, 7, 7, 8]))
    keep, views = dedupe_rows(state, feature_keys(t, ["phi", "v"]))
    assert keep.tolist() == [0, 2, 4]  # the first (earliest snapshot) of each group
    assert views.tolist() == [3, 1, 1]
    # views already counted (a dataset's rows) add up
    keep, views = dedupe_rows(state, feature_keys(t, ["phi", "v"]), np.array([2, 1, 1, 4, 1]))
    assert views.tolist() == [7, 1, 1]
    # another bag, same stamp: another state
    keep, _ = dedupe_rows(state_keys(np.array([0, 1]), np.array([7, 7])),
                          feature_keys(t.slice(0, 2), ["phi", "v"]))
    assert keep.tolist() == [0, 1]
    assert dedupe_rows(state[:0], feature_keys(t.slice(0, 0), ["phi"]))[0].size == 0


def test_feature_keys_compare_values_exactly():
    t = pa.table({"a": pa.array([0.0, -0.0, 1e-9, 0.1], pa.float32()),
                  "b": [1.0, 1.0, 1.0, 0.1]})
    k = feature_keys(t, ["a", "b"])
    assert k[0] == k[1]  # -0.0 is 0.0
    assert k[0] != k[2]
    assert k[2] != k[3]


def test_held_out_stats_and_the_build_time_check():
    t = pa.table({"phi": [1.0, 1.0, 2.0, 3.0]})
    feats = feature_keys(t, ["phi"])
    state = state_keys(np.zeros(4, np.int64), np.array([1, 2, 1, 3]))
    split = np.array([0, 1, 2, -1])  # row 1: another state, same features as train row 0
    st = held_out_stats(split, state, feats, np.zeros(4, np.int64), np.array([1, 2, 1, 3]), 1)
    assert st["val"]["near_train"] == 1  # stamp 2 is 1 ns from train's 1
    assert st["val"]["identical_in_train"] == 1
    assert st["val"]["state_in_train"] == 0
    assert st["test"]["identical_in_train"] == 0
    assert st["test"]["state_in_train"] == 1
    assert st["test"]["state_in_train_share"] == 1.0
    check_held_out("d1", "random", st)  # the paper's: counted, not refused
    with pytest.raises(DatasetError, match=r"environment d1: dataset.split=state put 1 of 1 val "
                                           r"rows with an identical .* row in train.*a bug"):
        check_held_out("d1", "state", st)


def test_bag_counts_give_every_split_a_bag():
    assert bag_counts(3, (0.8, 0.1, 0.1)).tolist() == [1, 1, 1]
    assert bag_counts(5, (0.8, 0.1, 0.1)).tolist() == [3, 1, 1]
    assert bag_counts(10, (0.6, 0.2, 0.2)).tolist() == [6, 2, 2]
    assert bag_counts(2, (0.5, 0.5, 0.0)).tolist() == [1, 1, 0]


def test_bag_split_refuses_too_few_bags():
    with pytest.raises(DatasetError, match=r"environment d1: dataset.split=bag .* it has 2 "
                                           r"bag\(s\) \(a, b\); give 3 or more drives"):
        bag_split(np.array([0, 1]), ["a", "b"], _cfg(split="bag").dataset, "d1")


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    """Three drives over maps that stay put: a state reads the same cells in several
    snapshots (the rows dedupe collapses)."""
    ex = tmp_path_factory.mktemp("extracted")
    return {"d1": [make_folder(ex, f"park_0{i}", seconds=20.0, t0=100.0 + 400 * i,
                               static_map=True) for i in range(3)]}


def _rows(table: pa.Table, cols: list[str]) -> list[tuple[float, ...]]:
    return list(zip(*(table.column(c).to_pylist() for c in cols), strict=True))


@pytest.mark.parametrize("split", ["state", "block", "bag", "random"])
def test_each_split_keeps_val_and_test_out_of_train(tmp_path, drives, split):
    out = tmp_path / "ds"
    card = build_dataset(out, drives, _cfg(split=split))
    ds = open_dataset(out)
    cols = [*ds.phi_columns, *ds.v_columns, *ds.label_columns]
    parts = {s: load_split(ds, "d1", s) for s in SPLITS}
    train = set(_rows(parts["train"], cols))
    train_states = set(_rows(parts["train"], ["bag_id", "stamp"]))
    env = card["envs"]["d1"]
    rows = env["rows"]
    assert rows["distinct"] < rows["extracted"] / 2  # the copies are gone
    for s in ("val", "test"):
        same = sum(r in train for r in _rows(parts[s], cols))
        of_state = sum(r in train_states for r in _rows(parts[s], ["bag_id", "stamp"]))
        assert env["held_out"][s]["identical_in_train"] == same
        assert env["held_out"][s]["state_in_train"] == of_state
        if split in ("bag", "block"):  # the same place a moment apart: held out too
            assert env["held_out"][s]["near_train"] == 0
        if split != "random":
            assert same == 0
            assert of_state == 0
    note = " ".join(split_note(out))  # what the training report says of it
    assert ("Warning: in-sample" in note) == (split == "random")
    assert f"Split: `{split}`" in note or split == "random"
    if split == "random":  # in-sample: the card and its warnings say so
        assert card["in_sample"]
        assert any("IN-SAMPLE" in w for w in card["warnings"])
        assert env["held_out"]["test"]["state_in_train"] > 0
    if split in ("random", "state"):  # neighbours of train states
        assert env["held_out"]["test"]["near_train_share"] > 0.5
    else:
        assert not card["in_sample"]
        assert not card["warnings"]
    for s in SPLITS:
        views = parts[s].column("views").to_numpy()
        assert views.min() >= 1
        assert int(views.sum()) == rows["before_dedupe"][s]
        assert parts[s].num_rows == rows["after_dedupe"][s] == env["samples"][s]
        # one row per (state, features)
        assert len(set(_rows(parts[s], ["bag_id", "stamp", *cols]))) == parts[s].num_rows
    if split == "bag":
        bags = env["split_bags"]
        assert sorted(b for s in SPLITS for b in bags[s]) == ["park_00", "park_01", "park_02"]
        assert all(len(bags[s]) == 1 for s in SPLITS)
    if split != "block":  # no row-level drops: every extracted row is counted once
        assert sum(rows["before_dedupe"].values()) == rows["extracted"]


def test_dedupe_off_keeps_every_row_and_the_random_split_leaks(tmp_path, drives):
    card = build_dataset(tmp_path / "ds", drives, _cfg(split="random", dedupe=False))
    env = card["envs"]["d1"]
    assert env["rows"]["distinct"] == env["rows"]["extracted"] == env["samples_total"]
    assert load_split(tmp_path / "ds", "d1", "train").column("views").to_numpy().max() == 1
    # the paper's protocol: most test rows are also train rows (89 % here)
    assert env["held_out"]["test"]["identical_in_train_share"] > 0.5


def test_bag_split_with_too_few_drives_is_refused_at_build_time(tmp_path, drives):
    with pytest.raises(DatasetError, match=r"environment d1: dataset.split=bag deals whole bags "
                                           r"to train, val, test .* it has 2 bag"):
        build_dataset(tmp_path / "ds", {"d1": drives["d1"][:2]}, _cfg(split="bag"))
    assert not (tmp_path / "ds").exists()


def test_bag_split_with_an_empty_drive_names_it(tmp_path, drives):
    empty = make_folder(tmp_path / "extracted", "park_09", seconds=20.0, t0=2000.0, valid=False)
    with pytest.raises(DatasetError, match=r"environment d1: split \w+ gets no samples .*its "
                                           r"drives dealt there have no samples after the drops "
                                           r"\(\w+: park_09 \(0 samples\)\)"):
        build_dataset(tmp_path / "ds", {"d1": [*drives["d1"][:2], empty]}, _cfg(split="bag"))
