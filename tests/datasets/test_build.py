"""build-dataset on hand-made extracted folders: splits, card, readers, bad input."""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml
from typer.testing import CliRunner

from ctl_data.atomic import atomic_write_json
from ctl_data.checked import write_manifest
from ctl_data.cli import data_app
from ctl_data.config import PipelineConfig
from ctl_data.contacts import wheel_samples
from ctl_data.datasets import (
    build_dataset,
    load_envs_yaml,
    load_split,
    merge_envs,
    open_dataset,
    parse_env_args,
)
from ctl_data.datasets.splits import block_split, random_split
from ctl_data.errors import ConfigError, DatasetError
from ctl_data.pipeline_file import load_pipeline
from ctl_data.tables import write_table
from ctl_data.versions import FORMATS
from tests.test_contacts import make_grids, make_states

NS = 1_000_000_000
FEATURES = {"backbone": "random-vit", "random_init": True, "seed": 0, "weights": None,
            "weights_sha256": None, "precision": "bf16", "encoder": "encoders/e1",
            "encoder_sha256": "abc",
            "encoder_method": "ae", "latent_dim": 3}


def make_folder(root: Path, bag_id: str, seconds: float = 30.0, cfg: PipelineConfig | None = None,
                speed: float = 0.5, t0: float = 100.0, valid: bool = True,
                static_map: bool = False) -> Path:
    """An extracted folder (manifest + samples.parquet) of a straight drive at ``speed``.

    ``static_map``: the layers are a function of the world cell (the robot-centred grid moves
    one cell per snapshot at the default speed), so a state reads the same values in every
    snapshot that covers its wheels (until one layer is updated, every 4th snapshot): the
    duplicates ``dataset.dedupe`` collapses."""
    cfg = cfg or PipelineConfig()
    t = t0 + np.arange(int(seconds * 10)) * 0.1
    x = speed * (t - t0)
    rng = np.random.default_rng(abs(hash(bag_id)) % 2**32)
    states = make_states(t, x, 0.0, 0.0, xi_x=0.5 + 0.5 * rng.random(len(t)))
    snaps = t0 + np.arange(0.0, seconds, 0.5)

    def invalid(k, layers):
        if not valid:
            layers["is_valid"][:] = 0.0
        if static_map:  # world column = grid column + k (centre 0.25 m = 1 cell further each)
            code = layers["geo_trav"] + k
            # feat_2 is updated every 4th snapshot: a state's rows of differing maps stay
            layers.update(geo_trav=code, feat_0=code + 10000, feat_1=-code,
                          feat_2=code * 0 + k // 4)

    grids = make_grids(snaps, [(speed * (s - t0), 0.0) for s in snaps], layer_fn=invalid)
    res = wheel_samples(states, grids, cfg, bag_id, cfg.hash())
    folder = root / bag_id
    write_table(res.table, folder / "samples.parquet", "samples",
                {"pipeline_hash": cfg.hash(), **res.metadata}, extra_fields=res.extra_fields)
    atomic_write_json(folder / "manifest.json", {
        "format_version": FORMATS["manifest"].current,
        "bag": f"/bags/{bag_id}.mcap", "bag_id": bag_id, "fingerprint": "f" + bag_id,
        "pipeline": cfg.to_dict(), "pipeline_hash": cfg.hash(), "complete": True,
        "products": {"contacts": {"key": "k", "file": "samples.parquet",
                                  "rows": res.table.num_rows, "stats": res.stats},
                     "gridmaps": {"metadata": {"features": FEATURES}}},
        "timing_s": {"contacts": 0.1},
    })
    return folder


@pytest.fixture
def folders(tmp_path):
    ex = tmp_path / "extracted"
    return {"d1": [make_folder(ex, "park_01"), make_folder(ex, "park_02", t0=500.0)],
            "d2": [make_folder(ex, "river_01", seconds=40.0)]}


def read_all(out: Path) -> pa.Table:
    import pyarrow.dataset as pads

    return pads.dataset(str(out), format="parquet", partitioning="hive").to_table()


def test_build_layout_card_and_readers(tmp_path, folders, caplog):
    cfg = PipelineConfig()
    out = tmp_path / "datasets" / "ds"
    with caplog.at_level(logging.INFO, logger="ctl_data"):
        card = build_dataset(out, folders, cfg)
    lines = [r.getMessage() for r in caplog.records if r.name == "ctl_data.datasets.build"]
    assert [ln.split(":")[0] for ln in lines if "samples (train" in ln] == ["d1", "d2"]
    for env in ("d1", "d2"):
        for split in ("train", "val", "test"):
            assert (out / f"env={env}" / f"split={split}" / "part-0.parquet").exists()
    on_disk = json.loads((out / "_card.json").read_text())
    assert on_disk == json.loads(json.dumps(card))
    assert list(on_disk["envs"]) == ["d1", "d2"]
    assert on_disk["phi_columns"][0] == "phi_fl_geo_trav"
    assert len(on_disk["phi_columns"]) == 16
    assert on_disk["v_columns"] == ["vx", "wz", "v_cmd", "w_cmd"]
    assert on_disk["label_columns"] == ["xi_x", "xi_z"]
    assert on_disk["schema_version"] == "1.1"
    assert on_disk["format_version"] == "1.1"
    assert on_disk["random_vit"] is True
    assert on_disk["backbone"]["id"] == "random-vit"
    assert on_disk["backbone"]["precision"] == "bf16"
    assert on_disk["encoder"]["sha256"] == "abc"
    assert on_disk["pipeline_hash"] == cfg.hash()
    d1 = on_disk["envs"]["d1"]
    assert [b["bag_id"] for b in d1["bags"]] == ["park_01", "park_02"]
    assert sum(d1["samples"].values()) == d1["samples_total"] > 0
    assert d1["drops"]["wheel_outside"] > 0
    assert "split_guard" in d1["drops"]
    f = d1["features"]["phi_fl_geo_trav"]
    assert set(f) == {"mean", "std", "min", "max"}
    assert f["min"] <= f["mean"] <= f["max"]
    # the trainer's pipeline.yaml
    assert load_pipeline(out / "_pipeline.yaml").robot.v_limits == cfg.robot.v_limits
    # pyarrow.dataset, pandas and DuckDB read it unchanged
    table = read_all(out)
    total = sum(e["samples_total"] for e in on_disk["envs"].values())
    assert table.num_rows == total
    assert {"env", "split", "bag_id", "stamp"} <= set(
        table.column_names)
    import pandas as pd

    df = pd.read_parquet(out)
    assert len(df) == total
    assert set(df["env"].astype(str)) == {"d1", "d2"}
    df1 = pd.read_parquet(out / "env=d1")
    assert len(df1) == d1["samples_total"]
    assert set(df1["split"].astype(str)) <= {
        "train", "val", "test"}
    assert open_dataset(out).arrow().count_rows() == total
    import duckdb

    rows = duckdb.sql(f"SELECT env, split, count(*) FROM read_parquet('{out}/**/*.parquet', "
                      "hive_partitioning=true) GROUP BY env, split ORDER BY env, split").fetchall()
    assert {(e, s): n for e, s, n in rows} == {
        (e, s): n for e, c in on_disk["envs"].items() for s, n in c["samples"].items() if n}
    # our readers
    ds = open_dataset(out)
    assert ds.envs == ["d1", "d2"]
    assert ds.phi_columns == on_disk["phi_columns"]
    train = load_split(out, "d1", "train")
    assert train.num_rows == d1["samples"]["train"]
    # the trainer's reader takes it as it is
    from ctl_data.train.data import load_training_split as train_load_split

    sp = train_load_split(out, "d1", "train")
    assert sp.phi.shape == (d1["samples"]["train"], 16)
    assert sp.v.shape[1] == 4
    # no temporary folder left behind
    assert sorted(p.name for p in out.parent.iterdir()) == ["ds"]


def test_same_inputs_same_splits_and_block_no_leak(tmp_path, folders):
    cfg = PipelineConfig()
    a = build_dataset(tmp_path / "a", folders, cfg)
    b = build_dataset(tmp_path / "b", dict(reversed(list(folders.items()))), cfg)
    for env in ("d1", "d2"):
        for split in ("train", "val", "test"):
            ta = pq.read_table(tmp_path / "a" / f"env={env}" / f"split={split}" / "part-0.parquet")
            tb = pq.read_table(tmp_path / "b" / f"env={env}" / f"split={split}" / "part-0.parquet")
            assert ta.equals(tb)
        assert a["envs"][env]["samples"] == b["envs"][env]["samples"]
    table = read_all(tmp_path / "a").to_pandas()
    table["split"] = table["split"].astype(str)
    # block mode: every (bag, block) lies in one split, states of different splits are at
    # least 2 x guard apart, and no snapshot feeds two splits
    for _key, g in table.groupby(["env", "bag_id"], observed=True):
        t = (g["stamp"] - g["stamp"].min()) // (10 * NS)
        assert (g.groupby(t)["split"].nunique() == 1).all()
        assert (g.groupby("snapshot_stamp")["split"].nunique() == 1).all()
        g = g.sort_values("stamp")
        change = g["split"].to_numpy()[1:] != g["split"].to_numpy()[:-1]
        gaps = np.diff(g["stamp"].to_numpy())[change]
        assert (gaps >= 2 * NS).all()
    counts = a["envs"]["d1"]["samples"]
    total = sum(counts.values())
    assert counts["val"] > 0
    assert counts["test"] > 0
    assert 0.6 < counts["train"] / total < 0.95


def test_random_mode_and_seed(tmp_path, folders):
    cfg = PipelineConfig()
    cfg.dataset.split = "random"
    card = build_dataset(tmp_path / "r", folders, cfg)
    c = card["envs"]["d2"]["samples"]
    n = sum(c.values())
    assert abs(c["train"] - 0.8 * n) <= 1
    assert abs(c["val"] - 0.1 * n) <= 1
    s0 = random_split(1000, cfg.dataset, "d1").split
    np.testing.assert_array_equal(s0, random_split(1000, cfg.dataset, "d1").split)
    cfg.dataset.seed = 1
    assert (random_split(1000, cfg.dataset, "d1").split != s0).any()
    assert card["split"]["split"] == "random"


def test_block_split_small_inputs_get_every_split():
    cfg = PipelineConfig().dataset
    cfg.guard_seconds = 0.0
    stamp = (np.arange(300) * 0.1 * NS).astype(np.int64)  # 30 s = 3 blocks
    res = block_split(np.zeros(300, np.int64), stamp, stamp, cfg, "d1")
    assert sorted(np.unique(res.split).tolist()) == [0, 1, 2]
    assert res.blocks == {"train": 1, "val": 1, "test": 1}


def test_empty_split_refused_at_build_time_saying_which_and_why(tmp_path, folders):
    """A 12 s bag cut into 10 s blocks has 2 blocks for 3 splits: build-dataset names the
    environment, the split and the blocks, and writes nothing (the trainer would refuse it)."""
    short = make_folder(tmp_path / "ex", "short_01", seconds=12.0)
    with pytest.raises(DatasetError, match=r"environment d3: split \w+ gets no samples \(bags: "
                       r"short_01\): the \d+ samples kept fall in 2 time blocks of "
                       r"dataset.block_seconds=10 s \(train \d, val \d, test \d\); .*lower "
                       r"dataset.block_seconds, or use dataset.split=state"):
        build_dataset(tmp_path / "ds", {**folders, "d3": [short]}, PipelineConfig())
    assert not (tmp_path / "ds").exists()
    # a split given no fraction may be empty; a random split names the count
    cfg = PipelineConfig()
    cfg.dataset.fractions = (0.9, 0.1, 0.0)
    card = build_dataset(tmp_path / "ds", {"d3": [short]}, cfg)
    assert card["envs"]["d3"]["samples"]["test"] == 0
    assert card["warnings"] == []
    tiny = make_folder(tmp_path / "ex", "tiny_01", seconds=0.4)
    cfg = PipelineConfig()
    cfg.dataset.split = "random"
    with pytest.raises(DatasetError, match=r"environment d1: split .* gets no samples .*: \d "
                       r"samples are too few for dataset.fractions=\[0.8, 0.1, 0.1\]"):
        build_dataset(tmp_path / "ds2", {"d1": [tiny]}, cfg)


def test_existing_dataset_refused_then_overwritten(tmp_path, folders):
    cfg = PipelineConfig()
    out = tmp_path / "ds"
    build_dataset(out, folders, cfg)
    with pytest.raises(DatasetError, match=r"ds: dataset exists; pass --overwrite"):
        build_dataset(out, folders, cfg)
    card = build_dataset(out, {"d9": folders["d2"]}, cfg, overwrite=True)
    assert list(card["envs"]) == ["d9"]
    assert not (out / "env=d1").exists()
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("x")
    with pytest.raises(DatasetError, match=r"junk: exists and is not a dataset \(no _card.json\)"):
        build_dataset(tmp_path / "junk", folders, cfg)


def test_mixed_pipelines_refused_naming_both_hashes(tmp_path):
    ex = tmp_path / "ex"
    other = PipelineConfig()
    other.contacts.window = 5.0
    a, b = make_folder(ex, "a"), make_folder(ex, "b", cfg=other)
    from ctl_data.datasets.build import extraction_hash

    ha, hb = extraction_hash(PipelineConfig().to_dict()), extraction_hash(other.to_dict())
    with pytest.raises(DatasetError, match=rf"different pipelines: .*a \(pipeline hash {ha}\) "
                                           rf"and .*b \(pipeline hash {hb}\) \(differing "
                                           r"sections: contacts\)"):
        build_dataset(tmp_path / "ds", {"d1": [a], "d2": [b]}, PipelineConfig())
    with pytest.raises(DatasetError, match=rf"extracted with pipeline hash {hb}, but --pipeline "
                                           rf"gives {ha}"):
        build_dataset(tmp_path / "ds", {"d1": [b]}, PipelineConfig())
    # only the dataset section differs: the samples are the same, accepted
    cfg = PipelineConfig()
    cfg.dataset.seed = 7
    assert build_dataset(tmp_path / "ds", {"d1": [a]}, cfg)["split"]["seed"] == 7


def test_zero_samples_error_has_drop_counts(tmp_path):
    f = make_folder(tmp_path / "ex", "bad", valid=False)
    with pytest.raises(DatasetError, match=r"environment d1: 0 samples after drops \(bags: bad; "
                                           r"states=300, snapshots=60, pairs=\d+, "
                                           r"no_snapshot=\d+, nan_label=0, wheel_outside=\d+, "
                                           r"invalid_cell=\d+"):
        build_dataset(tmp_path / "ds", {"d1": [f]}, PipelineConfig())
    assert not (tmp_path / "ds").exists()


def test_bad_environment_arguments(tmp_path, folders):
    with pytest.raises(ConfigError, match=r"'d1': expected NAME=PATHS"):
        parse_env_args(["d1"])
    with pytest.raises(ConfigError, match=r"'=a.mcap': expected NAME=PATHS"):
        parse_env_args(["=a.mcap"])
    with pytest.raises(ConfigError, match=r"environment name 'd/1' must be letters"):
        parse_env_args(["d/1=a.mcap"])
    with pytest.raises(ConfigError, match=r"environment 'd1' is given twice"):
        parse_env_args(["d1=a.mcap", "d1=b.mcap"])
    assert parse_env_args(["d1=a.mcap,b.mcap", "d2=c"]) == {"d1": ["a.mcap", "b.mcap"],
                                                           "d2": ["c"]}
    with pytest.raises(ConfigError, match=r"environment 'd1' is given twice \(arguments and"):
        merge_envs({"d1": ["a"]}, {"d1": ["b"]})
    with pytest.raises(ConfigError, match=r"environment d1: '.*park_\*.mcap' matches nothing"):
        build_dataset(tmp_path / "ds", {"d1": [str(tmp_path / "park_*.mcap")]}, PipelineConfig())
    with pytest.raises(ConfigError, match=r"environment d1: .*nope.mcap does not exist"):
        build_dataset(tmp_path / "ds", {"d1": [str(tmp_path / "nope.mcap")]}, PipelineConfig())
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ConfigError, match=r"notes.txt is neither a bag"):
        build_dataset(tmp_path / "ds", {"d1": [str(tmp_path / "notes.txt")]}, PipelineConfig())
    with pytest.raises(ConfigError, match=r"park_01 is given twice \(environment d1 and d2\)"):
        build_dataset(tmp_path / "ds", {"d1": folders["d1"], "d2": folders["d1"][:1]},
                      PipelineConfig())


