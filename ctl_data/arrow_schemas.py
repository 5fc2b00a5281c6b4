"""The versioned Arrow schemas of every table ``ctl`` writes (``schemas/*.json``): loading, types
and versions, in one place that the tables (:mod:`ctl_data.tables`) and the version checker
(:mod:`ctl_data.versions`) both read.

A schema file looks like::

    {"name": "states", "version": "1.0", "doc": "...",
     "fields": [{"name": "stamp", "type": "int64", "unit": "ns", "doc": "..."}, ...]}

Types: ``int64 int32 float64 float32 bool string`` and ``list<float32>`` style lists.
"""

from __future__ import annotations

import json
from functools import cache
from typing import Any

import pyarrow as pa

from ctl_data import package_data
from ctl_data.errors import SchemaError
from ctl_data.package_data import Traversable

#: Where the schemas are read from (package data; a test points it at a folder of its own).
SCHEMAS_DIR: Traversable = package_data.SCHEMAS_DIR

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
    """The parsed JSON schema ``<name>.json`` of :data:`SCHEMAS_DIR`."""
    path = SCHEMAS_DIR / f"{name}.json"
    try:
        spec: dict[str, Any] = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise SchemaError(f"schema {path}: cannot read: {err}") from err
    return spec


def arrow_schema(name: str, extra_fields: list[tuple[str, str]] | None = None) -> pa.Schema:
    """Arrow schema of the schema ``<name>``; ``extra_fields`` appends dynamic columns."""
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
    """The version this ``ctl`` writes of the schema ``<name>`` (its file's ``version``)."""
    return str(schema_spec(name)["version"])
