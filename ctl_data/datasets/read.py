"""Reading a dataset built by :func:`ctl_data.datasets.build_dataset`.

The files are plain Hive-partitioned Parquet, readable without ctl::

    duckdb: SELECT * FROM read_parquet('datasets/NAME/**/*.parquet', hive_partitioning=true)
    pandas.read_parquet("datasets/NAME")                     # columns env and split added
    pyarrow.dataset.dataset("datasets/NAME", format="parquet", partitioning="hive")

The side files at the root, ``_card.json`` and ``_pipeline.yaml``, start with an underscore
(the Hadoop ``_SUCCESS`` / ``_metadata`` convention), so every Hive-aware reader skips them and
the root reads unchanged.

These readers add the checks: the card's format version and the samples schema version (an
unknown major version is refused with what to do; a minor difference warns), known environments
and splits.

Card format versions (current one in :data:`ctl_data.versions.FORMATS`): 1.0 - first version
(keys phi_columns, v_columns, label_columns, envs, ...); 1.1 - per environment ``rows`` (before
and after de-duplication, per split), ``held_out`` (the share of val/test rows with an identical
train row or a train state) and ``split_bags`` (``bag`` split); ``in_sample`` (``random``).

This is the only reader of cards and splits: the trainer's (:mod:`ctl_data.train.data`) is built
on it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from ctl_data import checked, values
from ctl_data.errors import DatasetError
from ctl_data.layout import (
    CARD_FILE,
    CARD_FORMAT,
    IGNORE_PREFIXES,
    PIPELINE_FILE,
    SPLITS,
    partition_dir,
)
from ctl_data.versions import check_format

REBUILD = "rebuild the dataset: ctl-data build-dataset ... --overwrite"


@dataclass
class Dataset:
    """An opened dataset: its folder and card."""

    path: Path
    card: dict[str, Any]
    #: the sha256 by file name the dataset's manifest records (None: an older dataset, none)
    manifest: dict[str, str] | None = None

    @property
    def card_path(self) -> Path:
        return self.path / CARD_FILE

    @property
    def pipeline_path(self) -> Path:
        """Where the dataset's resolved pipeline is (the file may be absent)."""
        return self.path / PIPELINE_FILE

    @property
    def envs(self) -> list[str]:
        return list(self.card["envs"])

    @property
    def phi_columns(self) -> list[str]:
        return list(self.card["phi_columns"])

    @property
    def v_columns(self) -> list[str]:
        return list(self.card["v_columns"])

    @property
    def label_columns(self) -> list[str]:
        return list(self.card["label_columns"])

    @property
    def columns(self) -> dict[str, list[str]]:
        """The card's column lists by key (what a checkpoint records it was trained on)."""
        return {"phi_columns": self.phi_columns, "v_columns": self.v_columns,
                "label_columns": self.label_columns}

    def check_envs(self, names: list[str]) -> None:
        """Refuse environments the card does not have, all of them named at once."""
        missing = [n for n in names if n not in self.card["envs"]]
        if missing:
            raise DatasetError(f"{self.card_path}: environment(s) {', '.join(missing)} not in "
                               f"the card (it has: {', '.join(self.envs) or 'none'})")

    def arrow(self) -> pads.Dataset:
        """All partitions as one pyarrow dataset (columns env and split from the folders)."""
        return pads.dataset(str(self.path), format="parquet", partitioning="hive",
                            ignore_prefixes=IGNORE_PREFIXES)

    def split(self, env: str, split: str, columns: list[str] | None = None) -> pa.Table:
        return load_split(self, env, split, columns)


def open_dataset(path: str | Path) -> Dataset:
    """Read and check the dataset card ``path/_card.json``.

    Raises:
        DatasetError: no card (not a dataset, or its build did not finish), a card that cannot
            be read, is not a ctl card, lacks a key, or has another major format or samples
            schema version.
    """
    root = Path(path)
    card_path = root / CARD_FILE
    if not os.path.lexists(card_path):
        raise DatasetError(f"{card_path}: no dataset card (is {root} a dataset built by "
                           "ctl-data build-dataset, and did the build finish?)")
    manifest = checked.read_manifest(root, DatasetError, fix=REBUILD)
    raw = checked.read_bytes(card_path, "the dataset card", DatasetError, root=root,
                             limit=checked.MAX_TEXT_BYTES)
    try:
        card = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise DatasetError(f"{card_path}: cannot read the dataset card: {err}") from err
    if not isinstance(card, dict) or card.get("format") != CARD_FORMAT:
        raise DatasetError(f"{card_path}: not a ctl dataset card (format "
                           f"{card.get('format') if isinstance(card, dict) else None!r})")
    check_format("dataset", card.get("format_version", "0.0"), str(card_path))
    check_format("samples", card.get("schema_version", "0.0"), str(card_path), fix=REBUILD,
                 error=DatasetError)
    for key in ("phi_columns", "v_columns", "label_columns", "envs"):
        if key not in card:
            raise DatasetError(f"{card_path}: card has no key {key!r}")
    if not isinstance(card["envs"], dict):
        raise DatasetError(f"{card_path}: card key 'envs' must be a dict keyed by environment "
                           "name")
    values.check_card(card, card_path)  # counts, statistics, column lists: by their kind
    checked.check_sha256(card_path, raw, checked.recorded(manifest, root, CARD_FILE,
                                                          DatasetError), "the dataset card",
                         DatasetError, REBUILD)
    return Dataset(root, card, manifest)


