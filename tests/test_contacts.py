"""Wheel-contact samples on small hand-made states and snapshots."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pytest

from ctl_data.arrow_schemas import arrow_schema
from ctl_data.config import PipelineConfig
from ctl_data.contacts import phi_columns, wheel_positions, wheel_samples
from ctl_data.errors import StageError
from ctl_data.layout import WHEELS
from ctl_data.tables import read_table, write_table

NS = 1_000_000_000
LAYERS = ["elevation", "variance", "is_valid", "geo_trav", "feat_0", "feat_1", "feat_2"]


def make_states(stamps_s, x, y, yaw, segment=None, **over) -> pa.Table:
    n = len(stamps_s)
    cols = {f.name: np.zeros(n) for f in arrow_schema("states")}
    cols.update(stamp=(np.asarray(stamps_s) * NS).astype(np.int64),
                segment=np.zeros(n, np.int32) if segment is None else np.asarray(segment),
                x=np.asarray(x, float) * np.ones(n), y=np.asarray(y, float) * np.ones(n),
                yaw=np.asarray(yaw, float) * np.ones(n),
                vx=np.full(n, 0.5), wz=np.full(n, 0.1), v_cmd=np.full(n, 0.6),
                w_cmd=np.full(n, 0.2), xi_x=np.full(n, 0.9), xi_z=np.full(n, 0.8),
                xi_x_var=np.full(n, 0.01), xi_z_var=np.full(n, 0.02),
                xi_x_filt=np.full(n, 0.7), xi_z_filt=np.full(n, 0.6),
                xi_x_filt_var=np.full(n, 0.03), xi_z_filt_var=np.full(n, 0.04),
                observable_x=np.ones(n, bool), observable_z=np.ones(n, bool),
                cmd_stale=np.zeros(n, bool))
    cols.update(over)
    schema = arrow_schema("states")
    return pa.table({f.name: pa.array(cols[f.name], f.type) for f in schema}, schema=schema)


def cell_code(rows: int, cols: int) -> np.ndarray:
    r, c = np.mgrid[0:rows, 0:cols]
    return (100.0 * r + c).astype(np.float32).ravel()


def make_grids(stamps_s, centers, rows=12, cols=12, res=0.25, layer_fn=None) -> pa.Table:
    data: dict[str, list] = {k: [] for k in ["stamp", "center_x", "center_y", "resolution",
                                              "rows", "cols", *LAYERS]}
    for k, (s, (cx, cy)) in enumerate(zip(stamps_s, centers, strict=True)):
        data["stamp"].append(int(s * NS))
        data["center_x"].append(cx)
        data["center_y"].append(cy)
        data["resolution"].append(res)
        data["rows"].append(rows)
        data["cols"].append(cols)
        code = cell_code(rows, cols)
        layers = {"elevation": code * 0, "variance": code * 0 + 1e-4,
                  "is_valid": np.ones(rows * cols, np.float32), "geo_trav": code,
                  "feat_0": code + 10000 * (k + 1), "feat_1": -code, "feat_2": code * 0 + k}
        if layer_fn is not None:
            layer_fn(k, layers)
        for name in LAYERS:
            data[name].append(layers[name].astype(np.float32).tolist())
    types = {"stamp": pa.int64(), "rows": pa.int32(), "cols": pa.int32()}
    return pa.table({k: pa.array(v, types.get(k, pa.list_(pa.float32()) if k in LAYERS
                                              else pa.float64())) for k, v in data.items()})


def cfg_with(**contacts) -> PipelineConfig:
    cfg = PipelineConfig()
    for k, v in contacts.items():
        setattr(cfg.contacts, k, v)
    return cfg


def test_wheel_positions_order_and_rotation():
    off = [(0.15, 0.20), (0.15, -0.20), (-0.15, 0.20), (-0.15, -0.20)]
    wx, wy = wheel_positions(np.array([1.0]), np.array([2.0]), np.array([np.pi / 2]), off)
    # heading +y: the front-left wheel is ahead (+y) and to the left (-x)
    np.testing.assert_allclose(wx[0], [0.8, 1.2, 0.8, 1.2], atol=1e-12)
    np.testing.assert_allclose(wy[0], [2.15, 2.15, 1.85, 1.85], atol=1e-12)


@pytest.mark.parametrize(("yaw", "cells"), [
    # (row, col) of FL, FR, RL, RR: x grows with column, y with row, 12x12 at 0.25 m
    (0.0, [(6, 6), (5, 6), (6, 5), (5, 5)]),
    (np.pi / 2, [(6, 5), (6, 6), (5, 5), (5, 6)]),
    (np.pi, [(5, 5), (6, 5), (5, 6), (6, 6)]),
])
def test_wheels_read_the_right_cells(yaw, cells):
    states = make_states([0.0, 0.1], 0.0, 0.0, yaw)
    grids = make_grids([0.5], [(0.0, 0.0)])
    res = wheel_samples(states, grids, cfg_with(), "bag0", "h")
    assert res.table.num_rows == 1  # the last state has no next state
    row = res.table.to_pylist()[0]
    for w, (r, c) in zip(["fl", "fr", "rl", "rr"], cells, strict=True):
        assert row[f"phi_{w}_geo_trav"] == 100 * r + c
        assert row[f"phi_{w}_feat_1"] == -(100 * r + c)
        assert row[f"phi_{w}_feat_0"] == 10000 + 100 * r + c
    assert row["stamp"] == 0
    assert row["snapshot_stamp"] == NS // 2
    assert row["bag_id"] == "bag0"
    assert row["pipeline_hash"] == "h"
    assert (row["vx"], row["wz"], row["v_cmd"], row["w_cmd"]) == (0.5, 0.1, 0.6, 0.2)
    assert (row["xi_x"], row["xi_z"], row["xi_x_var"], row["xi_z_var"]) == (0.9, 0.8, 0.01, 0.02)


def test_offset_snapshot_centre_and_columns_in_order():
    # robot at (1, -0.5), snapshot centred at (1.5, 0): FL at (1.15, -0.3) -> col 4, row 4
    states = make_states([0.0, 0.1], 1.0, -0.5, 0.0)
    grids = make_grids([0.0], [(1.5, 0.0)])
    res = wheel_samples(states, grids, cfg_with(), "b", "h")
    assert res.table.column("phi_fl_geo_trav")[0].as_py() == 100 * 4 + 4
    names = res.table.column_names
    phi = phi_columns(["geo_trav", "feat_0", "feat_1", "feat_2"])
    assert len(phi) == 16
    assert phi[:4] == ["phi_fl_geo_trav", "phi_fl_feat_0", "phi_fl_feat_1",
                                          "phi_fl_feat_2"]
    assert phi[-1] == "phi_rr_feat_2"
    assert [n for n in names if n.startswith("phi_")] == phi
    assert json.loads(res.metadata["phi_columns"]) == phi
    assert json.loads(res.metadata["v_columns"]) == ["vx", "wz", "v_cmd", "w_cmd"]
    assert json.loads(res.metadata["wheels"]) == ["fl", "fr", "rl", "rr"]
    assert res.metadata["frame"] == "odom"


def test_drops_counted_per_reason():
    # states 0..5 at 0.1 s; snapshot at 0.5 s sees all six (history window)
    x = np.array([0.0, 0.0, 5.0, 0.0, 0.0, 0.0])  # state 2 outside; state 1's next is outside
    xi = np.array([0.9, 0.9, 0.9, np.nan, 0.9, 0.9])  # state 3: NaN label
    states = make_states(np.arange(6) * 0.1, x, 0.0, 0.0, xi_x=xi)

    def bad_cell(k, layers):
        layers["is_valid"][12 * 6 + 6] = 0.0  # FL cell of a robot at the origin

    grids = make_grids([0.5], [(0.0, 0.0)])
    res = wheel_samples(states, grids, cfg_with(), "b", "h")
    s = res.stats
    assert s["pairs"] == 6
    assert s["nan_label"] == 1
    assert s["wheel_outside"] == 1
    assert s["next_state_invalid"] == 1  # state 1: its next (2) is outside
    assert s["no_next_state"] == 1  # state 5 is last
    assert s["samples"] == 6 - 1 - 1 - 1 - 1 == res.table.num_rows
    assert sorted(res.table.column("stamp").to_pylist()) == [0, int(0.4 * NS)]

    grids = make_grids([0.5], [(0.0, 0.0)], layer_fn=bad_cell)
    res = wheel_samples(states, grids, cfg_with(require_next_valid=False), "b", "h")
    assert res.stats["invalid_cell"] == 4
    assert res.stats["samples"] == 0
    assert res.stats["no_next_state"] == res.stats["next_state_invalid"] == 0

    def nan_feat(k, layers):
        layers["feat_2"][:] = np.nan

    grids = make_grids([0.5], [(0.0, 0.0)], layer_fn=nan_feat)
    res = wheel_samples(states, grids, cfg_with(layers=["geo_trav"]), "b", "h")
    assert res.stats["invalid_cell"] == 0  # feat_2 is not read
    res = wheel_samples(states, grids, cfg_with(layers=["feat_2"]), "b", "h")
    assert res.stats["invalid_cell"] == 4


def test_next_state_must_be_in_the_same_segment():
    states = make_states([0.0, 0.1, 0.2, 0.3], 0.0, 0.0, 0.0, segment=[0, 0, 1, 1])
    res = wheel_samples(states, make_grids([0.3], [(0.0, 0.0)]), cfg_with(), "b", "h")
    assert res.stats["no_next_state"] == 2
    assert res.stats["samples"] == 2


@pytest.mark.parametrize(("mode", "expected"), [
    # snapshots at 1.0 and 3.0 s; states at 0..4 s; window 1.5 s
    ("history", {(0.0, 1.0), (1.0, 1.0), (2.0, 3.0), (3.0, 3.0)}),
    ("lookahead", {(1.0, 1.0), (2.0, 1.0), (3.0, 3.0), (4.0, 3.0)}),
    ("both", {(0.0, 1.0), (1.0, 1.0), (2.0, 1.0), (2.0, 3.0), (3.0, 3.0), (4.0, 3.0)}),
])
def test_association_window(mode, expected):
    states = make_states([0.0, 1.0, 2.0, 3.0, 4.0, 4.1], 0.0, 0.0, 0.0)
    grids = make_grids([1.0, 3.0], [(0.0, 0.0), (0.0, 0.0)])
    res = wheel_samples(states, grids, cfg_with(association=mode, window=1.5), "b", "h")
    stamps = res.table.column("stamp").to_pylist()
    snaps = res.table.column("snapshot_stamp").to_pylist()
    got = {(a / NS, b / NS) for a, b in zip(stamps, snaps, strict=True)}
    assert got == expected
    # each sample reads its own snapshot (feat_2 = snapshot index)
    snap = np.array(res.table.column("snapshot_stamp").to_pylist())
    np.testing.assert_array_equal(res.table.column("phi_fl_feat_2").to_numpy(), snap // NS // 2)
    assert res.stats["no_snapshot"] == 6 - len({a for a, _ in expected}) - (mode != "history")


def test_paper_inputs_filtered_label_and_write(tmp_path):
    states = make_states([0.0, 0.1], 0.0, 0.0, 0.0)
    cfg = cfg_with(state_inputs=["vx", "wz"], label="filtered", layers=["geo_trav"])
    res = wheel_samples(states, make_grids([0.1], [(0.0, 0.0)]), cfg, "b", "h")
    row = res.table.to_pylist()[0]
    assert "v_cmd" not in row
    assert (row["vx"], row["wz"]) == (0.5, 0.1)
    assert (row["xi_x"], row["xi_z"], row["xi_x_var"], row["xi_z_var"]) == (0.7, 0.6, 0.03, 0.04)
    assert [c for c in row if c.startswith("phi_")] == ["phi_fl_geo_trav", "phi_fr_geo_trav",
                                                        "phi_rl_geo_trav", "phi_rr_geo_trav"]
    path = write_table(res.table, tmp_path / "samples.parquet", "samples", res.metadata,
                       extra_fields=res.extra_fields)
    back = read_table(path, "samples")
    assert back.num_rows == 1
    assert back.schema.field("phi_fl_geo_trav").type == pa.float32()


def test_empty_inputs_and_missing_layers():
    states = make_states([0.0, 0.1], 0.0, 0.0, 0.0)
    empty = make_grids([], [])
    res = wheel_samples(states, empty, cfg_with(), "b", "h")
    assert res.table.num_rows == 0
    assert res.stats["no_snapshot"] == 2
    grids = make_grids([0.1], [(0.0, 0.0)]).drop_columns(["feat_0", "feat_1", "feat_2"])
    with pytest.raises(StageError, match=r"no layer\(s\) feat_0, feat_1, feat_2.*contacts.layers"):
        wheel_samples(states, grids, cfg_with(), "b", "h")
    with pytest.raises(StageError, match=r"b: states: missing column\(s\) xi_x"):
        wheel_samples(states.drop_columns(["xi_x"]), grids, cfg_with(layers=["geo_trav"]), "b",
                      "h")


def test_bad_snapshot_length():
    grids = make_grids([0.1], [(0.0, 0.0)], rows=12, cols=12)
    grids = grids.set_column(grids.column_names.index("cols"), "cols",
                             pa.array([11], pa.int32()))
    with pytest.raises(StageError, match="layer is_valid: 144 values for 12x11 cells"):
        wheel_samples(make_states([0.0], 0.0, 0.0, 0.0), grids, cfg_with(), "b", "h")


def test_many_pairs_vectorised():
    n = 2000
    t = np.arange(n) * 0.1
    states = make_states(t, 0.5 * t, 0.0, 0.0)
    st = np.arange(0, 200, 0.5)
    grids = make_grids(st, [(0.5 * s, 0.0) for s in st])
    res = wheel_samples(states, grids, cfg_with(), "b", "h")
    # each snapshot pairs with 101 states (10 s at 10 Hz, both ends); at 0.5 m/s only those of
    # the last ~3.3 s have all wheels inside the 3 m snapshot
    assert res.stats["pairs"] == sum(min(int(s * 10), n - 1) - max(0, int(s * 10) - 100) + 1
                                     for s in st)
    assert 0 < res.stats["samples"] < res.stats["pairs"]
    age = (res.table.column("snapshot_stamp").to_numpy() - res.table.column("stamp").to_numpy())
    assert age.min() >= 0
    assert age.max() <= 3.5 * NS


def test_agrees_with_snapshots_lookup():
    """The vectorised lookup reads the same cells as ctl_data.maps.lookup (the maps one)."""
    from ctl_data.maps import lookup

    rng = np.random.default_rng(0)
    n = 200
    t = np.arange(n) * 0.1
    x, y, yaw = rng.uniform(-0.6, 0.6, n), rng.uniform(-0.6, 0.6, n), rng.uniform(-3, 3, n)
    states = make_states(t, x, y, yaw)
    grids = make_grids([t[-1]], [(0.125, -0.125)], rows=13, cols=11)
    res = wheel_samples(states, grids, cfg_with(require_next_valid=False, window=100.0), "b",
                        "h")
    assert res.table.num_rows > 100
    row = grids.to_pylist()[0]
    for w in ("fl", "fr", "rl", "rr"):
        wx = res.table.column(f"wheel_{w}_x").to_numpy()
        wy = res.table.column(f"wheel_{w}_y").to_numpy()
        np.testing.assert_array_equal(res.table.column(f"phi_{w}_geo_trav").to_numpy(),
                                      lookup(row, "geo_trav", wx, wy))


def test_pairs_counted_before_they_are_allocated(monkeypatch: pytest.MonkeyPatch) -> None:
    """More (state, snapshot) pairs than MAX_PAIRS: a StageError naming the settings."""
    import ctl_data.contacts as contacts

    monkeypatch.setattr(contacts, "MAX_PAIRS", 100)
    t = np.arange(0, 20, 0.1)
    states = make_states(t, 0.5 * t, 0.0, 0.0)
    snaps = np.arange(0.0, 20.0, 0.5)
    grids = make_grids(snaps, [(0.5 * s, 0.0) for s in snaps])
    cfg = PipelineConfig()
    with pytest.raises(StageError, match=r"bagX: contacts: 200 states x 40 snapshots give \d+ "
                       r"pairs within contacts.window=10 s, more than 100; lower"):
        wheel_samples(states, grids, cfg, "bagX", "h")


def tilted(k: int, layers: dict, rows: int = 12, cols: int = 12, res: float = 0.25,
           datum: float = 0.0) -> None:
    """elevation = 0.2 x - 0.1 y + datum on the snapshot's cells (centre (0, 0))."""
    r, c = np.mgrid[0:rows, 0:cols]
    x, y = (c - (cols - 1) / 2) * res, (r - (rows - 1) / 2) * res
    layers["elevation"] = (0.2 * x - 0.1 * y + datum).astype(np.float32).ravel()


