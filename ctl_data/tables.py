"""Parquet tables against the versioned Arrow schemas (:mod:`ctl_data.arrow_schemas`): conform,
atomic writes, checked reads.

Writers stamp ``ctl.schema``, ``ctl.schema_version``, ``ctl.version`` and any extra metadata
(pipeline hash, backbone id, ...) into the Parquet key-value metadata. Readers refuse an unknown
major version with a message and warn on another minor one (:func:`ctl_data.versions.check_format`).
The atomic text / JSON writers live in :mod:`ctl_data.atomic`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from ctl_data import __version__
from ctl_data.arrow_schemas import arrow_schema, schema_version
from ctl_data.atomic import atomic_path
from ctl_data.errors import SchemaError
from ctl_data.versions import check_format


def conform(table: pa.Table, name: str, extra_fields: list[tuple[str, str]] | None = None,
            where: str = "") -> pa.Table:
    """Check columns against the schema (names, order-insensitive) and cast to its types."""
    schema = arrow_schema(name, extra_fields)
    have, want = set(table.column_names), set(schema.names)
    where = where or f"table {name}"
    if want - have:
        raise SchemaError(f"{where}: missing column(s) {sorted(want - have)} of schema {name}")
    if have - want:
        raise SchemaError(f"{where}: column(s) {sorted(have - want)} are not in schema {name}")
    try:
        return table.select(schema.names).cast(schema)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as err:
        raise SchemaError(f"{where}: does not fit schema {name}: {err}") from err


def write_table(
    table: pa.Table,
    path: str | Path,
    name: str,
    metadata: dict[str, Any] | None = None,
    extra_fields: list[tuple[str, str]] | None = None,
) -> Path:
    """Validate ``table`` against schema ``name`` and write it atomically as Parquet."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    table = conform(table, name, extra_fields, where=str(path))
    meta = {
        "ctl.schema": name,
        "ctl.schema_version": schema_version(name),
        "ctl.version": __version__,
    }
    for k, v in (metadata or {}).items():
        meta[k if k.startswith("ctl.") else f"ctl.{k}"] = v if isinstance(v, str) else json.dumps(v)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), **meta})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return path


def table_metadata(path: str | Path) -> dict[str, str]:
    """The ``ctl.*`` key-value metadata of a Parquet file."""
    md = pq.read_schema(path).metadata or {}
    return {k.decode(): v.decode() for k, v in md.items() if k.startswith(b"ctl.")}


def read_table(path: str | Path, name: str) -> pa.Table:
    """Read a Parquet file written by :func:`write_table`, checking the schema version."""
    path = Path(path)
    try:
        md = table_metadata(path)
    except (OSError, pa.ArrowInvalid) as err:
        raise SchemaError(f"{path}: cannot read Parquet: {err}") from err
    if md.get("ctl.schema") != name:
        raise SchemaError(f"{path}: is a {md.get('ctl.schema', 'foreign')!r} table, "
                          f"expected {name!r}")
    check_format(name, md.get("ctl.schema_version", "0.0"), str(path))
    # one file: ParquetFile, not pq.read_table, whose dataset module imports pandas (0.2 s;
    # ctl_data/arrow_arrays.py); the same table
    with pq.ParquetFile(path) as f:
        return f.read()
