"""Snapshots: table layout, schema round trip, lookup at map coordinates, rendering."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from ctl_data.errors import SchemaError
from ctl_data.maps.render import render, wheel_points
from ctl_data.maps.snapshots import (
    BASE_LAYERS,
    Snapshot,
    SnapshotStore,
    feature_layers,
    lookup,
    nearest_row,
    submap_cells,
)
from ctl_data.tables import read_table, write_table


def make_snapshot(stamp: int = 0, cx: float = 1.0, cy: float = -0.5, n: int = 4,
                  p: int = 0) -> Snapshot:
    layers = {}
    for k, name in enumerate([*BASE_LAYERS, *feature_layers(p)]):
        layers[name] = (np.arange(n * n, dtype=np.float32) + 100 * k).reshape(n, n)
    layers["is_valid"] = np.ones((n, n), np.float32)
    return Snapshot(stamp, cx, cy, 0.25, n, n, layers)


def test_submap_cells() -> None:
    assert submap_cells(3.0, 0.25) == 12
    assert submap_cells(0.1, 0.25) == 1


def test_cell_centres_follow_the_schema_formula() -> None:
    s = make_snapshot(n=4)
    X, Y = s.cell_centers()
    r, c = 1, 3
    assert X[r, c] == pytest.approx(s.center_x + (c - 1.5) * 0.25)
    assert Y[r, c] == pytest.approx(s.center_y + (r - 1.5) * 0.25)
    # looking up at each cell centre returns that cell (row-major, x with the column)
    vals = s.lookup("elevation", X, Y)
    np.testing.assert_array_equal(vals, s.layers["elevation"])


def test_lookup_outside_is_nan_and_invalid() -> None:
    s = make_snapshot(n=4)
    x = np.array([s.center_x + 0.49, s.center_x + 0.51, s.center_x - 0.5])
    y = np.full(3, s.center_y)
    e = lookup(s, "elevation", x, y)
    assert np.isfinite(e[0])
    assert np.isnan(e[1])
    assert np.isfinite(e[2])
    v = lookup(s, "is_valid", x, y)
    np.testing.assert_array_equal(v, [1.0, 0.0, 1.0])
    assert lookup(s, "geo_trav", s.center_x, s.center_y).shape == ()
    with pytest.raises(SchemaError, match="no layer 'feat_0'"):
        lookup(s, "feat_0", 0.0, 0.0)


def test_table_round_trip_with_feature_columns(tmp_path: Path) -> None:
    store = SnapshotStore([*BASE_LAYERS, *feature_layers(3)])
    for i in range(3):
        store.add(make_snapshot(stamp=i * 500_000_000, cx=0.25 * i, p=3))
    table = store.table()
    assert table.column_names[:6] == ["stamp", "center_x", "center_y", "resolution", "rows",
                                      "cols"]
    path = write_table(table, tmp_path / "gridmaps.parquet", "gridmaps",
                       extra_fields=[(n, "list<float32>") for n in feature_layers(3)])
    back = read_table(path, "gridmaps")
    assert back.schema.field("elevation").type == pa.list_(pa.float32())
    assert back.num_rows == 3
    row = back.slice(1, 1)
    s = Snapshot.from_row(row)
    assert s.center_x == pytest.approx(0.25)
    assert s.rows == 4
    np.testing.assert_array_equal(s.layers["feat_2"], store.items[1].layers["feat_2"])
    # the same value through every accepted row form
    x, y = s.center_x + 0.1, s.center_y - 0.1
    want = s.lookup("feat_1", x, y)
    assert lookup(back.to_pylist()[1], "feat_1", x, y) == want
    assert lookup(back.to_struct_array()[1] if hasattr(back, "to_struct_array")
                  else pa.StructArray.from_arrays(back.columns, back.column_names)[1],
                  "feat_1", x, y) == want
    assert lookup(row, "feat_1", x, y) == want
    assert nearest_row(back, 600_000_000) == 1


def test_store_refuses_missing_layer_and_row_of_wrong_size() -> None:
    store = SnapshotStore([*BASE_LAYERS, "feat_0"])
    with pytest.raises(SchemaError, match=r"lacks layer\(s\) \['feat_0'\]"):
        store.add(make_snapshot())
    row = {"stamp": 5, "center_x": 0.0, "center_y": 0.0, "resolution": 0.25, "rows": 2,
           "cols": 2, "elevation": [1.0, 2.0, 3.0]}
    with pytest.raises(SchemaError, match="layer elevation has 3 values"):
        Snapshot.from_row(row)
    with pytest.raises(SchemaError, match="lacks column"):
        Snapshot.from_row({"stamp": 1})
    with pytest.raises(SchemaError, match="no snapshots"):
        nearest_row(SnapshotStore(list(BASE_LAYERS)).table(), 0)


def test_empty_store_gives_an_empty_valid_table(tmp_path: Path) -> None:
    table = SnapshotStore(list(BASE_LAYERS)).table()
    assert table.num_rows == 0
    write_table(table, tmp_path / "g.parquet", "gridmaps")


def test_wheel_points_and_render(tmp_path: Path) -> None:
    w = wheel_points(1.0, 2.0, np.pi / 2, [(0.15, 0.2), (0.15, -0.2), (-0.15, 0.2), (-0.15, -0.2)])
    np.testing.assert_allclose(w[0], [1.0 - 0.2, 2.0 + 0.15])
    out = tmp_path / "map.png"
    render(make_snapshot(p=3), out, (1.0, -0.5, 0.3), [(0.15, 0.2)] * 4)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _extraction_dir(tmp_path: Path, with_states: bool) -> Path:
    import json

    import pyarrow.parquet as pq

    from ctl_data.config import PipelineConfig

    d = tmp_path / "out"
    store = SnapshotStore(list(BASE_LAYERS))
    for i in range(4):
        store.add(make_snapshot(stamp=10**9 * (100 + i), cx=0.5 * i))
    write_table(store.table(), d / "gridmaps.parquet", "gridmaps")
    (d / "manifest.json").write_text(json.dumps({"pipeline": PipelineConfig().to_dict()}))
    if with_states:
        stamps = np.arange(100, 104, 0.1) * 1e9
        pq.write_table(pa.table({"stamp": stamps.astype(np.int64), "x": np.zeros(40),
                                 "y": np.zeros(40), "yaw": np.full(40, 0.5)}),
                       d / "states.parquet")
    return d


def test_show_map_cli(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from ctl_data.cli import data_app

    runner = CliRunner()
    d = _extraction_dir(tmp_path, with_states=True)
    png = tmp_path / "m.png"
    res = runner.invoke(data_app, ["show-map", str(d), "--stamp", "102.2", "--out", str(png)])
    assert res.exit_code == 0, res.output
    assert "snapshot at 102.000 s" in res.output
    assert "robot and wheels" in res.output
    assert png.read_bytes()[:4] == b"\x89PNG"
    res = runner.invoke(data_app, ["show-map", str(d), "--stamp", "+3", "--out", str(png)])
    assert "snapshot at 103.000 s" in res.output
    res = runner.invoke(data_app, ["show-map", str(d), "--stamp", "101000000000", "--out",
                                   str(png), "--pipeline", "sim"])
    assert res.exit_code == 0
    assert "snapshot at 101.000 s" in res.output
    d2 = _extraction_dir(tmp_path / "b", with_states=False)
    res = runner.invoke(data_app, ["show-map", str(d2), "--stamp", "100", "--out", str(png)])
    assert res.exit_code == 0
    assert "centre only" in res.output


def test_show_map_errors(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from ctl_data.cli import data_app

    runner = CliRunner()
    res = runner.invoke(data_app, ["show-map", str(tmp_path), "--stamp", "1"])
    assert res.exit_code == 1
    assert "no gridmaps.parquet" in res.output
    d = _extraction_dir(tmp_path, with_states=False)
    res = runner.invoke(data_app, ["show-map", str(d), "--stamp", "soon"])
    assert res.exit_code == 1
    assert "--stamp 'soon'" in res.output
    # a stamp outside the bag's snapshots (100 .. 103 s; interval 1 s) is one error line, no PNG
    png = tmp_path / "none.png"
    for stamp, after in (("+999", "+999.0"), ("95", "-5.0"), ("104.5", "+4.5")):
        res = runner.invoke(data_app, ["show-map", str(d), "--stamp", stamp, "--out", str(png)])
        assert res.exit_code == 1, res.output
        errors = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
        assert errors == [f"error: --stamp '{stamp}': {after} s after the bag's start is outside "
                          f"its snapshots (+0.0 .. +3.0 s, stamps 100.000 .. 103.000 s)"]
        assert not png.exists()
    res = runner.invoke(data_app, ["show-map", str(d), "--stamp", "+3.9", "--out", str(png)])
    assert res.exit_code == 0, res.output  # within one interval of the last: the last
    assert "snapshot at 103.000 s (+3.0 s after the bag's start)" in res.output


def test_store_refuses_more_than_its_memory_bound() -> None:
    from ctl_data.errors import StageError

    store = SnapshotStore(["elevation"], max_bytes=3 * 12 * 12 * 4)
    for k in range(3):
        store.add(Snapshot(k, 0.0, 0.0, 0.25, 12, 12,
                           {"elevation": np.zeros((12, 12), np.float32)}))
    with pytest.raises(StageError, match=r"snapshot at stamp 3: 4 snapshots of 12 x 12 cells x 1 "
                       r"layers would hold more than 1\.728e-06 GB .*lower snapshots\.rate_hz"):
        store.add(Snapshot(3, 0.0, 0.0, 0.25, 12, 12,
                           {"elevation": np.zeros((12, 12), np.float32)}))
    assert len(store) == 3


def test_spilled_store_writes_the_table_of_the_whole_one(tmp_path: Path) -> None:
    """Issue 30: a store that spills every 2 final snapshots to disk writes, row group by row
    group, the table (values and metadata) the whole-table writer writes; the one snapshot
    not final yet (a pending feature crop) waits."""
    import pyarrow.parquet as pq

    from ctl_data.tables import SpilledTable

    layers = [*BASE_LAYERS, *feature_layers(2)]
    snaps = [make_snapshot(stamp=i * 500_000_000, cx=0.25 * i, p=2) for i in range(5)]
    for i, s in enumerate(snaps):
        s.layers["geo_trav"][0, i % 4] = np.nan
    whole, spilled = SnapshotStore(layers), SnapshotStore(layers, spill_rows=2)
    for s in snaps:
        whole.add(s)
        spilled.add(s)
    spilled.filled(snaps[1])  # not the oldest pending one: nothing happens
    assert spilled.ready == 0
    for s in snaps[:3]:
        spilled.filled(s)
    assert (len(spilled.items), spilled.ready, len(spilled)) == (3, 1, 5)
    res = spilled.result()
    assert isinstance(res, SpilledTable)
    assert (res.num_rows, res.num_groups) == (5, 2)  # the rest: one last group
    md = {"pipeline_hash": "abc", "map.layers": layers}
    extra = [(n, "list<float32>") for n in feature_layers(2)]
    write_table(whole.result(), tmp_path / "a.parquet", "gridmaps", md, extra_fields=extra)
    write_table(res, tmp_path / "b.parquet", "gridmaps", md, extra_fields=extra)
    a, b = (read_table(tmp_path / f, "gridmaps") for f in ("a.parquet", "b.parquet"))
    assert pq.ParquetFile(tmp_path / "b.parquet").metadata.num_row_groups == 2
    assert a.schema.equals(b.schema, check_metadata=True)
    for name in a.column_names:  # the bits, NaN included
        x, y = (t.column(name).combine_chunks() for t in (a, b))
        flat = [v.values if hasattr(v, "values") else v for v in (x, y)]
        assert flat[0].to_numpy().tobytes() == flat[1].to_numpy().tobytes(), name


def test_a_full_temporary_folder_is_one_line_naming_it(monkeypatch: pytest.MonkeyPatch) -> None:
    import errno

    from ctl_data.errors import OutputError
    from ctl_data.tables import SpilledTable

    def full(self: SpilledTable, group: pa.Table) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(SpilledTable, "_append", full)
    store = SnapshotStore(list(BASE_LAYERS), spill_rows=1)
    snap = make_snapshot()
    store.add(snap)
    with pytest.raises(OutputError, match=r"cannot write the snapshots' temporary file: no "
                       r"space left on the device .*TMPDIR"):
        store.filled(snap)