@pytest.mark.parametrize("yaw", [0.0, 0.7, np.pi])
def test_relative_layer_is_each_wheel_less_the_four_wheels_mean(yaw: float) -> None:
    states = make_states(np.arange(5) * 0.1, 0.1, -0.05, yaw)
    cfg = cfg_with(layers=["elevation", "elevation_rel", "geo_trav"])
    res = wheel_samples(states, make_grids([0.5], [(0.0, 0.0)], layer_fn=tilted), cfg, "b", "h")
    assert res.table.num_rows == 4
    e = np.stack([res.table.column(f"phi_{w}_elevation").to_numpy() for w in WHEELS], 1)
    rel = np.stack([res.table.column(f"phi_{w}_elevation_rel").to_numpy() for w in WHEELS], 1)
    np.testing.assert_allclose(rel, e - e.mean(1, keepdims=True), atol=1e-6)
    # front minus rear: the slope along the heading times the 0.3 m wheelbase (nearest cells)
    slope = (rel[:, :2].mean(1) - rel[:, 2:].mean(1)) / 0.3
    assert np.all(np.abs(slope - (0.2 * np.cos(yaw) - 0.1 * np.sin(yaw))) < 0.2)
    assert json.loads(res.metadata["layers"]) == ["elevation", "elevation_rel", "geo_trav"]
    # the height datum does not reach it
    up = make_grids([0.5], [(0.0, 0.0)], layer_fn=lambda k, lay: tilted(k, lay, datum=40.0))
    moved = wheel_samples(states, up, cfg, "b", "h").table
    for w in WHEELS:
        np.testing.assert_allclose(moved.column(f"phi_{w}_elevation_rel").to_numpy(),
                                   res.table.column(f"phi_{w}_elevation_rel").to_numpy(),
                                   atol=2e-5)


