"""The extraction orchestrator: one bag -> ``states.parquet``, ``gridmaps.parquet``,
``samples.parquet`` and ``manifest.json``.

It owns everything the stages do not: checking the bag has what the chosen stages need (before
any work), one time-ordered pass over the bag with bounded memory, pairing clouds with images and
odometry poses, scheduling the 2 Hz snapshots, caching, atomic writes and the manifest.

Stages (``--stages``): ``traction`` (EKF + smoother -> states), ``elevation``, ``visual`` and
``snapshots`` (together -> gridmaps: the terrain mapper), ``contacts`` (wheel-contact samples
from states x gridmaps). A stage's dependencies are added to the plan; those already done with
the same inputs and config are reused from the cache, not rerun.

Caching: each product has a key = hash(bag fingerprint, the config sections it reads, software
version[, encoder file hash]). The manifest, rewritten atomically after each product, records
the keys; a rerun skips products whose key and file are unchanged. Interrupted runs leave only
whole files behind (every write is temp-file + rename), so a rerun finishes the job.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa

from ctl_data import __version__
from ctl_data.bag_pass import BagPass, BagProgress, odom_arrays
from ctl_data.bags import Bag, open_bag
from ctl_data.bags import decode as dec
from ctl_data.config import PipelineConfig, section_hash
from ctl_data.errors import ConfigError, StageError
from ctl_data.tables import atomic_write_json, read_table, write_table

STAGES = ("traction", "elevation", "visual", "snapshots", "contacts")
MANIFEST = "manifest.json"
FILES = {"traction": "states.parquet", "maps": "gridmaps.parquet", "contacts": "samples.parquet"}


@dataclass
class Plan:
    """What to compute for one bag."""

    traction: bool = False
    maps: bool = False
    visual: bool = False
    contacts: bool = False
    skipped: dict[str, str] = field(default_factory=dict)


@dataclass
class ExtractResult:
    out_dir: Path
    ran: list[str]
    cached: list[str]
    skipped: dict[str, str]
    manifest: dict[str, Any]


def parse_stages(text: str | Sequence[str] | None) -> list[str] | None:
    """``"traction,elevation"`` -> list; ``None`` = every stage the bag has inputs for."""
    if text is None:
        return None
    items = text.split(",") if isinstance(text, str) else list(text)
    names = [s.strip() for s in items if s.strip()]
    bad = [s for s in names if s not in STAGES]
    if bad:
        raise ConfigError(
            f"--stages: unknown stage(s) {', '.join(bad)} (known: {', '.join(STAGES)})"
        )
    return names


def plan_stages(cfg: PipelineConfig, bag: Bag, requested: list[str] | None) -> Plan:
    """Decide the stages, checking every input topic before any work starts."""
    explicit = requested is not None
    want = set(requested) if requested is not None else set(STAGES)
    if "contacts" in want:
        want |= {"traction", "elevation", "snapshots"}
    if "visual" in want:
        want |= {"elevation", "snapshots"}
    if want & {"elevation", "snapshots"}:
        want |= {"elevation", "snapshots"}
    plan = Plan()
    # odometry is needed by every stage (traction labels; poses for the maps)
    bag.require(cfg.topics.odom, "topics.odom", dec.ODOM_TYPES)
    if "traction" in want:
        bag.require(cfg.topics.cmd, "topics.cmd", dec.TWIST_TYPES)
        plan.traction = True
    topics = bag.topics
    if "elevation" in want:
        cloud = cfg.topics.cloud
        if explicit or (cloud is not None and cloud in topics):
            bag.require(cloud, "topics.cloud", dec.CLOUD_TYPES)
            plan.maps = True
        else:
            why = "topics.cloud is not set" if cloud is None else f"no topic {cloud} in the bag"
            for s in ("elevation", "visual", "snapshots", "contacts"):
                plan.skipped[s] = f"{why} (point clouds are needed for the terrain maps)"
    if plan.maps and "visual" in want:
        image, info = cfg.topics.image, cfg.topics.camera_info
        have = image is not None and image in topics and info is not None and info in topics
        if explicit and "visual" in (requested or []) or have:
            bag.require(image, "topics.image", dec.IMAGE_TYPES)
            bag.require(info, "topics.camera_info", dec.CAMERA_INFO_TYPES)
            plan.visual = True
        else:
            missing = image if image is None or image not in topics else info
            key = "topics.image" if missing == image else "topics.camera_info"
            plan.skipped["visual"] = (
                f"{key} is not set" if missing is None else f"no topic {missing} in the bag"
            ) + ": feature layers are absent"
    plan.contacts = "contacts" in want and plan.traction and plan.maps
    feats = [layer for layer in cfg.contacts.layers if layer.startswith("feat_")]
    if plan.contacts and feats and not plan.visual:
        why = plan.skipped.get("visual", "the visual stage is not selected")
        raise StageError(
            f"{bag.path}: contacts.layers has {', '.join(feats)} but {why}; add the visual "
            "stage, or read geometry only: --set 'contacts.layers=[geo_trav]'"
        )
    return plan


def _digest(*parts: Any) -> str:
    text = json.dumps(parts, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def bag_fingerprint(bag: Bag) -> str:
    """Cheap content fingerprint: time span, and per-topic type and count."""
    topics = {t: (i.msgtype, i.count) for t, i in bag.topics.items()}
    return _digest(bag.start_ns, bag.end_ns, topics)


def _encoder_hash(cfg: PipelineConfig) -> str | None:
    if cfg.visual.encoder is None:
        return None
    root = Path(cfg.visual.encoder)
    files = sorted(p for p in root.glob("*") if p.is_file()) if root.is_dir() else [root]
    h = hashlib.sha256()
    for p in files:
        if p.exists():
            h.update(p.name.encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


def stage_keys(cfg: PipelineConfig, plan: Plan, fingerprint: str) -> dict[str, str]:
    keys: dict[str, str] = {}
    keys["traction"] = _digest(
        fingerprint, section_hash(cfg, ["topics", "odometry", "traction"]), __version__
    )
    map_sections = ["topics", "frames", "extrinsics", "elevation", "snapshots", "robot"]
    visual = None
    if plan.visual:
        # what the features depend on: not the thread count (a resource knob) nor the encoder's
        # training settings (the encoder's own file hash stands for those)
        visual = {k: v for k, v in cfg.visual.model_dump(mode="json").items()
                  if k not in ("num_threads", "encoder_training")}
    keys["maps"] = _digest(
        fingerprint, section_hash(cfg, map_sections), visual,
        _encoder_hash(cfg) if plan.visual else None, __version__,
    )
    keys["contacts"] = _digest(
        keys["traction"], keys["maps"], section_hash(cfg, ["robot", "contacts"]), __version__
    )
    return keys


def _load_manifest(out_dir: Path) -> dict[str, Any]:
    path = out_dir / MANIFEST
    if not path.exists():
        return {}
    try:
        data: dict[str, Any] = json.loads(path.read_text())
        return data
    except (OSError, json.JSONDecodeError):
        return {}  # a damaged manifest only costs a recomputation


def _cached(manifest: dict[str, Any], product: str, key: str, out_dir: Path) -> bool:
    entry = manifest.get("products", {}).get(product)
    return bool(entry and entry.get("key") == key and (out_dir / FILES[product]).exists())


def extract_bag(
    bag_path: str | Path,
    cfg: PipelineConfig,
    out_dir: str | Path,
    stages: list[str] | None = None,
    progress: bool = False,
    position: int = 0,
    log: Callable[[str], None] | None = None,
    debug_mcap: bool = False,
    torch_threads: int | None = None,
) -> ExtractResult:
    """Run the planned stages over one bag into ``out_dir`` (cached, atomic, manifest last).

    ``debug_mcap`` also writes ``out_dir/maps.mcap`` (:mod:`ctl_data.debug_mcap`)."""
    out = Path(out_dir)
    say = log or (lambda _m: None)
    with open_bag(bag_path) as bag:
        plan = plan_stages(cfg, bag, stages)
        fingerprint = bag_fingerprint(bag)
        keys = stage_keys(cfg, plan, fingerprint)
        manifest = _load_manifest(out)
        if manifest.get("fingerprint") not in (None, fingerprint):
            manifest = {}  # another bag was extracted here before: start over
        todo = {
            "traction": plan.traction and not _cached(manifest, "traction", keys["traction"], out),
            "maps": plan.maps and not _cached(manifest, "maps", keys["maps"], out),
            "contacts": plan.contacts and not _cached(manifest, "contacts", keys["contacts"], out),
        }
        wanted = [p for p, on in (("traction", plan.traction), ("maps", plan.maps),
                                  ("contacts", plan.contacts)) if on]
        cached = [p for p in wanted if not todo[p]]
        base: dict[str, Any] = {
            "bag": str(Path(bag_path).resolve()),
            "bag_id": bag_id(bag_path),
            "fingerprint": fingerprint,
            "pipeline": cfg.to_dict(),
            "pipeline_hash": cfg.hash(),
            "ctl_version": __version__,
            "products": {p: manifest["products"][p] for p in cached},
            "skipped": plan.skipped,
            "complete": False,
        }
        if not any(todo.values()):
            base["complete"] = True
            atomic_write_json(out / MANIFEST, {**manifest, **base,
                                               "timing_s": manifest.get("timing_s", {})})
            if debug_mcap and plan.maps:
                _debug(out, cfg, say)
            return ExtractResult(out, [], cached, plan.skipped, base)
        out.mkdir(parents=True, exist_ok=True)
        timing: dict[str, float] = {}
        mapper = None
        if todo["maps"]:
            from ctl_data.mapping import TerrainMapper

            features = None
            if plan.visual:
                from ctl_data.visual import FeatureExtractor

                vis = cfg.visual
                if torch_threads is not None:  # a resource setting: not part of the config
                    vis = vis.model_copy(update={"num_threads": torch_threads})
                features = FeatureExtractor.from_config(vis)
            mapper = TerrainMapper(cfg, features)
        need_pass = todo["traction"] or todo["maps"]
        p = BagPass(bag, cfg, Plan(traction=todo["traction"], maps=todo["maps"],
                                 visual=plan.visual and todo["maps"]), mapper)
        if need_pass:
            t0 = time.perf_counter()
            p.read_static()
            bar = BagProgress(progress, (bag.end_ns - bag.start_ns) / 1e9, bag_id(bag_path),
                            position)
            try:
                p.run(bar)
            finally:
                bar.close()
            p.check()
            timing["read_and_map"] = time.perf_counter() - t0
    products: dict[str, Any] = base["products"]
    if todo["traction"]:
        from ctl_data.traction import estimate_traction

        t0 = time.perf_counter()
        odom_ns, odom, cmd_ns, cmd = odom_arrays(p)
        res = estimate_traction(odom_ns, odom, cmd_ns, cmd, cfg, source=str(bag_path))
        write_table(res.table, out / FILES["traction"], "states",
                    {"pipeline_hash": cfg.hash(), "stage_key": keys["traction"],
                     "bag_id": bag_id(bag_path)})
        products["traction"] = {"key": keys["traction"], "file": FILES["traction"],
                                "rows": res.table.num_rows, "stats": res.stats}
        timing["traction"] = time.perf_counter() - t0
        _write_manifest(out, base, timing)
        say(f"{bag_id(bag_path)}: traction: {res.table.num_rows} states")
    if todo["maps"]:
        assert mapper is not None
        t0 = time.perf_counter()
        mres = mapper.finish()
        md = {"pipeline_hash": cfg.hash(), "stage_key": keys["maps"], "bag_id": bag_id(bag_path),
              **{f"map.{k}": v for k, v in (mres.metadata or {}).items()}}
        feats = [n for n in mres.table.column_names if n.startswith("feat_")]
        write_table(mres.table, out / FILES["maps"], "gridmaps", md,
                    extra_fields=[(n, "list<float32>") for n in feats])
        products["maps"] = {"key": keys["maps"], "file": FILES["maps"],
                            "rows": mres.table.num_rows, "stats": {**mres.stats, **p.counts},
                            "metadata": mres.metadata, "visual": plan.visual}
        timing["maps_finish"] = time.perf_counter() - t0
        _write_manifest(out, base, timing)
        say(f"{bag_id(bag_path)}: maps: {mres.table.num_rows} snapshots")
    if todo["contacts"]:
        from ctl_data.contact import wheel_samples

        t0 = time.perf_counter()
        states = read_table(out / FILES["traction"], "states")
        grids = _read_gridmaps(out / FILES["maps"])
        cres = wheel_samples(states, grids, cfg, bag_id=bag_id(bag_path))
        write_table(cres.table, out / FILES["contacts"], "samples",
                    {"pipeline_hash": cfg.hash(), "stage_key": keys["contacts"],
                     "bag_id": bag_id(bag_path), **cres.metadata},
                    extra_fields=cres.extra_fields)
        products["contacts"] = {"key": keys["contacts"], "file": FILES["contacts"],
                                "rows": cres.table.num_rows, "stats": cres.stats}
        timing["contacts"] = time.perf_counter() - t0
        say(f"{bag_id(bag_path)}: contacts: {cres.table.num_rows} samples")
    base["complete"] = True
    _write_manifest(out, base, timing)
    if debug_mcap and plan.maps:
        _debug(out, cfg, say)
    ran = [k for k, v in todo.items() if v]
    return ExtractResult(out, ran, cached, plan.skipped, base)


def _debug(out: Path, cfg: PipelineConfig, say: Callable[[str], None]) -> None:
    from ctl_data.debug_mcap import write_debug_mcap

    path = write_debug_mcap(out, cfg.frames.odom)
    say(f"{out.name}: maps for Foxglove: {path} (open it together with the bag)")


def _read_gridmaps(path: Path) -> pa.Table:
    return read_table(path, "gridmaps")


def _write_manifest(out: Path, base: dict[str, Any], timing: dict[str, float]) -> None:
    atomic_write_json(out / MANIFEST, {**base, "timing_s": {k: round(v, 4)
                                                            for k, v in timing.items()}})


def bag_id(path: str | Path) -> str:
    """A bag's id: its file (or folder) name without the extension."""
    p = Path(path)
    return p.stem if p.is_file() or p.suffix in {".mcap", ".bag", ".db3"} else p.name