def load_split(dataset: str | Path | Dataset, env: str, split: str,
               columns: list[str] | None = None) -> pa.Table:
    """The rows of one environment's split (all columns, or ``columns``).

    Args:
        dataset: a dataset folder, or an opened :class:`Dataset`.
        env: an environment of the card.
        split: ``train``, ``val`` or ``test``.
        columns: the columns to read (None: all).

    Raises:
        DatasetError: as :func:`open_dataset`; an environment the card does not have, another
            split, or a part file that cannot be read or was written with another schema.
    """
    ds = dataset if isinstance(dataset, Dataset) else open_dataset(dataset)
    ds.check_envs([env])
    if split not in SPLITS:
        raise DatasetError(f"split {split!r}: expected one of {', '.join(SPLITS)}")
    folder = checked.inside(partition_dir(ds.path, env, split), ds.path, "the partition",
                            DatasetError)
    files = sorted(folder.glob("*.parquet"))
    if not files:
        raise DatasetError(f"{folder}: empty split (no Parquet files) of environment {env}; "
                           "incomplete dataset?")
    try:
        for f in files:
            checked.verify(f, checked.recorded(ds.manifest, ds.path, f.relative_to(
                ds.path).as_posix(), DatasetError), "a Parquet part", DatasetError,
                root=ds.path, fix=REBUILD)
            md = pq.read_schema(f).metadata or {}
            check_format("samples", md.get(b"ctl.schema_version", b"0.0").decode(), str(f),
                         fix=REBUILD, error=DatasetError)
        table = pads.dataset([str(f) for f in files], format="parquet")
        missing = [c for c in columns or [] if c not in table.schema.names]
        if missing:
            raise DatasetError(f"{folder}: missing column(s) {', '.join(missing)}")
        out = table.to_table(columns=columns)
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(f"{folder}: cannot read Parquet: {err}") from err
    where, var = files[0] if len(files) == 1 else folder, ds.card.get("variance_columns") or []
    kinds = values.declared_kinds(ds.phi_columns, ds.v_columns)
    values.check_part(out, where, kinds, var)
    unread = [c for c in var if c in table.schema.names and c not in out.column_names]
    if unread:  # the label variances are checked even where the caller does not read them
        values.check_part(table.to_table(columns=unread), where, kinds, var)
    return out


def split_note(dataset: str | Path | Dataset) -> list[str]:
    """What a report says of a dataset's split: which one, held out or not, and for ``random``
    a warning line that its val/test numbers are in-sample (with the card's shares)."""
    try:
        ds = dataset if isinstance(dataset, Dataset) else open_dataset(dataset)
    except DatasetError as err:
        return [f"Split: unknown ({err})."]
    if ds.card.get("synthetic"):
        return ["Split: synthetic dataset (independent draws, one row each, dealt at random: "
                "val/test share no row or state with train)."]
    split = ds.card.get("split") or {}
    mode = split.get("split", "?")
    dedupe = "de-duplicated" if split.get("dedupe") else "not de-duplicated"
    if mode != "random":
        what = {"bag": "whole drives held out", "block": "time blocks of the drives held out",
                "state": "states held out, but neighbouring states a moment apart share their "
                "places"}.get(mode, mode)
        return [f"Split: `{mode}` ({what}; rows {dedupe}); val/test share no row or state with "
                "train."]
    shares = []
    for env, c in ds.card["envs"].items():
        held = c.get("held_out") or {}
        t = held.get("test") or {}
        if t.get("state_in_train_share") is not None:
            shares.append(f"{env} {100 * t['identical_in_train_share']:.0f} % / "
                          f"{100 * t['state_in_train_share']:.0f} % / "
                          f"{100 * (t.get('near_train_share') or 0):.0f} %")
    detail = (" (test rows with an identical train row / of a train state / within "
              "dataset.guard_seconds of a train state: " + ", ".join(shares) + ")"
              ) if shares else ""
    return [f"**Warning: in-sample.** Split `random` (the paper's row split; rows {dedupe}): "
            f"val and test rows lie among the train rows of the same drives{detail}, so every "
            "val/test number "
            "here (NLL, n_kj, FM, coverage, early stopping, R's reconstruction) is in-sample, "
            "not held out; build the dataset with dataset.split=bag or block for held-out "
            "numbers."]
