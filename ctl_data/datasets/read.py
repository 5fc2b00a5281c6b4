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

Card format versions: 1.0 - first version (keys phi_columns, v_columns, label_columns, envs, ...).
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from ctl_data.errors import DatasetError, SchemaError
from ctl_data.tables import check_version

CARD_FORMAT = "ctl-dataset"
CARD_VERSION = "1.0"
SPLITS = ("train", "val", "test")
CARD_FILE = "_card.json"
PIPELINE_FILE = "_pipeline.yaml"
SIDE_FILES = [CARD_FILE, PIPELINE_FILE]
IGNORE_PREFIXES = [".", "_"]


@dataclass
class Dataset:
    """An opened dataset: its folder and card."""

    path: Path
    card: dict[str, Any]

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

    def arrow(self) -> pads.Dataset:
        """All partitions as one pyarrow dataset (columns env and split from the folders)."""
        return pads.dataset(str(self.path), format="parquet", partitioning="hive",
                            ignore_prefixes=IGNORE_PREFIXES)

    def split(self, env: str, split: str, columns: list[str] | None = None) -> pa.Table:
        return load_split(self, env, split, columns)


def _check_card_version(found: str, where: str) -> None:
    fmaj, _, fmin = str(found).partition(".")
    wmaj, _, wmin = CARD_VERSION.partition(".")
    if fmaj != wmaj:
        raise DatasetError(f"{where}: dataset format v{found}, this ctl reads v{CARD_VERSION}; "
                           "rebuild it with this version (ctl-data build-dataset ... --overwrite)")
    if fmin != wmin:
        warnings.warn(f"{where}: dataset format v{found} differs from v{CARD_VERSION} (minor)",
                      stacklevel=3)


def open_dataset(path: str | Path) -> Dataset:
    """Read and check ``_card.json``; refuse an unknown major version."""
    root = Path(path)
    card_path = root / CARD_FILE
    try:
        card = json.loads(card_path.read_text())
    except FileNotFoundError as err:
        raise DatasetError(f"{card_path}: no dataset card (is {root} a dataset built by "
                           "ctl-data build-dataset, and did the build finish?)") from err
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(f"{card_path}: cannot read the dataset card: {err}") from err
    if not isinstance(card, dict) or card.get("format") != CARD_FORMAT:
        raise DatasetError(f"{card_path}: not a ctl dataset card (format "
                           f"{card.get('format') if isinstance(card, dict) else None!r})")
    _check_card_version(card.get("format_version", "0.0"), str(card_path))
    try:
        check_version(str(card.get("schema_version", "0.0")), "samples", str(card_path))
    except SchemaError as err:
        raise DatasetError(f"{err} (rebuild the dataset: ctl-data build-dataset ... "
                           "--overwrite)") from err
    for key in ("phi_columns", "v_columns", "label_columns", "envs"):
        if key not in card:
            raise DatasetError(f"{card_path}: card has no key {key!r}")
    return Dataset(root, card)


def load_split(dataset: str | Path | Dataset, env: str, split: str,
               columns: list[str] | None = None) -> pa.Table:
    """The rows of one environment's split (all columns, or ``columns``)."""
    ds = dataset if isinstance(dataset, Dataset) else open_dataset(dataset)
    if env not in ds.card["envs"]:
        raise DatasetError(f"{ds.path}: no environment {env!r} (it has: "
                           f"{', '.join(ds.card['envs'])})")
    if split not in SPLITS:
        raise DatasetError(f"split {split!r}: expected one of {', '.join(SPLITS)}")
    folder = ds.path / f"env={env}" / f"split={split}"
    files = sorted(folder.glob("*.parquet"))
    if not files:
        raise DatasetError(f"{folder}: no Parquet files (incomplete dataset?)")
    for f in files:
        md = pq.read_schema(f).metadata or {}
        found = md.get(b"ctl.schema_version", b"0.0").decode()
        try:
            check_version(found, "samples", str(f))
        except SchemaError as err:
            raise DatasetError(f"{err} (rebuild the dataset: ctl-data build-dataset ... "
                               "--overwrite)") from err
    return pads.dataset([str(f) for f in files], format="parquet").to_table(columns=columns)