def _extract_worker(
    args: tuple[str, dict[str, Any], str, list[str] | None, bool, int, bool, int],
) -> ExtractResult:
    from ctl_data.config import pipeline_from_dict

    bag, cfg_dict, out, stages, progress, position, debug, threads = args
    cfg = pipeline_from_dict(cfg_dict)
    return extract_bag(bag, cfg, out, stages, progress=progress, position=position,
                       debug_mcap=debug, torch_threads=threads)


def extract_many(
    bags: Sequence[str | Path],
    cfg: PipelineConfig,
    out_dir: str | Path,
    stages: list[str] | None = None,
    workers: int = 1,
    progress: bool = False,
    log: Callable[[str], None] | None = None,
    debug_mcap: bool = False,
) -> list[ExtractResult]:
    """Extract several bags: into ``out_dir`` for one bag, ``out_dir/<bag id>/`` for several."""
    out = Path(out_dir)
    if not bags:
        raise ConfigError("extract: no bag given")
    ids = [bag_id(b) for b in bags]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise ConfigError(f"extract: several bags share the id {dupes[0]!r}; their outputs "
                          "would collide (rename one)")
    dests = [out] if len(bags) == 1 else [out / i for i in ids]
    if workers <= 1 or len(bags) == 1:
        return [extract_bag(b, cfg, d, stages, progress=progress, log=log, debug_mcap=debug_mcap)
                for b, d in zip(bags, dests, strict=True)]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    # Processes, not threads, share the cores: more torch threads than cores per process make
    # every worker spin (several times slower than one thread each).
    per_worker = max(1, (os.cpu_count() or 1) // workers)
    threads = min(cfg.visual.num_threads, per_worker)
    jobs = [(str(b), cfg.to_dict(), str(d), stages, progress, i, debug_mcap, threads)
            for i, (b, d) in enumerate(zip(bags, dests, strict=True))]
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
        return list(ex.map(_extract_worker, jobs))