def test_envs_yaml(tmp_path, folders):
    p = tmp_path / "envs.yaml"
    p.write_text(yaml.safe_dump({"d1": [str(f) for f in folders["d1"]],
                                 "d2": str(folders["d2"][0])}, sort_keys=False))
    assert list(load_envs_yaml(p)) == ["d1", "d2"]
    p.write_text("d1: a.mcap\nd1: b.mcap\n")
    with pytest.raises(ConfigError, match=r"envs.yaml: environment 'd1' is given twice"):
        load_envs_yaml(p)
    p.write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match=r"expected a mapping of environment name -> paths"):
        load_envs_yaml(p)
    p.write_text("d1: [3]\n")
    with pytest.raises(ConfigError, match=r"environment 'd1': expected a path or a list"):
        load_envs_yaml(p)


def test_readers_refuse_unknown_major_version(tmp_path, folders):
    out = tmp_path / "ds"
    build_dataset(out, folders, PipelineConfig())
    card = json.loads((out / "_card.json").read_text())
    (out / "_card.json").write_text(json.dumps({**card, "format_version": "2.0"}))
    with pytest.raises(DatasetError, match=r"dataset format v2.0, this ctl reads v1.1; rebuild"):
        open_dataset(out)
    (out / "_card.json").write_text(json.dumps({**card, "format_version": "1.7"}))
    write_manifest(out)  # an edit the manifest vouches for: the minor version is what differs
    with pytest.warns(UserWarning, match=r"dataset format v1.7 differs from v1.1 \(minor\)"):
        open_dataset(out)
    (out / "_card.json").write_text(json.dumps({**card, "schema_version": "3.1"}))
    with pytest.raises(DatasetError, match=r"samples schema v3.1, this ctl reads v1.1.*rebuild"):
        open_dataset(out)
    (out / "_card.json").write_text(json.dumps(card))
    part = out / "env=d1" / "split=val" / "part-0.parquet"
    t = pq.read_table(part)
    pq.write_table(t.replace_schema_metadata({**t.schema.metadata,
                                              b"ctl.schema_version": b"2.0"}), part)
    write_manifest(out)  # edits the manifest vouches for: the versions are what differ
    with pytest.raises(DatasetError, match=r"part-0.parquet: written with samples schema v2.0"):
        load_split(out, "d1", "val")
    with pytest.raises(DatasetError, match=r"d7 not in the card \(it has: d1, d2\)"):
        load_split(out, "d7", "val")
    with pytest.raises(DatasetError, match=r"no dataset card"):
        open_dataset(tmp_path)


