"""The extraction orchestrator end to end through the CLI, on a tiny simulated bag."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from ctl_data.bags import open_bag
from ctl_data.cli import data_app
from ctl_data.errors import ConfigError, StageError
from ctl_data.extract import extract_bag, parse_stages
from ctl_data.pipeline_file import load_pipeline
from tests.conftest import SimBags

runner = CliRunner()
GEOMETRY = "traction,elevation,snapshots,contacts"
GEO_ONLY = ["contacts.layers=[geo_trav]"]  # no encoder in these tests: geometry layers only


@pytest.fixture(scope="module")
def bag(sim_bags: SimBags) -> Path:
    return sim_bags.get("park", 8, seed=1)


def _digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.glob("*.parquet"))}


def test_extract_writes_every_product_then_caches(bag: Path, tmp_path: Path) -> None:
    out = tmp_path / "ex"
    r = runner.invoke(data_app, ["extract", str(bag), "--out", str(out), "--stages", GEOMETRY,
                                 "-q", "--debug-mcap", "--set", GEO_ONLY[0]])
    assert r.exit_code == 0, r.output
    assert "ran traction, gridmaps, contacts" in r.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"]
    assert set(manifest["products"]) == {"traction", "gridmaps", "contacts"}
    assert manifest["pipeline_hash"] == load_pipeline("sim", GEO_ONLY).hash()
    for name in ("states.parquet", "gridmaps.parquet", "samples.parquet", "gridmaps.mcap"):
        assert (out / name).exists(), name
    with open_bag(out / "gridmaps.mcap") as dbg:
        assert "/ctl/map/geo_trav" in dbg.topics
        assert "/ctl/traction" in dbg.topics
        labels = [m for _, _, _, m in dbg.messages(["/ctl/labels"])]
    states = pq.read_table(out / "states.parquet")
    assert len(labels) == states.num_rows
    assert labels[5].xi_x == states.column("xi_x")[5].as_py()  # by name, with the variances
    assert labels[5].xi_z_var == states.column("xi_z_var")[5].as_py()
    assert labels[5].saturated_x is states.column("saturated_x")[5].as_py()

    first = _digests(out)
    r = runner.invoke(data_app, ["extract", str(bag), "--out", str(out), "--stages", GEOMETRY,
                                 "-q", "--set", GEO_ONLY[0]])
    assert r.exit_code == 0, r.output
    assert "ran nothing" in r.output
    assert "nothing to do" in r.output
    assert _digests(out) == first

    # a traction-only change redoes traction and what depends on it, not the maps
    r = runner.invoke(data_app, ["extract", str(bag), "--out", str(out), "--stages", GEOMETRY,
                                 "-q", "--set", "traction.r_xi=5", "--set", GEO_ONLY[0]])
    assert r.exit_code == 0, r.output
    assert "ran traction, contacts" in r.output
    assert "up to date: gridmaps" in r.output


def test_same_inputs_same_files(bag: Path, tmp_path: Path) -> None:
    cfg = load_pipeline("sim", GEO_ONLY)
    stages = parse_stages(GEOMETRY)
    extract_bag(bag, cfg, tmp_path / "a", stages)
    extract_bag(bag, cfg, tmp_path / "b", stages)
    assert _digests(tmp_path / "a") == _digests(tmp_path / "b")


def test_interrupted_run_is_finished_by_a_rerun(bag: Path, tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = load_pipeline("sim", GEO_ONLY)
    stages = parse_stages(GEOMETRY)
    clean = tmp_path / "clean"
    extract_bag(bag, cfg, clean, stages)

    import ctl_data.contacts as contact

    def killed(*_a: object, **_k: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(contact, "wheel_samples", killed)
    out = tmp_path / "interrupted"
    with pytest.raises(KeyboardInterrupt):
        extract_bag(bag, cfg, out, stages)
    # whole files only: traction and gridmaps are there, no samples, no temporary files
    assert (out / "states.parquet").exists()
    assert not (out / "samples.parquet").exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
    assert not json.loads((out / "manifest.json").read_text())["complete"]
    monkeypatch.undo()
    res = extract_bag(bag, cfg, out, stages)
    assert res.ran == ["contacts"]
    assert set(res.cached) == {"traction", "gridmaps"}
    assert _digests(out) == _digests(clean)


def test_stage_selection_and_skips(bag: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"--stages: unknown stage\(s\) maps"):
        parse_stages("traction,maps")
    # a bag whose camera topic is not configured: visual skipped with the reason
    sim_geo = ["geo_trav", "elevation_rel"]  # the sim pipeline's geometric layers
    cfg = load_pipeline("sim", ["topics.image=null", f"contacts.layers=[{','.join(sim_geo)}]"])
    res = extract_bag(bag, cfg, tmp_path / "nocam", parse_stages("traction,elevation"))
    assert "visual" not in res.skipped  # not asked for
    res = extract_bag(bag, cfg, tmp_path / "nocam2", None)
    assert res.skipped["visual"].startswith("topics.image is not set")
    manifest = json.loads((tmp_path / "nocam2" / "manifest.json").read_text())
    assert "feature layers are absent" in manifest["skipped"]["visual"]
    # the default layers without a camera: geometry only, the manifest says why
    res = extract_bag(bag, load_pipeline("sim", ["topics.image=null"]), tmp_path / "n3", None)
    assert res.ran == ["traction", "gridmaps", "contacts"]
    manifest = json.loads((tmp_path / "n3" / "manifest.json").read_text())
    assert manifest["adjusted"]["contacts.layers"]["value"] == sim_geo
    assert manifest["adjusted"]["contacts.layers"]["why"].startswith("topics.image is not set")
    samples = pq.read_table(tmp_path / "n3" / "samples.parquet")
    assert [c for c in samples.column_names if c.startswith("phi_")] == [
        f"phi_{w}_{layer}" for w in ("fl", "fr", "rl", "rr") for layer in sim_geo]
    # the same products as asking for geometry only (the same sections handed, the same hashes)
    geo = json.loads((tmp_path / "nocam2" / "manifest.json").read_text())
    assert {n: p["pipeline_hash"] for n, p in manifest["products"].items()} == {
        n: p["pipeline_hash"] for n, p in geo["products"].items()}
    # contacts on feature layers only without the visual stage: refused before any work
    with pytest.raises(StageError, match=r"contacts\.layers has feat_0 but "
                       r"topics\.image is not set"):
        extract_bag(bag, load_pipeline("sim", ["topics.image=null", "contacts.layers=[feat_0]"]),
                    tmp_path / "n4", None)
    assert not (tmp_path / "n4").exists()
    # asking for visual explicitly without a camera topic is refused, naming the key
    r = runner.invoke(data_app, ["extract", str(bag), "--out", str(tmp_path / "x"), "-q",
                                 "--stages", "visual", "--set", "topics.image=/nope"])
    assert r.exit_code == 1
    assert "topics.image '/nope' is not in the bag" in r.output


def test_missing_tf_names_the_frame(bag: Path, tmp_path: Path) -> None:
    cfg = load_pipeline("sim", ["topics.tf_static=null"])
    with pytest.raises(StageError, match=r"no transform from frame 'base_link' to .*"
                       r"extrinsics\."):
        extract_bag(bag, cfg, tmp_path / "notf", parse_stages("elevation"))
    assert not (tmp_path / "notf" / "gridmaps.parquet").exists()


def test_several_bags_go_to_one_folder_each(bag: Path, tmp_path: Path) -> None:
    other = tmp_path / "copy.mcap"
    shutil.copy(bag, other)
    out = tmp_path / "many"
    r = runner.invoke(data_app, ["extract", str(bag), str(other), "--out", str(out), "-q",
                                 "--stages", "traction"])
    assert r.exit_code == 0, r.output
    assert (out / "park" / "states.parquet").exists()
    assert (out / "copy" / "states.parquet").exists()
    r = runner.invoke(data_app, ["extract", str(bag), str(bag), "--out", str(out), "-q"])
    assert r.exit_code == 1
    assert "share the id 'park'" in r.output


def test_extract_prints_each_line_once(sim_bags: SimBags, bag: Path, tmp_path: Path) -> None:
    # without a cloud: traction runs, the rest is skipped (cheap, and every kind of line)
    no_cloud = sim_bags.without(bag, "/camera/depth/color/points")
    args = ["extract", str(no_cloud), "--out", str(tmp_path / "ex")]
    first = runner.invoke(data_app, args)
    assert first.exit_code == 0, first.output
    assert first.output.count("ran traction") == 1
    assert "done: ran" not in first.output
    again = runner.invoke(data_app, args)
    assert again.exit_code == 0, again.output
    out = again.output
    assert out.count(f"{tmp_path / 'ex'}: ran nothing; up to date: traction (same inputs and "
                     "config: nothing to do)\n") == 1
    assert out.count("up to date") == 1
    assert out.count("nothing to do") == 1
    for stage in ("elevation", "visual", "snapshots", "contacts"):
        assert out.count(f"skipped {stage}: ") == 1, stage
        assert f"  skipped {stage}: no topic /camera/depth/color/points in the bag" in out
    # -v still shows the orchestrator's own lines
    verbose = runner.invoke(data_app, [*args, "-v"]).output
    assert "park: traction: up to date" in verbose
    assert "park: skipped elevation: " in verbose
    assert "park: done: ran" not in verbose  # nothing ran: the early return
    assert "park: nothing to do (same inputs and config)" in verbose
