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
import heapq
import json
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ctl_data import __version__
from ctl_data.bags import Bag, open_bag
from ctl_data.bags import decode as dec
from ctl_data.config import PipelineConfig, section_hash
from ctl_data.errors import ConfigError, MessageError, StageError
from ctl_data.frames import PoseTrack, StaticTransforms
from ctl_data.tables import atomic_write_json, read_table, write_table

STAGES = ("traction", "elevation", "visual", "snapshots", "contacts")
MANIFEST = "manifest.json"
FILES = {"traction": "states.parquet", "maps": "gridmaps.parquet", "contacts": "samples.parquet"}

# A snapshot at time s is taken once odometry has passed s + SNAPSHOT_LATENCY, so that clouds
# stamped up to s (which may be logged a little after s) are fused into it.
SNAPSHOT_LATENCY_NS = 200_000_000
# An image is paired with a cloud when their stamps differ by at most this much.
IMAGE_PAIRING_NS = 50_000_000
IMAGE_BUFFER = 8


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
    want = set(requested if explicit else STAGES)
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
    if plan.visual:
        map_sections.append("visual")
    keys["maps"] = _digest(
        fingerprint, section_hash(cfg, map_sections), plan.visual,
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


class _Progress:
    """Bag-seconds progress (tqdm), or nothing."""

    def __init__(self, enabled: bool, total_s: float, desc: str, position: int = 0) -> None:
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=round(total_s, 1), unit="bag-s", desc=desc, position=position,
                            dynamic_ncols=True, leave=True,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} "
                            "bag-s [{elapsed}<{remaining}, {rate_fmt}]")
        self.t0 = 0
        self.done = 0.0

    def update(self, log_ns: int) -> None:
        if self.bar is None:
            return
        if not self.t0:
            self.t0 = log_ns
        now = round((log_ns - self.t0) / 1e9, 1)
        if now > self.done:
            self.bar.update(now - self.done)
            self.done = now

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class _Pass:
    """State of the single time-ordered pass over one bag."""

    def __init__(self, bag: Bag, cfg: PipelineConfig, plan: Plan, mapper: Any) -> None:
        self.bag, self.cfg, self.plan, self.mapper = bag, cfg, plan, mapper
        self.odom_ns: list[int] = []
        self.odom: list[tuple[float, ...]] = []
        self.cmd_ns: list[int] = []
        self.cmd: list[tuple[float, float]] = []
        self.track = PoseTrack()
        self.pending: list[tuple[int, int, dec.Cloud]] = []  # heap by stamp
        self.images: deque[tuple[int, str, Any]] = deque(maxlen=IMAGE_BUFFER)
        self.period_ns = int(1e9 / cfg.snapshots.rate_hz)
        # images through the backbone at visual.rate_hz (small slack for stamp jitter)
        self.image_period_ns = int(0.9e9 / cfg.visual.rate_hz)
        self.last_image_ns = -(2**62)
        self.next_snap: int | None = None
        self.counts = {"clouds": 0, "clouds_before_odom": 0, "clouds_after_odom": 0,
                       "images": 0, "images_failed": 0, "clouds_with_image": 0, "snapshots": 0}
        self.tf = StaticTransforms(str(bag.path))
        self.camera: dec.CameraModel | None = None
        self._seq = 0

    # -- static inputs read before the main pass --------------------------------------------
    def read_static(self) -> None:
        cfg = self.cfg
        if cfg.topics.tf_static and cfg.topics.tf_static in self.bag.topics:
            for _, _, _, msg in self.bag.messages([cfg.topics.tf_static]):
                for parent, child, m in dec.tf_transforms(msg):
                    self.tf.add(parent, child, m)
        self.tf.add_extrinsics(cfg.frames.base, cfg.extrinsics)
        if self.plan.visual:
            assert cfg.topics.camera_info is not None
            for _, _, _, msg in self.bag.messages([cfg.topics.camera_info]):
                try:
                    self.camera = dec.camera_info(msg)
                except MessageError as err:
                    raise MessageError(f"{self.bag.path}: topic {cfg.topics.camera_info}: "
                                       f"{err}") from err
                break
            if self.camera is None:
                raise StageError(f"{self.bag.path}: no message on {cfg.topics.camera_info}")
            self.base_T_camera = self.tf.lookup(cfg.frames.base, self.camera.frame_id)

    # -- the main pass ----------------------------------------------------------------------
    def run(self, progress: _Progress) -> None:
        cfg, plan = self.cfg, self.plan
        topics = [cfg.topics.odom]
        if plan.traction:
            topics.append(cfg.topics.cmd)
        if plan.maps:
            topics.append(cfg.topics.cloud)  # type: ignore[arg-type]
        if plan.visual:
            topics.append(cfg.topics.image)  # type: ignore[arg-type]
        for topic, msgtype, log_ns, msg in self.bag.messages(topics):
            progress.update(log_ns)
            if topic == cfg.topics.odom:
                ns = dec.header_or_log_ns(msg, log_ns)
                self.odom_ns.append(ns)
                self.odom.append(dec.odometry_row(msg))
                if plan.maps:
                    pose = dec.odometry_pose(msg)
                    if np.all(np.isfinite(pose)):
                        self.track.append(ns, pose)
                        if self.next_snap is None:
                            self.next_snap = ns + self.period_ns
                        self._drain(self.track.last_ns)
            elif topic == cfg.topics.cmd:
                self.cmd_ns.append(dec.header_or_log_ns(msg, log_ns))
                self.cmd.append(dec.twist_row(msg, msgtype))
            elif topic == cfg.topics.cloud:
                try:
                    cloud = dec.pointcloud2(msg, log_ns)
                except MessageError as err:
                    raise MessageError(f"{self.bag.path}: topic {topic}: {err}") from err
                self.counts["clouds"] += 1
                heapq.heappush(self.pending, (cloud.stamp_ns, self._seq, cloud))
                self._seq += 1
            elif topic == cfg.topics.image:
                self.images.append((dec.header_or_log_ns(msg, log_ns), msgtype, msg))
        if plan.maps and len(self.track):
            self._drain(self.track.last_ns + SNAPSHOT_LATENCY_NS, final=True)
            self.counts["clouds_after_odom"] += len(self.pending)
            self.pending.clear()

    def _drain(self, now: int, final: bool = False) -> None:
        while True:
            c = self.pending[0][0] if self.pending else None
            s = self.next_snap
            assert s is not None
            if c is not None and c <= min(now, s):
                self._integrate(heapq.heappop(self.pending)[2])
            elif s + SNAPSHOT_LATENCY_NS <= now and (not final or s <= self.track.last_ns):
                self.mapper.snapshot(s, self.track.at(s))
                self.counts["snapshots"] += 1
                self.next_snap = s + self.period_ns
            else:
                return

    def _integrate(self, cloud: dec.Cloud) -> None:
        if cloud.stamp_ns < self.track.first_ns:
            self.counts["clouds_before_odom"] += 1
            return
        odom_T_base = self.track.at(cloud.stamp_ns)
        base_T_sensor = self.tf.lookup(self.cfg.frames.base, cloud.frame_id)
        image = None
        due = cloud.stamp_ns - self.last_image_ns >= self.image_period_ns
        if self.plan.visual and self.images and due:
            stamp, msgtype, msg = min(self.images, key=lambda im: abs(im[0] - cloud.stamp_ns))
            if abs(stamp - cloud.stamp_ns) <= IMAGE_PAIRING_NS:
                self.counts["images"] += 1
                try:
                    image = dec.image_rgb(msg, msgtype)
                    self.counts["clouds_with_image"] += 1
                    self.last_image_ns = cloud.stamp_ns
                except MessageError:
                    self.counts["images_failed"] += 1
        self.mapper.add_cloud(
            cloud, odom_T_base, base_T_sensor,
            image=image, camera=self.camera if image is not None else None,
            base_T_camera=self.base_T_camera if image is not None else None,
        )

    def check(self) -> None:
        if self.plan.visual and self.counts["images"] and self.counts["images_failed"] == \
                self.counts["images"]:
            raise MessageError(f"{self.bag.path}: topic {self.cfg.topics.image}: none of the "
                               f"{self.counts['images']} images decodes")