def test_extraction_manifest_of_another_major_version_refused(tmp_path, folders):
    mpath = folders["d2"][0] / "manifest.json"
    manifest = json.loads(mpath.read_text())
    fix = (r"; re-extract its bag with this version \(give build-dataset the bag, or ctl-data "
           r"extract BAG --out DIR\)$")
    for found, shown in (("2.0", "2.0"), (None, "0.0")):
        m = {k: v for k, v in manifest.items() if k != "format_version"}
        if found is not None:
            m["format_version"] = found
        mpath.write_text(json.dumps(m))
        with pytest.raises(DatasetError, match=rf"^{re.escape(str(mpath))}: written with "
                           rf"extraction manifest format v{re.escape(shown)}, this ctl reads "
                           rf"v1\.0{fix}"):
            build_dataset(tmp_path / "ds", folders, PipelineConfig())
        assert not (tmp_path / "ds").exists()  # refused before anything is written
    r = CliRunner().invoke(data_app, ["build-dataset", "--out", str(tmp_path / "ds"), "-q",
                                      f"d1={folders['d2'][0]}"])
    assert r.exit_code == 1
    assert r.output.startswith(f"error: {mpath}: written with extraction manifest format v0.0")
    mpath.write_text(json.dumps({**manifest, "format_version": "1.2"}))
    with pytest.warns(UserWarning, match=r"manifest\.json: extraction manifest format v1\.2 "
                      r"differs from v1\.0 \(minor\)"):
        card = build_dataset(tmp_path / "ds", folders, PipelineConfig())
    assert card["envs"]["d2"]["samples_total"] > 0


