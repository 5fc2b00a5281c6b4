"""Parquet tables against the versioned Arrow schemas (:mod:`ctl_data.arrow_schemas`): conform,
atomic writes, checked reads.

Writers stamp ``ctl.schema``, ``ctl.schema_version``, ``ctl.version`` and any extra metadata
(pipeline hash, backbone id, ...) into the Parquet key-value metadata. Readers refuse an unknown
major version with a message and warn on another minor one (:func:`ctl_data.versions.check_format`).
The atomic text / JSON writers live in :mod:`ctl_data.atomic`.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import pyarrow as pa
import pyarrow.parquet as pq

from ctl_data import __version__
from ctl_data.arrow_schemas import arrow_schema, schema_version
from ctl_data.atomic import atomic_path, no_space
from ctl_data.errors import OutputError, SchemaError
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
    table = table.select(schema.names)
    if table.schema.equals(schema, check_metadata=False):
        # already the schema's types: no cast (and no copy of every column); the metadata is
        # the schema's, as a cast gives it
        return table.replace_schema_metadata(schema.metadata)
    try:
        return table.cast(schema)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as err:
        raise SchemaError(f"{where}: does not fit schema {name}: {err}") from err


def parquet_options(schema: pa.Schema) -> dict[str, Any]:
    """How every table is written: zstd, and dictionary pages only for the flat columns that are
    not floating point (stamps, counts, flags). Floating-point values (scalars and lists) are
    written plain: continuous values rarely repeat, so a dictionary makes the file larger (a
    120 s bag's states 194 -> 163 kB, its gridmaps 229 -> 126 kB) and its writer holds up to a
    megabyte of dictionary per column while the row group is open, memory that grows with the
    rows (issue 30: +34 MB for an hour's states, 3 MB plain). The values read back are the same
    bits either way."""
    flat = [f.name for f in schema
            if not pa.types.is_floating(f.type) and not pa.types.is_nested(f.type)]
    return {"compression": "zstd", "use_dictionary": flat}


def write_table(
    table: pa.Table | SpilledTable,
    path: str | Path,
    name: str,
    metadata: dict[str, Any] | None = None,
    extra_fields: list[tuple[str, str]] | None = None,
) -> Path:
    """Validate ``table`` against schema ``name`` and write it atomically as Parquet (a
    :class:`SpilledTable` row group by row group, then closed: it is written once)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "ctl.schema": name,
        "ctl.schema_version": schema_version(name),
        "ctl.version": __version__,
    }
    for k, v in (metadata or {}).items():
        meta[k if k.startswith("ctl.") else f"ctl.{k}"] = v if isinstance(v, str) else json.dumps(v)
    if isinstance(table, SpilledTable):  # row group by row group: never whole in memory
        try:
            _write_groups(table, path, name, meta, extra_fields)
        finally:
            table.close()  # written (or failed): its temporary file is let go
        return path
    table = conform(table, name, extra_fields, where=str(path))
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), **meta})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, **parquet_options(table.schema))
    return path


def _write_groups(table: SpilledTable, path: Path, name: str, meta: dict[str, str],
                  extra_fields: list[tuple[str, str]] | None) -> None:
    """The groups conformed and stamped as :func:`write_table` does a whole table."""
    with atomic_path(path) as tmp:
        writer: pq.ParquetWriter | None = None
        try:
            for group in table.groups():
                group = conform(group, name, extra_fields, where=str(path))
                group = group.replace_schema_metadata({**(group.schema.metadata or {}), **meta})
                if writer is None:
                    writer = pq.ParquetWriter(tmp, group.schema, **parquet_options(group.schema))
                writer.write_table(group, row_group_size=max(1, group.num_rows))
        finally:
            if writer is not None:
                writer.close()
        if writer is None:
            raise SchemaError(f"{path}: a spilled table without rows (a bug: one is made only "
                              "once a row group is full)")


class SpilledTable:
    """A table made in row groups and kept on disk until it is written: a long bag's snapshots
    (:class:`ctl_data.maps.snapshots.SnapshotStore`), so that memory holds one row group, not
    the whole table. :func:`write_table` writes it with the same row groups; read back, it is
    the table that one ``pa.concat_tables`` of the groups would have given (the file's bytes
    differ from a one-group file's: more row groups).

    The groups go, as Arrow IPC record batches (no Parquet reader is loaded for them), to an
    anonymous temporary file (``tempfile.TemporaryFile``: the system's temporary folder, gone
    when closed or when the process ends, ``kill -9`` included)."""

    def __init__(self) -> None:
        self._file: IO[bytes] | None = None
        self._writer: pa.ipc.RecordBatchStreamWriter | None = None
        self.schema: pa.Schema | None = None
        self.num_rows = 0
        self.num_groups = 0

    @property
    def column_names(self) -> list[str]:
        return list(self.schema.names) if self.schema is not None else []

    def append(self, group: pa.Table) -> None:
        """One more row group (every group of one schema).

        Raises:
            OutputError: the temporary folder is full (one line naming it).
        """
        try:
            self._append(group)
        except OSError as err:
            if no_space(err):
                raise OutputError(f"{tempfile.gettempdir()}: cannot write the snapshots' "
                                  "temporary file: no space left on the device (free some, or "
                                  "set TMPDIR to a folder with room)") from err
            raise

    def _append(self, group: pa.Table) -> None:
        if self._writer is None:
            # closed by close(), which write_table calls once the groups are written
            self._file = tempfile.TemporaryFile(prefix="ctl-rows-")  # noqa: SIM115
            self.schema = group.schema
            self._writer = pa.ipc.new_stream(self._file, group.schema)
        batches = group.combine_chunks().to_batches()
        if len(batches) != 1:  # a caller's mistake (an empty group), not bad input
            raise ValueError(f"SpilledTable: a row group is one record batch, got {len(batches)}")
        self._writer.write_batch(batches[0])
        self.num_rows += group.num_rows
        self.num_groups += 1

    def groups(self) -> Iterator[pa.Table]:
        """The row groups in order (the first call ends the appending)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self._file is None:
            return
        self._file.seek(0)
        for batch in pa.ipc.open_stream(self._file):
            yield pa.Table.from_batches([batch])

    def close(self) -> None:
        """Let the temporary file go."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self._file is not None:
            self._file.close()
            self._file = None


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
