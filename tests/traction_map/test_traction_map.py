"""``ctl-train predict-map``: the per-cell prediction, its layers, the Parquet, the MCAP and the
errors, on a hand-made extraction and a model built to be unsure where feat_0 = 1."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch
from typer.testing import CliRunner

from ctl_data.arrow_schemas import arrow_schema, schema_spec
from ctl_data.cli import train_app
from ctl_data.config import PipelineConfig
from ctl_data.contacts import wheel_positions
from ctl_data.maps.snapshots import BASE_LAYERS, Snapshot, SnapshotStore, feature_layers
from ctl_data.tables import read_table, table_metadata, write_table
from ctl_data.traction_map import LocalMap, MapPredictor
from ctl_data.traction_map.layers import PREDICTION_LAYERS, predict_snapshot
from ctl_data.traction_map.run import map_snapshot
from ctl_data.train.ensemble import predict
from tests.nav.test_nav import random_ensemble_checkpoint, unsure_checkpoint

pytestmark = pytest.mark.usefixtures("one_thread")
runner = CliRunner()
N, RES = 12, 0.25
OFFSETS = PipelineConfig().robot.wheel_offsets
STAMPS = [10**9 * (100 + i) for i in range(3)]


def snapshot(i: int) -> Snapshot:
    """feat_0 = 1 on the columns right of the middle, a 3 x 3 block of unobserved cells."""
    layers = {name: np.zeros((N, N), np.float32) for name in [*BASE_LAYERS, *feature_layers(1)]}
    layers["is_valid"][:] = 1.0
    layers["is_valid"][1:4, 1:4] = 0.0
    layers["elevation"][1:4, 1:4] = np.nan
    layers["feat_0"][:, N // 2:] = 1.0
    return Snapshot(STAMPS[i], 0.5 * i, -0.25, RES, N, N, layers)


def extraction(folder: Path, with_states: bool = True, states_at: float = 100.0) -> Path:
    store = SnapshotStore([*BASE_LAYERS, "feat_0"])
    for i in range(len(STAMPS)):
        store.add(snapshot(i))
    write_table(store.table(), folder / "gridmaps.parquet", "gridmaps",
                extra_fields=[("feat_0", "list<float32>")])
    (folder / "manifest.json").write_text(json.dumps({"pipeline": PipelineConfig().to_dict()}))
    if with_states:
        n = 31
        schema = arrow_schema("states")
        cols = {f.name: pa.array(np.zeros(n), f.type) if not pa.types.is_boolean(f.type)
                else pa.array(np.zeros(n, bool)) for f in schema}
        cols["stamp"] = pa.array((np.arange(n) * 0.1e9 + states_at * 1e9).astype(np.int64))
        cols["yaw"] = pa.array(np.full(n, 0.4))
        cols["vx"], cols["v_cmd"] = pa.array(np.full(n, 0.6)), pa.array(np.full(n, 0.7))
        cols["wz"], cols["w_cmd"] = pa.array(np.full(n, 0.1)), pa.array(np.full(n, 0.2))
        write_table(pa.table(cols), folder / "states.parquet", "states")
    return folder


def expected(snap: Snapshot, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Independently of the code under test (Snapshot.lookup at the contacts stage's wheel
    points): per cell the wheels on seen cells, and those on feat_0 = 1."""
    cx, cy = snap.cell_centers()
    wx, wy = wheel_positions(cx.ravel(), cy.ravel(), np.full(cx.size, yaw), OFFSETS)
    valid = snap.lookup("is_valid", wx, wy) > 0.5
    feat = np.nan_to_num(snap.lookup("feat_0", wx, wy))
    return valid.sum(1).reshape(N, N), (feat * valid).sum(1).reshape(N, N)


