"""The extraction orchestrator: one bag -> ``states.parquet``, ``gridmaps.parquet``,
``samples.parquet`` and ``manifest.json``.

It owns everything the stages do not: checking the bag has what the chosen stages need (before
any work, :mod:`~ctl_data.extract.plan`), one time-ordered pass over the bag with bounded memory
(:mod:`~ctl_data.extract.bag_pass`), caching (:mod:`~ctl_data.extract.cache`), atomic writes and
the manifest. What each product is, reads and depends on is the table in
:mod:`~ctl_data.extract.products`, and this module walks it; the one exception is the pass over
the bag (:func:`_bag_pass`), wired by hand to the products that read the bag (traction's
odometry and commands, gridmaps' clouds and images).

Stages (``--stages``): ``traction`` (EKF + smoother -> states), ``elevation``, ``visual`` and
``snapshots`` (together -> gridmaps: the GridMapper), ``contacts`` (wheel-contact samples
from states x gridmaps). A stage's dependencies are added to the plan; those already done with
the same inputs and config are reused from the cache, not rerun.

Caching: each product has a key = hash(bag fingerprint, its ``pipeline_hash``, software
version); see :mod:`ctl_data.extract.cache`. The manifest, rewritten atomically after each
product, records both per product; a rerun skips products whose key and file are unchanged.
Interrupted runs leave only whole files behind (every write is temp-file + rename), so a rerun
finishes the job.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ctl_data import __version__
from ctl_data.atomic import atomic_write_json, atomic_write_text, file_sha256
from ctl_data.bags import open_bag
from ctl_data.config import PipelineConfig
from ctl_data.errors import ConfigError, OutputError
from ctl_data.executor import (
    ExecutorSpec,
    Resources,
    raise_failures,
    run_jobs,
    where,
)
from ctl_data.extract.bag_pass import BagPass, BagProgress
from ctl_data.extract.cache import (
    MANIFEST,
    MANIFEST_VERSION,
    bag_fingerprint,
    is_cached,
    load_manifest,
    product_hashes,
    product_keys,
    write_manifest,
)
from ctl_data.extract.plan import plan_stages
from ctl_data.extract.products import BY_NAME
from ctl_data.extract.views import GridmapsView, ProductContext
from ctl_data.heap import release_free_memory
from ctl_data.locks import output_lock
from ctl_data.tables import write_table

if TYPE_CHECKING:
    from ctl_data.bags import Bag
    from ctl_data.maps.mapper import GridMapper

log = logging.getLogger(__name__)


@dataclass
class ExtractResult:
    out_dir: Path
    ran: list[str]
    cached: list[str]
    skipped: dict[str, str]
    manifest: dict[str, Any]
    # extract with no --pipeline: which pipeline the bag got, in a line, and where it is saved
    pipeline_line: str | None = None
    pipeline_file: Path | None = None


#: ``extract`` with no ``--pipeline``: bag, ``--set`` overrides -> the bag's pipeline, its YAML
#: text (None: a shipped one) and a line saying which (``init_pipeline.pipeline_for_bag``).
PipelineFor = Callable[[str, Sequence[str]], tuple[PipelineConfig, str | None, str]]


def extract_bag(
    bag_path: str | Path,
    cfg: PipelineConfig,
    out_dir: str | Path,
    stages: list[str] | None = None,
    progress: bool = False,
    position: int = 0,
    debug_mcap: bool = False,
    torch_threads: int | None = None,
    overwrite: bool = False,
) -> ExtractResult:
    """Run the planned stages over one bag into ``out_dir`` (cached, atomic, manifest last).

    The folder's lock (:func:`ctl_data.locks.output_lock`) is held for the run: a second run
    into it is refused.

    Args:
        bag_path: an MCAP file, a rosbag2 folder or a ROS 1 bag.
        cfg: the pipeline.
        out_dir: the extraction folder (created).
        stages: the ``--stages`` values (:func:`~ctl_data.extract.plan.parse_stages`); None:
            every stage the bag has inputs for.
        progress: show a progress bar (at row ``position``).
        position: the bar's row, for several bags at once.
        debug_mcap: also write ``out_dir/gridmaps.mcap`` (:mod:`ctl_data.extract.debug_mcap`).
        torch_threads: the backbone's threads (None: ``visual.num_threads``).
        overwrite: replace another bag's extraction in ``out_dir`` (its products recomputed).

    Returns:
        What ran, what was cached or skipped, and the manifest.

    Raises:
        BagError: the bag cannot be read.
        TopicError: a topic the plan needs is missing or of another type.
        ConfigError: the selected stages cannot run on this bag with this pipeline.
        MessageError: the messages are unusable (NaNs, time jumps, empty clouds, ...).
        StageError: a stage cannot run on these inputs (e.g. a frame transform is missing).
        OutputError: ``out_dir`` is in use by another run, or holds another bag's extraction
            and ``overwrite`` is not given.
    """
    out = Path(out_dir)
    bid = bag_id(bag_path)
    with output_lock(out, f"extract {bid}"):
        return _extract_locked(bag_path, cfg, out, bid, stages, progress, position, debug_mcap,
                               torch_threads, overwrite)


def _extract_locked(bag_path: str | Path, cfg: PipelineConfig, out: Path, bid: str,
                    stages: list[str] | None, progress: bool, position: int, debug_mcap: bool,
                    torch_threads: int | None, overwrite: bool) -> ExtractResult:
    with open_bag(bag_path) as bag:
        plan = plan_stages(cfg, bag, stages)
        fingerprint = bag_fingerprint(bag)
        handed = plan.config or cfg  # the pipeline less what the plan could not feed
        views = {name: BY_NAME[name].view(handed, plan.stages) for name in plan.products}
        hashes = product_hashes(views)
        keys = product_keys(hashes, fingerprint)
        manifest = load_manifest(out)
        if manifest.get("fingerprint") not in (None, fingerprint):
            if not overwrite:
                raise OutputError(
                    f"{out}: holds the extraction of another bag ({manifest.get('bag')}, "
                    f"fingerprint {manifest.get('fingerprint')}; {bag_path} has {fingerprint}); "
                    "pass --overwrite to replace it, or choose another --out")
            manifest = {}  # replace the other bag's extraction: start over
        todo: list[str] = []
        for n in plan.products:  # a product recomputed recomputes what depends on it
            if not is_cached(manifest, n, keys[n], hashes[n], out) or \
                    any(d in todo for d in BY_NAME[n].depends_on):
                todo.append(n)
        cached = [n for n in plan.products if n not in todo]
        # DEBUG, as the other lines the extract command prints itself from the ExtractResult
        for name in cached:
            log.debug("%s: %s: up to date", bid, name)
        for stage, why in plan.skipped.items():
            log.debug("%s: skipped %s: %s", bid, stage, why)
        base: dict[str, Any] = {
            "format_version": MANIFEST_VERSION,
            "bag": str(Path(bag_path).resolve()),
            "bag_id": bid,
            "fingerprint": fingerprint,
            "pipeline": cfg.to_dict(),
            "pipeline_hash": cfg.hash(),  # the whole config of this run; products have theirs
            "ctl_version": __version__,
            "products": {n: manifest["products"][n] for n in cached},
            "skipped": plan.skipped,
            "adjusted": plan.adjusted,
            "complete": False,
        }
        if not todo:
            base["complete"] = True
            atomic_write_json(out / MANIFEST, {**manifest, **base,
                                               "timing_s": manifest.get("timing_s", {})})
            if debug_mcap and "gridmaps" in plan:
                _debug(out, cfg)
            log.debug("%s: nothing to do (same inputs and config)", bid)
            return ExtractResult(out, [], cached, plan.skipped, base)
        out.mkdir(parents=True, exist_ok=True)
        timing: dict[str, float] = {}
        ctx = ProductContext(out, bid, str(bag_path), "")
        if any(BY_NAME[n].reads_bag for n in todo):
            ctx = _bag_pass(bag, views, todo, ctx, progress, position, torch_threads, timing)
            release_free_memory()  # what the pass freed, before the products allocate theirs
    products: dict[str, Any] = base["products"]
    for name in todo:
        product = BY_NAME[name]
        t0 = time.perf_counter()
        res = product.run(views[name], dataclasses.replace(ctx, pipeline_hash=hashes[name]))
        # what the product's arrays freed goes back to the OS before Arrow's allocator (not the
        # C heap's) takes the pages the writer needs
        release_free_memory()
        write_table(res.table, out / product.file, product.schema,
                    {"pipeline_hash": hashes[name], "stage_key": keys[name], "bag_id": bid,
                     **res.metadata}, extra_fields=res.extra_fields)
        products[name] = {"key": keys[name], "pipeline_hash": hashes[name], "file": product.file,
                          "sha256": file_sha256(out / product.file),
                          "rows": res.table.num_rows, "stats": res.stats, **res.manifest}
        timing[name] = time.perf_counter() - t0
        if name != todo[-1]:
            write_manifest(out, base, timing, where())
        log.info("%s: %s: %s -> %s", bid, name, res.summary, out / product.file)
        log.debug("%s: %s took %.2f s", bid, name, timing[name])
        del res  # the table is written: the next product does not stack on it
        release_free_memory()
    base["complete"] = True
    write_manifest(out, base, timing, where())
    if debug_mcap and "gridmaps" in plan:
        _debug(out, cfg)
    log.debug("%s: done: ran %s%s", bid, ", ".join(todo),
             f"; up to date: {', '.join(cached)}" if cached else "")
    return ExtractResult(out, todo, cached, plan.skipped, base)


def _bag_pass(bag: Bag, views: dict[str, Any], todo: list[str], ctx: ProductContext,
              progress: bool, position: int, torch_threads: int | None,
              timing: dict[str, float]) -> ProductContext:
    """The single pass feeding every product that reads the bag; returns the context with it."""
    maps: GridmapsView | None = views["gridmaps"] if "gridmaps" in todo else None
    mapper = _mapper(maps, torch_threads) if maps is not None else None
    topics = (maps or views["traction"]).topics
    traction = views["traction"] if "traction" in todo else None
    p = BagPass(bag, topics, commands=traction is not None, maps=maps, mapper=mapper,
                cmd_twist_frame=traction.odometry.cmd_twist_frame if traction else "body",
                measured=traction is not None and traction.traction.measured_motion == "imu",
                imu_axis=traction.traction.imu_yaw_axis if traction else "z")
    t0 = time.perf_counter()
    p.read_static()
    bar = BagProgress(progress, (bag.end_ns - bag.start_ns) / 1e9, ctx.bag_id, position)
    try:
        p.run(bar)
    finally:
        bar.close()
    p.check()
    timing["bag_pass"] = time.perf_counter() - t0
    log.debug("%s: the pass over the bag took %.2f s", ctx.bag_id, timing["bag_pass"])
    return dataclasses.replace(ctx, bag_pass=p, mapper=mapper)


def _mapper(view: GridmapsView, torch_threads: int | None) -> GridMapper:
    features = None
    if view.visual is not None:
        from ctl_data.visual import FeatureExtractor

        vis = view.visual
        if torch_threads is not None:  # a resource setting: not part of the config
            vis = vis.model_copy(update={"num_threads": torch_threads})
        if vis.device == "cuda" and not _has_cuda():
            log.info("visual.device=cuda but this process has no GPU: the backbone runs on the "
                     "CPU")
            vis = vis.model_copy(update={"device": "cpu"})
        features = FeatureExtractor.from_config(vis)
    from ctl_data.maps import mapper  # looked up at run time: benchmarks put a probe there
    from ctl_data.maps.snapshots import SPILL_ROWS

    # a long bag's snapshots go to disk a row group at a time (issue 30: memory flat in length)
    return mapper.GridMapper(view, features, spill_rows=SPILL_ROWS)


def _has_cuda() -> bool:
    import torch

    return bool(torch.cuda.is_available())


def _debug(out: Path, cfg: PipelineConfig) -> None:
    from ctl_data.extract.debug_mcap import write_debug_mcap

    path = write_debug_mcap(out, cfg.frames.odom)
    log.info("%s: maps for Foxglove: %s (open it together with the bag)", out.name, path)


def bag_id(path: str | Path) -> str:
    """A bag's id: its file (or folder) name without the extension."""
    p = Path(path)
    return p.stem if p.is_file() or p.suffix in {".mcap", ".bag", ".db3"} else p.name


