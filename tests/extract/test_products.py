"""The products table: each config section recomputes exactly the products that read it, and
every table's pipeline_hash is the one the manifest records for its product."""

from __future__ import annotations

import dataclasses
import json
import sys
import typing
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from ctl_data.bags import open_bag
from ctl_data.config import PipelineConfig, TractionConfig
from ctl_data.contacts import ContactSections
from ctl_data.extract import (
    FILES,
    PRODUCTS,
    STAGES,
    Product,
    extract_bag,
    parse_stages,
    plan_stages,
)
from ctl_data.extract.cache import product_hashes
from ctl_data.extract.products import BY_NAME
from ctl_data.extract.views import ProductContext, StageOutput
from ctl_data.maps import MapperSections
from ctl_data.pipeline_file import load_pipeline
from ctl_data.tables import read_table
from ctl_data.traction import TractionSections
from ctl_data.visual.backbone import resolve_precision
from tests.conftest import SimBags, section_hash

GEOMETRY = parse_stages("traction,elevation,snapshots,contacts")
GEO_ONLY = ["contacts.layers=[geo_trav]"]  # no encoder here: geometry layers only

# one harmless change per section of the pipeline, and the products that read that section
CHANGES: dict[str, tuple[str, set[str]]] = {
    "name": ("name=renamed", set()),
    "robot": ("robot.wheel_offsets=[[0.2,0.2],[0.2,-0.2],[-0.2,0.2],[-0.2,-0.2]]", {"contacts"}),
    "frames": ("frames.odom=world", {"gridmaps", "contacts"}),
    "topics": ("topics.camera_info=/elsewhere", {"traction", "gridmaps"}),
    "extrinsics": ("extrinsics.unused_frame={translation: [1.0, 0.0, 0.0]}", {"gridmaps"}),
    "odometry": ("odometry.twist_frame=parent", {"traction"}),
    "traction": ("traction.r_xi=5", {"traction"}),
    "elevation": ("elevation.outlier_sigma=3.0", {"gridmaps"}),
    "visual": ("visual.alpha=0.5", set()),  # the visual stage does not run here
    "snapshots": ("snapshots.size=2.5", {"gridmaps"}),
    "contacts": ("contacts.window=5.0", {"contacts"}),
    "dataset": ("dataset.seed=7", set()),
}


def _with_dependents(names: set[str]) -> set[str]:
    out = set(names)
    for p in PRODUCTS:  # dependencies come first in the table
        if out & set(p.depends_on):
            out.add(p.name)
    return out


@pytest.fixture(scope="module")
def small_bag(sim_bags: SimBags) -> Path:
    return sim_bags.get("park", 4, seed=3)


def _check_provenance(out: Path) -> dict[str, str]:
    manifest = json.loads((out / "manifest.json").read_text())
    hashes = {}
    for name, entry in manifest["products"].items():
        table = pq.read_table(out / FILES[name])
        md = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
        assert md["ctl.pipeline_hash"] == entry["pipeline_hash"], name
        assert md["ctl.stage_key"] == entry["key"], name
        if "pipeline_hash" in table.column_names:
            assert set(table.column("pipeline_hash").to_pylist()) <= {entry["pipeline_hash"]}
        hashes[name] = entry["pipeline_hash"]
    # samples have rows: the per-row check above was not vacuous
    assert pq.read_table(out / FILES["contacts"]).num_rows > 0
    return hashes


def test_every_section_recomputes_exactly_its_readers(small_bag: Path, tmp_path: Path) -> None:
    assert set(CHANGES) == set(PipelineConfig.model_fields)  # a new section needs a line here
    out = tmp_path / "ex"
    first = extract_bag(small_bag, load_pipeline("sim", GEO_ONLY), out, GEOMETRY)
    assert first.ran == ["traction", "gridmaps", "contacts"]
    before = _check_provenance(out)
    for section, (override, readers) in CHANGES.items():
        res = extract_bag(small_bag, load_pipeline("sim", [*GEO_ONLY, override]), out, GEOMETRY)
        want = _with_dependents(readers)
        assert set(res.ran) == want, section
        assert set(res.cached) == {"traction", "gridmaps", "contacts"} - want, section
        after = _check_provenance(out)
        assert {n for n in after if after[n] != before[n]} == want, section
        # back to the base config: everything it made is recomputed the same way
        extract_bag(small_bag, load_pipeline("sim", GEO_ONLY), out, GEOMETRY)
        assert _check_provenance(out) == before


def test_rename_keeps_rows_and_manifest_in_agreement(small_bag: Path, tmp_path: Path) -> None:
    out = tmp_path / "ex"
    extract_bag(small_bag, load_pipeline("sim", GEO_ONLY), out, GEOMETRY)
    res = extract_bag(small_bag, load_pipeline("sim", [*GEO_ONLY, "name=x"]), out, GEOMETRY)
    assert res.ran == []
    manifest = json.loads((out / "manifest.json").read_text())
    # the run's whole config is recorded at the top, each product's own provenance beside it
    assert manifest["pipeline_hash"] == load_pipeline("sim", [*GEO_ONLY, "name=x"]).hash()
    _check_provenance(out)


def _protocol_fields(proto: type) -> set[str]:
    return {n for n, v in vars(proto).items() if isinstance(v, property)}


