"""Versioned Arrow schemas (``schemas/*.json``) and atomic Parquet / JSON writes.

A schema file looks like::

    {"name": "states", "version": "1.0", "doc": "...",
     "fields": [{"name": "stamp", "type": "int64", "unit": "ns", "doc": "..."}, ...]}

Types: ``int64 int32 float64 float32 bool string`` and ``list<float32>`` style lists.
Writers stamp ``ctl.schema``, ``ctl.schema_version``, ``ctl.version`` and any extra metadata
(pipeline hash, backbone id, ...) into the Parquet key-value metadata. Readers refuse an unknown
major version with a message and warn on a newer minor one.
"""

from __future__ import annotations

import json
import os
import tempfile
import warnings
from functools import cache
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from ctl_data import __version__
from ctl_data.config import REPO_ROOT
from ctl_data.errors import SchemaError

SCHEMAS_DIR = REPO_ROOT / "schemas"

_SCALARS = {
    "int64": pa.int64(),
    "int32": pa.int32(),
    "float64": pa.float64(),
    "float32": pa.float32(),
    "bool": pa.bool_(),
    "string": pa.string(),
}


def _arrow_type(name: str, where: str) -> pa.DataType:
    if name in _SCALARS:
        return _SCALARS[name]
    if name.startswith("list<") and name.endswith(">"):
        return pa.list_(_arrow_type(name[5:-1], where))
    raise SchemaError(f"{where}: unknown type {name!r}")


@cache
def schema_spec(name: str) -> dict[str, Any]:
    """The parsed JSON schema ``schemas/<name>.json``."""
    path = SCHEMAS_DIR / f"{name}.json"
    try:
        spec: dict[str, Any] = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise SchemaError(f"schema {path}: cannot read: {err}") from err
    return spec


def arrow_schema(name: str, extra_fields: list[tuple[str, str]] | None = None) -> pa.Schema:
    """Arrow schema of ``schemas/<name>.json``; ``extra_fields`` appends dynamic columns."""
    spec = schema_spec(name)
    fields = [
        pa.field(f["name"], _arrow_type(f["type"], f"schema {name} field {f['name']}"),
                 nullable=f.get("nullable", False))
        for f in spec["fields"]
    ]
    for fname, ftype in extra_fields or []:
        fields.append(pa.field(fname, _arrow_type(ftype, f"schema {name} field {fname}"), False))
    return pa.schema(fields)


def schema_version(name: str) -> str:
    return str(schema_spec(name)["version"])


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


def _tmp_path(path: Path) -> Path:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    return Path(tmp)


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
    tmp = _tmp_path(path)
    try:
        pq.write_table(table, tmp, compression="zstd")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def check_version(found: str, name: str, where: str) -> None:
    """Refuse another major version of schema ``name``; warn on a newer minor one."""
    want = schema_version(name)
    fmaj, _, fmin = found.partition(".")
    wmaj, _, wmin = want.partition(".")
    if fmaj != wmaj:
        raise SchemaError(
            f"{where}: written with {name} schema v{found}, this ctl reads v{want}; "
            f"re-run the command that wrote it with this version of ctl"
        )
    if fmin != wmin:
        warnings.warn(f"{where}: {name} schema v{found} differs from v{want} (minor)",
                      stacklevel=3)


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
    check_version(md.get("ctl.schema_version", "0.0"), name, str(path))
    return pq.read_table(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write text to ``path`` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")