def check_bag_id(path: str | Path) -> str:
    """The bag's id when it can name a folder of its own (not empty, ``.`` or ``..``, no path
    separator or control character: ``...mcap`` would write into the parent of --out)."""
    bid = bag_id(path)
    bad = (bid.strip(".") == "" or "/" in bid or "\\" in bid
           or any(ord(ch) < 32 or ord(ch) == 127 for ch in bid))
    if bad:
        raise ConfigError(f"{path}: the bag's name gives the id {bid!r}, which cannot name its "
                          "output folder (empty, dots only, a path separator or a control "
                          "character); rename the bag")
    return bid


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder; choose a folder")


@dataclass(frozen=True)
class ExtractJob:
    """One bag for a worker (picklable: paths and the config as its dict, never arrays)."""

    bag: str
    pipeline: dict[str, Any] | None
    out_dir: str
    stages: list[str] | None
    progress: bool
    position: int
    debug_mcap: bool
    torch_threads: int | None
    overwrite: bool = False
    pipeline_for: PipelineFor | None = None  # pipeline None: the bag's own, from this
    overrides: tuple[str, ...] = ()  # --set, for pipeline_for


def _extract_worker(job: ExtractJob) -> ExtractResult:
    from ctl_data.pipeline_file import pipeline_from_dict

    text = line = None
    if job.pipeline is None:
        assert job.pipeline_for is not None
        cfg, text, line = job.pipeline_for(job.bag, job.overrides)
    else:
        cfg = pipeline_from_dict(job.pipeline)
    res = extract_bag(job.bag, cfg, job.out_dir, job.stages, progress=job.progress,
                      position=job.position, debug_mcap=job.debug_mcap,
                      torch_threads=job.torch_threads, overwrite=job.overwrite)
    release_free_memory()  # the next bag of this process starts from a trimmed heap (issue 30)
    res.pipeline_line = line
    if text is not None:  # beside the outputs, as init-pipeline would have written it
        extra = "".join(f"# with --set {o}\n" for o in job.overrides)
        res.pipeline_file = Path(job.out_dir) / "pipeline.yaml"
        atomic_write_text(res.pipeline_file, text + extra)
    return res