def test_cli_build_dataset_from_folders(tmp_path, folders):
    out = tmp_path / "datasets" / "cli"
    pipe = tmp_path / "p.yaml"
    pipe.write_text(yaml.safe_dump(PipelineConfig().to_dict()))
    r = CliRunner().invoke(data_app, ["build-dataset", "--out", str(out), f"d1={folders['d2'][0]}"])
    assert r.exit_code == 1
    assert "but --pipeline gives" in r.output
    args = ["build-dataset", "--out", str(out), "-q", "--pipeline", str(pipe),
            "d1=" + ",".join(str(f) for f in folders["d1"]), f"d2={folders['d2'][0]}"]
    r = CliRunner().invoke(data_app, args)
    assert r.exit_code == 0, r.output
    assert "2 environment(s)" in r.output
    assert (out / "_card.json").exists()
    r = CliRunner().invoke(data_app, args)
    assert r.exit_code == 1
    assert "error: " in r.output
    assert "pass --overwrite" in r.output
    r = CliRunner().invoke(data_app, ["build-dataset", "--out", str(out), "d1"])
    assert r.exit_code == 1
    assert "expected NAME=PATHS" in r.output
    envs = tmp_path / "envs.yaml"
    envs.write_text(f"d3: {folders['d2'][0]}\n")
    r = CliRunner().invoke(data_app, ["build-dataset", "--out", str(tmp_path / "y"), "-q",
                                      "--pipeline", str(pipe), "--envs", str(envs),
                                      "--set", "dataset.split=random"])
    assert r.exit_code == 0, r.output
    assert list(json.loads((tmp_path / "y" / "_card.json").read_text())["envs"]) == ["d3"]