def test_views_are_what_the_stages_declare() -> None:
    assert STAGES == ("traction", "elevation", "visual", "snapshots", "contacts")
    declared = {"traction": TractionSections, "gridmaps": MapperSections,
                "contacts": ContactSections}
    for p in PRODUCTS:
        names = set(p.section_names())
        assert names <= set(PipelineConfig.model_fields), p.name
        # the stage's own protocol names no section it is not handed
        assert _protocol_fields(declared[p.name]) <= names, p.name
        view = p.view(PipelineConfig(), set(STAGES))
        with pytest.raises(AttributeError):
            view.dataset  # noqa: B018  (no stage is handed the dataset section)
        assert typing.get_type_hints(p.sections)  # a typed dataclass
        assert dataclasses.is_dataclass(p.sections)


def test_a_plain_view_hashes_as_its_sections() -> None:
    cfg = PipelineConfig()
    p = BY_NAME["traction"]
    hashes = product_hashes({"traction": p.view(cfg, {"traction"})})
    assert hashes["traction"] == section_hash(cfg, p.section_names())


def test_visual_hash_skips_resource_knobs_and_follows_the_encoder(tmp_path: Path) -> None:
    enc = tmp_path / "enc.bin"
    enc.write_bytes(b"one")
    stages = {"elevation", "snapshots", "visual"}
    p = BY_NAME["gridmaps"]

    def h(cfg: PipelineConfig, with_visual: bool = True) -> str:
        return product_hashes({"gridmaps": p.view(cfg, stages if with_visual else
                                                  {"elevation", "snapshots"})})["gridmaps"]

    # a set precision: `auto` resolves per device (below), so only then is the device moot
    base = PipelineConfig().model_copy(update={"visual": PipelineConfig().visual.model_copy(
        update={"encoder": str(enc), "precision": "fp32"})})

    def vis(**kw: object) -> PipelineConfig:
        return base.model_copy(update={"visual": base.visual.model_copy(update=kw)})

    ref = h(base)
    assert h(vis(num_threads=7)) == ref
    assert h(vis(overlap=False)) == ref  # a resource setting: the same bits either way
    assert h(vis(device="cuda")) == ref  # where it runs, like the threads: not the result
    assert h(vis(encoder_training=base.visual.encoder_training.model_copy(
        update={"epochs": 3}))) == ref
    assert h(vis(alpha=0.9)) != ref
    # `auto` hashes with what it resolves to where it runs: an fp32 and a bf16 run never share
    # a cache entry, the same resolution does
    same = resolve_precision("auto")[0] == resolve_precision("auto", device="cuda")[0]
    assert (h(vis(precision="auto")) == h(vis(precision="auto", device="cuda"))) == same
    assert h(vis(precision="bf16")) != ref
    assert h(vis(alpha=0.9), with_visual=False) == h(base, with_visual=False)
    enc.write_bytes(b"two")
    assert h(base) != ref


@dataclasses.dataclass(frozen=True)
class _FirstHalfView:
    traction: TractionConfig


def _first_half(view: _FirstHalfView, ctx: ProductContext) -> StageOutput:
    states = read_table(ctx.out_dir / FILES["traction"], "states")
    half = states.slice(0, states.num_rows // 2)
    return StageOutput(half, {"of": states.num_rows}, f"{half.num_rows} states")


def test_a_product_from_other_products_files_is_one_entry(
        small_bag: Path, sim_bags: SimBags, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    extra = Product("first_half", "first_half.parquet", "states", ("first_half",),
                    _FirstHalfView, ("traction",), _first_half)
    table = (*PRODUCTS, extra)
    derived = {"PRODUCTS": table, "BY_NAME": {p.name: p for p in table},
               "FILES": {p.name: p.file for p in table},
               "STAGES": tuple(s for p in table for s in p.stages)}
    # the one entry, seen by every module that took the table's names
    for name, module in list(sys.modules.items()):
        if name.startswith("ctl_data.extract"):
            for attr, value in derived.items():
                if hasattr(module, attr):
                    monkeypatch.setattr(module, attr, value)
    out = tmp_path / "ex"
    res = extract_bag(small_bag, load_pipeline("sim"), out, parse_stages("first_half"))
    assert res.ran == ["traction", "first_half"]
    manifest = json.loads((out / "manifest.json").read_text())
    entry = manifest["products"]["first_half"]
    assert entry["rows"] == entry["stats"]["of"] // 2 > 0
    meta = pq.read_table(out / "first_half.parquet").schema.metadata
    assert meta[b"ctl.pipeline_hash"].decode() == entry["pipeline_hash"]
    # cached like any product; a change to the section it reads recomputes it
    again = extract_bag(small_bag, load_pipeline("sim"), out, parse_stages("first_half"))
    assert again.ran == []
    assert again.cached == ["traction", "first_half"]
    changed = extract_bag(small_bag, load_pipeline("sim", ["traction.r_xi=5"]), out,
                          parse_stages("first_half"))
    assert changed.ran == ["traction", "first_half"]
    # planned by default with what it depends on, and skipped with it
    no_cloud = sim_bags.without(small_bag, "/camera/depth/color/points")
    with open_bag(no_cloud) as bag:
        plan = plan_stages(load_pipeline("sim"), bag, None)
    assert plan.products == ["traction", "first_half"]
    assert "first_half" not in plan.skipped