def result_line(r: ExtractResult) -> str:
    """What one extraction did, in a line: what ran and what was up to date."""
    line = f"ran {', '.join(r.ran) or 'nothing'}"
    if r.cached:
        line += f"; up to date: {', '.join(r.cached)}"
    if not r.ran:
        line += " (same inputs and config: nothing to do)"
    return line


def extract_many(
    bags: Sequence[str | Path],
    cfg: PipelineConfig,
    out_dir: str | Path,
    stages: list[str] | None = None,
    workers: int = 1,
    progress: bool = False,
    debug_mcap: bool = False,
    overwrite: bool = False,
    executor: ExecutorSpec | None = None,
    pipeline_for: PipelineFor | None = None,
    overrides: Sequence[str] = (),
) -> list[ExtractResult]:
    """Extract several bags: into ``out_dir`` for one bag, ``out_dir/<bag id>/`` for several
    (``overwrite``: replace another bag's extraction there, see :func:`extract_bag`).

    One job per bag on ``executor`` (default: the local pool of ``workers`` processes).
    ``pipeline_for``: each bag's own pipeline instead of ``cfg`` (``extract`` with no
    ``--pipeline``), chosen in its job with ``overrides`` and saved as ``pipeline.yaml`` beside
    its outputs where it is not a shipped one; ``cfg`` still sizes the jobs. The other
    arguments are :func:`extract_bag`'s.

    Raises:
        ConfigError: no bag is given, or several bags share an id (their outputs would collide).
        OutputError: a file stands where an output folder goes.
        JobsFailed: some bags failed: the others finished, and it carries the per-bag table (a
            lone bag's error is raised as it is, one of :func:`extract_bag`'s).
    """
    out = Path(out_dir)
    if not bags:
        raise ConfigError("extract: no bag given")
    ids = [check_bag_id(b) for b in bags]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise ConfigError(f"extract: several bags share the id {dupes[0]!r}; their outputs "
                          "would collide (rename one)")
    spec = executor or ExecutorSpec("local", workers)
    dests = [out] if len(bags) == 1 else [out / i for i in ids]
    for d in {out, *dests}:  # before any work: a file in the way fails at the end otherwise
        _check_out(d)
    visual = _uses_visual(cfg, stages)
    # a GPU is asked for when the cluster has one (executor); the task runs on CPU otherwise
    res = Resources(cpus=float(cfg.visual.num_threads) if visual else 1.0,
                    gpus=1.0 if visual and cfg.visual.device == "cuda" else 0.0)
    if spec.kind == "ray":
        # a task's torch threads are the CPUs it declared; bars of remote tasks would interleave
        threads: int | None = min(cfg.visual.num_threads, res.threads)
        progress = False
    elif spec.parallel > 1 and len(bags) > 1:
        # Processes, not threads, share the cores: more torch threads than cores per process
        # make every worker spin (several times slower than one thread each).
        threads = min(cfg.visual.num_threads, max(1, (os.cpu_count() or 1) // spec.parallel))
    else:
        threads = None  # this process: the config's own
    pipeline = None if pipeline_for is not None else cfg.to_dict()
    # a Ray worker's folder is not this one: it is sent absolute paths
    place = (lambda p: str(Path(p).resolve())) if spec.kind == "ray" else str
    jobs = [ExtractJob(place(b), pipeline, place(d), stages, progress, i, debug_mcap, threads,
                       overwrite, pipeline_for, tuple(overrides))
            for i, (b, d) in enumerate(zip(bags, dests, strict=True))]
    outcomes = run_jobs(_extract_worker, jobs, [str(b) for b in bags], spec, res)
    for o, d in zip(outcomes, dests, strict=True):
        if o.result is not None:
            o.result.out_dir = d  # as the caller named it
    raise_failures(outcomes, spec, "bags", lambda r: f"{result_line(r)} -> {r.out_dir}",
                   "the others are kept, a rerun redoes only what is missing")
    return [o.result for o in outcomes if o.result is not None]


def _uses_visual(cfg: PipelineConfig, stages: list[str] | None) -> bool:
    """Whether the visual stage may run (it is the one that uses several torch threads)."""
    return (stages is None or "visual" in stages) and cfg.topics.image is not None