def test_relative_layer_needs_its_base_seen_under_every_wheel() -> None:
    states = make_states(np.arange(5) * 0.1, 0.0, 0.0, 0.0)
    cfg = cfg_with(layers=["elevation_rel"], require_next_valid=False)

    full = wheel_samples(states, make_grids([0.5], [(0.0, 0.0)], layer_fn=tilted), cfg, "b", "h")
    assert full.stats["samples"] == 5
    assert full.stats["invalid_cell"] == 0
    row = make_grids([0.5], [(0.0, 0.0)], layer_fn=tilted).to_pylist()[0]
    wx, wy = wheel_positions(np.zeros(1), np.zeros(1), np.zeros(1), cfg.robot.wheel_offsets)
    from ctl_data.maps import lookup

    value = lookup(row, "elevation", wx, wy)[0, 0]  # the front-left wheel's cell

    def nan_there(k: int, layers: dict) -> None:
        tilted(k, layers)
        layers["elevation"][np.flatnonzero(layers["elevation"] == value)] = np.nan

    holed = wheel_samples(states, make_grids([0.5], [(0.0, 0.0)], layer_fn=nan_there), cfg,
                          "b", "h")
    assert holed.stats["samples"] == 0
    assert holed.stats["invalid_cell"] == 5
    grids = make_grids([0.5], [(0.0, 0.0)]).drop_columns(["elevation"])
    with pytest.raises(StageError, match=r"no layer\(s\) elevation_rel \(reads elevation\)"):
        wheel_samples(states, grids, cfg, "b", "h")