def _odom_arrays(p: _Pass) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    odom_ns = np.asarray(p.odom_ns, dtype=np.int64)
    odom = np.asarray(p.odom, dtype=np.float64).reshape(-1, 6)
    cmd_ns = np.asarray(p.cmd_ns, dtype=np.int64)
    cmd = np.asarray(p.cmd, dtype=np.float64).reshape(-1, 2)
    return odom_ns, odom, cmd_ns, cmd


def extract_bag(
    bag_path: str | Path,
    cfg: PipelineConfig,
    out_dir: str | Path,
    stages: list[str] | None = None,
    progress: bool = False,
    position: int = 0,
    log: Callable[[str], None] | None = None,
) -> ExtractResult:
    """Run the planned stages over one bag into ``out_dir`` (cached, atomic, manifest last)."""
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
        base = {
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
            return ExtractResult(out, [], cached, plan.skipped, base)
        out.mkdir(parents=True, exist_ok=True)
        timing: dict[str, float] = {}
        mapper = None
        if todo["maps"]:
            from ctl_data.mapping import TerrainMapper

            features = None
            if plan.visual:
                from ctl_data.visual import FeatureExtractor

                features = FeatureExtractor.from_config(cfg.visual)
            mapper = TerrainMapper(cfg, features)
        need_pass = todo["traction"] or todo["maps"]
        p = _Pass(bag, cfg, Plan(traction=todo["traction"], maps=todo["maps"],
                                 visual=plan.visual and todo["maps"]), mapper)
        if need_pass:
            t0 = time.perf_counter()
            p.read_static()
            bar = _Progress(progress, (bag.end_ns - bag.start_ns) / 1e9, bag_id(bag_path),
                            position)
            try:
                p.run(bar)
            finally:
                bar.close()
            p.check()
            timing["read_and_map"] = time.perf_counter() - t0
    products = base["products"]
    if todo["traction"]:
        from ctl_data.traction import estimate_traction

        t0 = time.perf_counter()
        odom_ns, odom, cmd_ns, cmd = _odom_arrays(p)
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
    ran = [k for k, v in todo.items() if v]
    return ExtractResult(out, ran, cached, plan.skipped, base)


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
    args: tuple[str, dict[str, Any], str, list[str] | None, bool, int],
) -> ExtractResult:
    import torch

    from ctl_data.config import pipeline_from_dict

    torch.set_num_threads(1)  # one bag per process: processes, not threads, share the cores
    bag, cfg_dict, out, stages, progress, position = args
    cfg = pipeline_from_dict(cfg_dict)
    return extract_bag(bag, cfg, out, stages, progress=progress, position=position)


def extract_many(
    bags: Sequence[str | Path],
    cfg: PipelineConfig,
    out_dir: str | Path,
    stages: list[str] | None = None,
    workers: int = 1,
    progress: bool = False,
    log: Callable[[str], None] | None = None,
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
        return [extract_bag(b, cfg, d, stages, progress=progress, log=log)
                for b, d in zip(bags, dests, strict=False)]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    jobs = [(str(b), cfg.to_dict(), str(d), stages, progress, i)
            for i, (b, d) in enumerate(zip(bags, dests, strict=False))]
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
        return list(ex.map(_extract_worker, jobs))