def test_end_to_end_simulate_extract_build_read(tmp_path, sim_bags):
    """simulate -> build-dataset (extracts the bags) -> read; geometry only (no encoder)."""
    park = sim_bags.get("park", 6, seed=0, name="park_01")
    bike = sim_bags.get("bikepath", 8, seed=1, name="bikepath_01")
    out = tmp_path / "datasets" / "sim"
    # 8 s bags: time blocks would leave a split empty (refused), a random split fills all three
    geometry_only = ["--set", "topics.image=null", "--set", "contacts.layers=[geo_trav]",
                     "--set", "dataset.split=random"]
    args = ["build-dataset", "--out", str(out), "-q", *geometry_only,
            f"d1={park.parent}/park_*.mcap", f"d2={bike}"]
    r = CliRunner().invoke(data_app, args)
    assert r.exit_code == 0, r.output
    card = open_dataset(out).card
    assert list(card["envs"]) == ["d1", "d2"]
    assert card["phi_columns"] == ["phi_fl_geo_trav", "phi_fr_geo_trav", "phi_rl_geo_trav",
                                   "phi_rr_geo_trav"]
    assert card["backbone"] is None
    assert "features_absent" in card
    assert [b["bag_id"] for b in card["envs"]["d1"]["bags"]] == ["park_01"]
    work = tmp_path / "datasets" / "_extracted" / "sim"
    assert sorted(p.name for p in work.iterdir()) == ["bikepath_01", "park_01"]
    import duckdb

    n = duckdb.sql(f"SELECT count(*) FROM read_parquet('{out}/**/*.parquet', "
                   "hive_partitioning=true)").fetchall()[0]
    assert n[0] == sum(e["samples_total"] for e in card["envs"].values()) > 0
    t = load_split(out, "d1", "train")
    assert t.num_rows == card["envs"]["d1"]["samples"]["train"] > 0
    assert set(t.column("bag_id").to_pylist()) == {"park_01"}
    # a rerun reuses the extraction (cached) and gives the same files
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*.parquet")}
    manifest = (work / "park_01" / "manifest.json").read_text()
    r = CliRunner().invoke(data_app, [*args, "--overwrite"])
    assert r.exit_code == 0, r.output
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*.parquet")} == before
    assert json.loads((work / "park_01" / "manifest.json").read_text())["products"] == \
        json.loads(manifest)["products"]
    # a bag already extracted with another pipeline, mixed in as a folder: refused
    r = CliRunner().invoke(data_app, ["build-dataset", "--out", str(tmp_path / "x"), "-q",
                                      *geometry_only, "--set", "contacts.window=3",
                                      f"d1={work / 'park_01'}", f"d2={work / 'bikepath_01'}"])
    assert r.exit_code == 1
    assert "but --pipeline gives" in r.output