def test_map_predictor_is_the_trainers_ensemble() -> None:
    ck = random_ensemble_checkpoint(["vx", "wz"])
    p = MapPredictor(ck)
    x = torch.randn(64, len(ck.columns["phi_columns"]) + 2)
    mine, theirs = p.moments(x), predict(ck.ensemble.eval(), x)
    torch.testing.assert_close(mine.mu_z, theirs.mu, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(mine.s2_ale, theirs.s2_ale, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(mine.s2_epi, theirs.s2_epi, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(mine.mu, theirs.mu * p.y_std + p.y_mean)


def test_every_cell_is_predicted_with_the_robot_there(tmp_path: Path) -> None:
    p = MapPredictor(unsure_checkpoint(tmp_path / "ck"))
    snap = snapshot(0)
    out = predict_snapshot(p, snap, 0.4, [0.6, 0.1], OFFSETS)
    seen, on_feat = expected(snap, 0.4)
    np.testing.assert_array_equal(out["wheels_seen"], seen / 4)
    whole = seen == 4
    assert 0 < whole.sum() < N * N
    assert np.isnan(out["mu_x"][~whole]).all()
    assert np.isnan(out["unfamiliar"][~whole]).all()
    # s2_epi = 18 h^2 (h = wheels on feat_0 = 1), the mean 1 (the members are symmetric)
    np.testing.assert_allclose(out["s2_epi_x"][whole], 18 * on_feat[whole] ** 2, rtol=1e-4)
    np.testing.assert_allclose(out["mu_x"][whole], 1.0, atol=1e-5)
    np.testing.assert_array_equal(out["unfamiliar"][whole], (on_feat[whole] > 0).astype(float))
    assert {0.0, 1.0} <= set(np.unique(out["unfamiliar"][whole]).tolist())
    np.testing.assert_allclose(out["s2_filter"][whole],
                               np.maximum(out["s2_ale_x"], out["s2_ale_z"])[whole]
                               + out["s2_epi_x"][whole], rtol=1e-4, atol=1e-6)
    # the map's lookups are the snapshot's (LocalMap: the nav code path)
    lm = LocalMap(snap, p.layers)
    assert lm.cells(torch.tensor([-40.0]), torch.tensor([0.0])).item() in range(lm.n_cells)


def test_the_map_is_what_navigate_predicts_there() -> None:
    """One code path: at every cell the map's layers are what navigate's model
    (EnsembleTraction) predicts for the robot standing there."""
    from ctl_data.nav.models import EnsembleTraction
    from tests.nav.test_nav import random_map

    ck = random_ensemble_checkpoint(["vx", "wz"])
    local = random_map()
    nav = EnsembleTraction(ck, "m")
    nav.set_map(local)
    snap = local.snapshot
    out = predict_snapshot(MapPredictor(ck), snap, 0.4, [0.6, -0.1], OFFSETS)
    cx, cy = snap.cell_centers()
    wx, wy = wheel_positions(cx.ravel(), cy.ravel(), np.full(cx.size, 0.4), OFFSETS)
    k = cx.size
    pred = nav.predict(torch.from_numpy(wx).float(), torch.from_numpy(wy).float(),
                       torch.tensor([[0.6, -0.1]]).expand(k, 2), torch.zeros(k, 2))
    whole = (pred.unseen == 0).numpy().reshape(snap.rows, snap.cols)
    assert 0 < whole.sum() < k
    np.testing.assert_array_equal(np.isfinite(out["mu_x"]), whole)
    mu = pred.mu.numpy().reshape(snap.rows, snap.cols, 2)
    np.testing.assert_allclose(out["mu_x"][whole], mu[..., 0][whole], rtol=1e-6)
    np.testing.assert_allclose(out["mu_z"][whole], mu[..., 1][whole], rtol=1e-6)
    y2 = ck.norm.y_std ** 2
    total = (out["s2_ale_x"] + out["s2_epi_x"]) / y2[0]
    np.testing.assert_allclose(total[whole], pred.s2[:, 0].numpy().reshape(total.shape)[whole],
                               rtol=1e-5)


def read_grids(path: Path) -> tuple[list, list]:
    """The MCAP's schemas/channels and its messages decoded with the schema it carries (as
    Foxglove does: from the FileDescriptorSet, not from our classes)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        channels = list(summary.channels.values())
        schema = summary.schemas[channels[0].schema_id]
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
        pool = descriptor_pool.DescriptorPool()
        for f in fds.file:
            pool.Add(f)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("foxglove.Grid"))
        msgs = [(m.log_time, cls.FromString(m.data)) for _, _, m in reader.iter_messages()]
    return [(schema.name, schema.encoding, channels[0].topic, channels[0].message_encoding)], msgs


def test_predict_map_end_to_end(tmp_path: Path) -> None:
    ck = unsure_checkpoint(tmp_path / "ck")
    ex = extraction(tmp_path / "ex")
    out = tmp_path / "map"
    r = runner.invoke(train_app, ["predict-map", str(ck.folder), str(ex), "--out", str(out),
                                  "--pictures", "1"])
    assert r.exit_code == 0, r.output
    assert f"{out / 'tractionmaps.parquet'}: 3 snapshot(s), tau 1.5" in r.output
    table = read_table(out / "tractionmaps.parquet", "tractionmaps")
    names = [f["name"] for f in schema_spec("tractionmaps")["fields"]]
    assert table.column_names == [*names, "feat_0"]
    assert set(PREDICTION_LAYERS) <= set(table.column_names)
    md = table_metadata(out / "tractionmaps.parquet")
    assert md["ctl.schema"] == "tractionmaps"
    assert json.loads(md["ctl.tau"]) == 1.5
    assert json.loads(md["ctl.v_columns"]) == ["vx", "wz"]
    row = table.slice(1, 1).to_pylist()[0]
    assert (row["yaw"], row["vx"], row["v_cmd"], row["wz"], row["w_cmd"]) == (0.4, 0.6, 0.7,
                                                                              0.1, 0.2)
    assert row["state_stamp"] == STAMPS[1]
    snap = map_snapshot(row)
    seen, on_feat = expected(snapshot(1), 0.4)
    whole = seen == 4
    np.testing.assert_array_equal(snap.layers["unfamiliar"][whole], on_feat[whole] > 0)
    np.testing.assert_array_equal(snap.layers["feat_0"], snapshot(1).layers["feat_0"])

    (meta, msgs) = read_grids(out / "tractionmaps.mcap")
    assert meta == [("foxglove.Grid", "protobuf", "/ctl/traction_map", "protobuf")]
    assert [t for t, _ in msgs] == STAMPS
    grid = msgs[1][1]
    fields = [f.name for f in grid.fields]
    assert fields == [*BASE_LAYERS, *PREDICTION_LAYERS]
    assert (grid.column_count, grid.cell_size.x, grid.frame_id) == (N, RES, "odom")
    assert (grid.pose.position.x, grid.pose.position.y) == (0.5 - N * RES / 2, -0.25 - N * RES / 2)
    cells = np.frombuffer(grid.data, "<f4").reshape(N, N, len(fields))
    np.testing.assert_array_equal(cells[..., fields.index("s2_epi_x")], snap.layers["s2_epi_x"])
    pngs = sorted((out / "figures").glob("*.png"))
    assert len(pngs) == 1
    assert all(p.read_bytes()[:4] == b"\x89PNG" for p in pngs)

    # same inputs, same bytes
    again = tmp_path / "again"
    r = runner.invoke(train_app, ["predict-map", str(ck.folder), str(ex), "--out", str(again),
                                  "--pictures", "0"])
    assert r.exit_code == 0, r.output
    for name in ("tractionmaps.parquet", "tractionmaps.mcap"):
        assert (again / name).read_bytes() == (out / name).read_bytes()


def test_velocity_and_heading_from_options(tmp_path: Path) -> None:
    ck = unsure_checkpoint(tmp_path / "ck")
    ex = extraction(tmp_path / "ex", with_states=False)
    out = tmp_path / "map"
    r = runner.invoke(train_app, ["predict-map", str(ck.folder), str(ex), "--out", str(out),
                                  "--speed", "0.5", "--yaw-rate", "-0.2", "--heading", "1.2",
                                  "--pictures", "0"])
    assert r.exit_code == 0, r.output
    t = read_table(out / "tractionmaps.parquet", "tractionmaps")
    assert t.column("state_stamp").null_count == 3
    assert set(t.column("vx").to_pylist()) == set(t.column("v_cmd").to_pylist()) == {0.5}
    assert set(t.column("yaw").to_pylist()) == {1.2}
    seen, _on_feat = expected(snapshot(0), 1.2)
    snap = map_snapshot(t.to_pylist()[0])
    np.testing.assert_array_equal(snap.layers["wheels_seen"], seen / 4)


def _one_error(r, match: str) -> None:  # type: ignore[no-untyped-def]
    assert r.exit_code == 1, r.output
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, r.output
    assert match in errors[0], r.output


def test_predict_map_errors(tmp_path: Path) -> None:
    ck = unsure_checkpoint(tmp_path / "ck")
    ex = extraction(tmp_path / "ex", with_states=False)
    out = tmp_path / "map"
    args = ["predict-map", str(ck.folder), str(ex), "--out", str(out)]
    _one_error(runner.invoke(train_app, args), f"{ex}: no states.parquet for the robot's own "
               "heading and velocities")
    _one_error(runner.invoke(train_app, [*args, "--speed", "20"]), "key 'speed': Input should "
               "be less than or equal to 10")
    _one_error(runner.invoke(train_app, ["predict-map", str(ck.folder), str(tmp_path),
                                         "--out", str(out), "--speed", "1"]),
               "no gridmaps.parquet")
    assert not out.exists()
    geo = tmp_path / "geo"
    store = SnapshotStore(list(BASE_LAYERS))
    store.add(snapshot(0))
    write_table(store.table(), geo / "gridmaps.parquet", "gridmaps")
    _one_error(runner.invoke(train_app, ["predict-map", str(ck.folder), str(geo), "--out",
                                         str(out), "--speed", "1", "--yaw-rate", "0",
                                         "--heading", "0"]),
               f"{geo / 'gridmaps.parquet'}: has no layer(s) feat_0 that {ck.folder} reads")
    assert not out.exists()
    far = extraction(tmp_path / "far", states_at=200.0)  # no state within 1 s of a snapshot
    _one_error(runner.invoke(train_app, ["predict-map", str(ck.folder), str(far), "--out",
                                         str(out)]),
               f"{far}: no snapshot has a state within 1 s of it")
    assert not out.exists()
    opts = ["--speed", "1", "--yaw-rate", "0", "--heading", "0", "--pictures", "0"]
    assert runner.invoke(train_app, [*args, *opts]).exit_code == 0
    before = (out / "tractionmaps.parquet").read_bytes()
    _one_error(runner.invoke(train_app, [*args, *opts, "--speed", "0.2"]),
               "tractionmaps.parquet: already exists (use --overwrite")
    assert (out / "tractionmaps.parquet").read_bytes() == before
