"""Writing a dataset folder: the one writer of ``build-dataset`` and the synthetic datasets.

Layout (names in :mod:`ctl_data.layout`)::

    env=<name>/split=<train|val|test>/part-0.parquet   rows of schema ``samples``
    _pipeline.yaml                                    the resolved pipeline (robot limits, ...)
    _card.json                                        written last: the dataset is complete
    _manifest.json                                    the sha256 of each file above

The folder is written in a temporary sibling and renamed into place
(:func:`ctl_data.atomic.atomic_folder`), so a reader never sees half a dataset. The card is
written last, by this process, once every part has been read back (schema and row count): the
extraction jobs (local or on Ray, :mod:`ctl_data.executor`) only ever write their own bag's
folder, never the dataset.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pyarrow as pa
import yaml

from ctl_data import __version__
from ctl_data.arrow_schemas import schema_version
from ctl_data.atomic import atomic_folder, atomic_write_json, atomic_write_text
from ctl_data.checked import write_manifest
from ctl_data.config import PipelineConfig
from ctl_data.errors import DatasetError
from ctl_data.layout import CARD_FILE, CARD_FORMAT, PART_FILE, PIPELINE_FILE, SPLITS, partition_dir
from ctl_data.tables import read_table, write_table
from ctl_data.versions import FORMATS
from ctl_data.yamlio import one_line


def write_parts(root: Path, dataset: str, env: str, splits: Mapping[str, pa.Table],
                pipeline_hash: str, phi_columns: list[str], v_columns: list[str]) -> None:
    """Write one environment's parts (split -> samples rows) into the dataset folder being made
    (``root``, the temporary one) and read each back: its schema (version) and its rows must be
    what was meant to be written before the card marks the dataset complete. ``build-dataset``
    writes an environment as soon as it is split, so that only one environment's rows are held
    at a time."""
    extra = [(c, "float32") for c in phi_columns] + [(c, "float64") for c in v_columns]
    for s in SPLITS:
        write_table(splits[s], partition_dir(root, env, s) / PART_FILE, "samples",
                    {"env": env, "split": s, "dataset": dataset, "pipeline_hash": pipeline_hash,
                     "phi_columns": phi_columns, "v_columns": v_columns},
                    extra_fields=extra)
    for s in SPLITS:
        path = partition_dir(root, env, s) / PART_FILE
        got = read_table(path, "samples").num_rows  # decodes it whole: checks it too
        if got != splits[s].num_rows:
            raise DatasetError(f"{path}: {got} rows written, {splits[s].num_rows} meant; "
                               "the dataset is not published")


PARTITIONING = "hive: env=<name>/split=<train|val|test>/part-0.parquet"


def card_header(name: str, pipeline: PipelineConfig, pipeline_file: bool = True
                ) -> dict[str, Any]:
    """The card keys every dataset has: format and schema versions, name, pipeline, layout."""
    return {
        "format": CARD_FORMAT,
        "format_version": FORMATS["dataset"].current,
        "schema": "samples",
        "schema_version": schema_version("samples"),
        "ctl_version": __version__,
        "name": name,
        "pipeline": PIPELINE_FILE if pipeline_file else None,
        "pipeline_name": pipeline.name,
        "pipeline_hash": pipeline.hash(),
        "partitioning": PARTITIONING,
    }


def write_dataset(out: str | Path, parts: Mapping[str, Mapping[str, pa.Table]],
                  card: dict[str, Any], pipeline: PipelineConfig, phi_columns: list[str],
                  v_columns: list[str], pipeline_file: bool = True) -> Path:
    """Write ``parts`` (environment -> split -> samples rows), the pipeline (unless
    ``pipeline_file`` is false) and the card to ``out`` at once, replacing what is there (the
    caller decides whether it may)."""
    out = Path(out)
    with atomic_folder(out) as tmp:
        for env, splits in parts.items():
            write_parts(tmp, out.name, env, splits, card["pipeline_hash"], phi_columns,
                        v_columns)
        finish_dataset(tmp, out.name, card, pipeline, pipeline_file)
    return out


def finish_dataset(root: Path, dataset: str, card: dict[str, Any], pipeline: PipelineConfig,
                   pipeline_file: bool = True) -> None:
    """After the parts: the pipeline (unless ``pipeline_file`` is false), the card (last of
    the files it names: it marks the dataset complete) and the manifest, into ``root``."""
    if pipeline_file:
        atomic_write_text(root / PIPELINE_FILE,
                          f"# Resolved pipeline of dataset {one_line(dataset)} (hash "
                          f"{card['pipeline_hash']}).\n"
                          + yaml.safe_dump(pipeline.to_dict(), sort_keys=False))
    atomic_write_json(root / CARD_FILE, card)  # last: marks the dataset complete
    write_manifest(root)  # the sha256 of the card, the pipeline and every part
