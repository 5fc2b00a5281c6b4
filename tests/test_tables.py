from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pytest

from ctl_data import arrow_schemas, tables
from ctl_data.errors import SchemaError


@pytest.fixture
def schema_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    spec = {"name": "demo", "version": "1.2", "doc": "test",
            "fields": [{"name": "stamp", "type": "int64"},
                       {"name": "h", "type": "list<float32>"}]}
    (tmp_path / "demo.json").write_text(json.dumps(spec))
    monkeypatch.setattr(arrow_schemas, "SCHEMAS_DIR", tmp_path)
    arrow_schemas.schema_spec.cache_clear()
    yield tmp_path
    arrow_schemas.schema_spec.cache_clear()


def _table() -> pa.Table:
    return pa.table({"h": [[1.0, 2.0], [3.0]], "stamp": [1, 2]})


def test_write_read_round_trip_with_metadata(schema_dir: Path, tmp_path: Path) -> None:
    out = tables.write_table(_table(), tmp_path / "o" / "demo.parquet", "demo",
                             {"pipeline_hash": "abc", "extra": {"a": 1}})
    md = tables.table_metadata(out)
    assert md["ctl.schema"] == "demo"
    assert md["ctl.schema_version"] == "1.2"
    assert md["ctl.pipeline_hash"] == "abc"
    assert json.loads(md["ctl.extra"]) == {"a": 1}
    t = tables.read_table(out, "demo")
    assert t.column_names == ["stamp", "h"]
    assert t.schema.field("h").type == pa.list_(pa.float32())
    assert not list(out.parent.glob(".*tmp"))  # no temporary file left behind


def test_missing_and_extra_columns_are_named(schema_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(SchemaError, match=r"missing column\(s\) \['h'\]"):
        tables.write_table(pa.table({"stamp": [1]}), tmp_path / "x.parquet", "demo")
    with pytest.raises(SchemaError, match=r"\['zzz'\] are not in schema demo"):
        tables.write_table(_table().append_column("zzz", pa.array([0, 0])),
                           tmp_path / "x.parquet", "demo")
    assert not (tmp_path / "x.parquet").exists()


def test_major_version_refused_minor_warns(schema_dir: Path, tmp_path: Path) -> None:
    out = tables.write_table(_table(), tmp_path / "demo.parquet", "demo")
    spec = json.loads((schema_dir / "demo.json").read_text())
    spec["version"] = "2.0"
    (schema_dir / "demo.json").write_text(json.dumps(spec))
    arrow_schemas.schema_spec.cache_clear()
    with pytest.raises(SchemaError, match=r"schema v1\.2, this ctl reads v2\.0"):
        tables.read_table(out, "demo")
    spec["version"] = "1.3"
    (schema_dir / "demo.json").write_text(json.dumps(spec))
    arrow_schemas.schema_spec.cache_clear()
    with pytest.warns(UserWarning, match="minor"):
        tables.read_table(out, "demo")


def test_wrong_table_kind_refused(schema_dir: Path, tmp_path: Path) -> None:
    p = tmp_path / "foreign.parquet"
    import pyarrow.parquet as pq

    pq.write_table(_table(), p)
    with pytest.raises(SchemaError, match="is a 'foreign' table"):
        tables.read_table(p, "demo")



def test_floats_are_written_plain_the_rest_with_a_dictionary(tmp_path: Path) -> None:
    import numpy as np
    import pyarrow.parquet as pq

    rng = np.random.default_rng(0)
    x = rng.normal(size=5000)
    x[::7] = np.nan
    t = pa.table({"stamp": np.repeat(np.arange(50), 100), "x": x,
                  "h": pa.array([list(rng.random(4).astype(np.float32)) for _ in range(5000)],
                                pa.list_(pa.float32())), "ok": x > 0})
    opts = tables.parquet_options(t.schema)
    assert opts["use_dictionary"] == ["stamp", "ok"]
    pq.write_table(t, tmp_path / "a.parquet", **opts)
    md = pq.ParquetFile(tmp_path / "a.parquet").metadata.row_group(0)
    enc = {md.column(i).path_in_schema: md.column(i).encodings for i in range(md.num_columns)}
    assert "RLE_DICTIONARY" in enc["stamp"]
    assert "RLE_DICTIONARY" not in enc["x"]
    assert "RLE_DICTIONARY" not in enc["h.list.element"]
    back = pq.read_table(tmp_path / "a.parquet")
    assert back.column("x").to_numpy().tobytes() == x.tobytes()  # NaNs included: the same bits
    assert back.column("h").combine_chunks().flatten().equals(t.column("h").combine_chunks()
                                                              .flatten())