def test_card_is_written_only_after_every_part_reads_back(tmp_path, monkeypatch):
    """A part that does not read back as meant (here: a row short) publishes no dataset: no
    card, no folder; an existing dataset stays as it was."""
    from ctl_data.datasets import synthetic, write

    out = synthetic.make_synthetic_dataset(tmp_path / "ds", envs=1, n=50, seed=0)
    card = (out / "_card.json").read_bytes()
    real = write.write_table

    def short(table, path, *args, **kwargs):  # type: ignore[no-untyped-def]
        return real(table.slice(0, max(0, table.num_rows - 1)), path, *args, **kwargs)

    monkeypatch.setattr(write, "write_table", short)
    with pytest.raises(DatasetError, match=r"part-0\.parquet: \d+ rows written, \d+ meant; "
                       "the dataset is not published"):
        synthetic.make_synthetic_dataset(tmp_path / "new", envs=1, n=50, seed=0)
    assert not (tmp_path / "new").exists()
    with pytest.raises(DatasetError, match="not published"):
        synthetic.make_synthetic_dataset(out, envs=1, n=50, seed=1)
    assert (out / "_card.json").read_bytes() == card


def test_an_older_extraction_without_views_joins_a_new_one(folders, tmp_path):
    """A samples.parquet of schema 1.0 (no ``views``: an extraction cache of an older ctl)
    beside a 1.1 one: one view per row, and the environment builds."""
    import pyarrow.parquet as pq

    old = folders["d1"][1] / "samples.parquet"
    t = pq.read_table(old)
    meta = dict(t.schema.metadata or {})
    meta[b"ctl.schema_version"] = b"1.0"
    t = t.drop_columns(["views"]).replace_schema_metadata(meta)
    pq.write_table(t, old)
    with pytest.warns(UserWarning, match="samples schema v1.0 differs"):
        build_dataset(tmp_path / "ds", folders, PipelineConfig())
    assert read_all(tmp_path / "ds").column("views").null_count == 0

