"""The continual loop (paper Algorithm 1) over stages, seeds and methods, with resume and --from.

A run is ``runs/ID/``: ``config.json`` (written before any training), one lineage of stage
checkpoints per (method, seed), then ``metrics.json`` and ``report.md``. Every (method, seed) is
an independent job; ``workers > 1`` runs jobs in spawned processes (one torch thread each), and
``executor`` Ray (one task per job, :mod:`ctl_data.executor`).
A stage is finished when its ``meta.json`` exists (written last, atomically), so ``resume`` skips
finished stages and redoes only the interrupted one.

Here: the request (:class:`RunRequest`) and its checks, all made before anything is written;
the plan (``config.json``), resume and ``--from``; the jobs, which chain the stages of
:mod:`ctl_data.train.stage`. ``metrics.json`` is written by :mod:`ctl_data.train.metrics`.
"""

from __future__ import annotations

import dataclasses
import logging
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypedDict

import torch

from ctl_data import __version__
from ctl_data.datasets import Dataset, open_dataset
from ctl_data.errors import CheckpointError, ConfigError
from ctl_data.executor import ExecutorSpec, Resources, raise_failures, run_jobs
from ctl_data.locks import output_lock
from ctl_data.train import progress
from ctl_data.train.checkpoints import (
    StageCheckpoint,
    lineage,
    load_stage,
    parent_folder,
    read_run_json,
    stage_dir,
    write_run_json,
)
from ctl_data.train.config import TrainConfig, architecture_of, train_config_from_dict
from ctl_data.train.data import Split, train_columns
from ctl_data.train.footprint import check_fits
from ctl_data.train.metrics import write_metrics
from ctl_data.train.moved import same_data_moved
from ctl_data.train.registry import Method, method_named
from ctl_data.train.report import write_report
from ctl_data.train.stage import StageInputs, train_stage

log = logging.getLogger(__name__)


def parse_seq(text: str) -> list[str]:
    """``d1..d5`` -> d1, d2, ..., d5; ``d1,d3,d5`` -> a list; both may be mixed with commas.

    Raises:
        ConfigError: a range with two prefixes, running backwards or malformed, or no
            environment at all.
    """
    out: list[str] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        m = re.fullmatch(r"([A-Za-z_\-]*)(\d+)\.\.([A-Za-z_\-]*)(\d+)", part)
        if m:
            if m.group(3) and m.group(3) != m.group(1):
                raise ConfigError(f"--seq {part!r}: a range needs one prefix (e.g. d1..d5)")
            a, b = int(m.group(2)), int(m.group(4))
            if b < a:
                raise ConfigError(f"--seq {part!r}: range runs backwards")
            out.extend(f"{m.group(1)}{i}" for i in range(a, b + 1))
        elif ".." in part:
            raise ConfigError(f"--seq {part!r}: expected a range like d1..d5")
        else:
            out.append(part)
    if not out:
        raise ConfigError("--seq: no environments given")
    return out


#: How the seeds of a method run: together in one vectorised model, or one job each.
SEED_MODES = ("vectorised", "per-seed")


@dataclass
class RunRequest:
    """What ``ctl-train continual`` asks for: the dataset and its environments in order, the
    methods (None: the one of ``from_ckpt``) and seeds, the train config, where the run goes
    (``out / run_id``, a new id from the time when None) and how its jobs run."""

    data_dir: Path
    seq: list[str]
    methods: list[str] | None
    seeds: list[int]
    cfg: TrainConfig
    out: Path = Path("runs")
    run_id: str | None = None
    resume: bool = False
    from_ckpt: Path | None = None
    workers: int = 1
    #: ``vectorised``: one job per method trains all its seeds together (seeds as a batch
    #: dimension); ``per-seed``: one job per (method, seed). Same numbers either way.
    seed_mode: str = "vectorised"
    #: with ``vectorised``: at most this many seeds per job (None: all of a method's seeds in
    #: one job), so a cluster can spread one method's seeds over several tasks; same numbers
    seed_block: int | None = None
    #: where the jobs run; None: the local pool of ``workers`` processes
    executor: ExecutorSpec | None = None
    #: progress bars on stderr: True / False as asked, None: where stderr is a terminal and
    #: not -q (:func:`ctl_data.train.progress.wanted`)
    progress: bool | None = None


#: A key one side of a comparison does not have.
_MISSING = object()


def _differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    """``key: old -> new`` for every leaf that differs (a key one side lacks is ``(absent)``
    there)."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new)):
            out += _differences(old.get(k, _MISSING), new.get(k, _MISSING), f"{prefix}{k}.")
        return out
    if old == new:
        return []
    shown = ["(absent)" if v is _MISSING else repr(v) for v in (old, new)]
    return [f"{prefix.rstrip('.')}: {shown[0]} -> {shown[1]}"]


def _check_from(parent: StageCheckpoint, card: Dataset, methods: list[str] | None,
                cfg: TrainConfig) -> list[str]:
    problems = []
    pm = parent.meta["method"]
    if methods is not None and methods != [pm]:
        problems.append(f"method: checkpoint is {pm!r}, asked for {', '.join(methods)}")
    for key, vals in card.columns.items():
        old = parent.columns.get(key)
        if key == "v_columns":
            lacking = [c for c in old or [] if c not in vals]
            if lacking:
                problems.append(f"{key}: checkpoint trained on {old}, data lacks "
                                f"{', '.join(lacking)}")
        elif old != vals:
            problems.append(f"{key}: checkpoint has {len(old or [])} {old}, data has "
                            f"{len(vals)} {vals}")
    problems += [f"architecture {d}" for d in _differences(architecture_of(parent.config),
                                                           architecture_of(cfg))]
    return problems


def _inputs_of(parent: StageCheckpoint, cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with the velocity inputs and label timing a continued checkpoint trained on."""
    v = list(parent.columns["v_columns"])
    timing = parent.config.label_timing
    if v != cfg.v_columns or timing != cfg.label_timing:
        log.info(f"--from: the checkpoint's inputs {v} and label timing {timing!r} are used")
    return train_config_from_dict({**cfg.to_dict(), "v_columns": v, "label_timing": timing},
                                  source=f"{parent.folder / 'meta.json'}")


# the key order is config.json's; "from" is a keyword, hence the functional form
RunPlan = TypedDict("RunPlan", {
    "software_version": str, "data": str, "seq": list[str], "methods": list[str],
    "seeds": list[int], "train": dict[str, Any], "columns": dict[str, list[str]],
    "from": str | None, "start_index": int, "prior_envs": list[str],
})


@dataclass(frozen=True)
class Job:
    """The (method, seed) lineages of one method that train together (all the run's seeds, or
    one with ``--seed-mode per-seed``): what a worker process is sent."""

    run_dir: Path
    method: Method
    seeds: tuple[int, ...]
    plan: RunPlan
    #: show a bar of this job's epochs (where no bar of the run is open in its process), at
    #: row ``position``
    progress: bool = False
    position: int = 0


def _run_plan(req: RunRequest, card: Dataset) -> RunPlan:
    """The run's full config (config.json)."""
    assert req.methods is not None or req.from_ckpt is not None
    cfg, parent = req.cfg, None
    if req.from_ckpt is not None:
        parent = load_stage(req.from_ckpt)
        problems = _check_from(parent, card, req.methods, req.cfg)
        if problems:
            raise CheckpointError(f"--from {req.from_ckpt}: incompatible with this run: "
                                  + "; ".join(problems))
        cfg = _inputs_of(parent, cfg)
    plan: RunPlan = {
        "software_version": __version__, "data": str(req.data_dir.resolve()), "seq": req.seq,
        "methods": req.methods or [], "seeds": req.seeds, "train": cfg.to_dict(),
        "columns": train_columns(card, cfg.v_columns), "from": None, "start_index": 1,
        "prior_envs": [],
    }
    if parent is not None:
        plan.update({"from": str(parent.folder.resolve()), "methods": [parent.meta["method"]],
                     "seeds": [int(parent.meta["seed"])],
                     "start_index": int(parent.meta["stage"]) + 1,
                     "prior_envs": _envs_before(parent, req.from_ckpt)})
    return plan


def _envs_before(parent: StageCheckpoint, asked: Path | None) -> list[str]:
    """The environments of stages 1..I of the continued stage I: its ``envs_seen``, or (a stage
    written before it recorded them) its lineage's, which must then reach stage 1."""
    stage, seen = int(parent.meta["stage"]), parent.meta.get("envs_seen")
    chain = lineage(parent.folder)  # refuses a chain that loops, which metrics would follow
    if isinstance(seen, list) and len(seen) == stage and all(isinstance(e, str) for e in seen):
        return list(seen)
    if int(chain[0]["stage"]) != 1:
        missing = parent_folder(parent.folder, chain[0].get("parent"))
        raise CheckpointError(f"--from {asked}: stage {chain[0]['stage']}'s parent {missing} "
                              "is not there, so the environments of the stages before are "
                              "unknown: copy the runs it continues beside it (the same runs "
                              "folder), or continue from a stage written by this ctl")
    return [m["env"] for m in chain]


def run_continual(req: RunRequest) -> Path:
    """Run (or resume) the continual sequence for every method and seed; return the run dir.

    Every option of ``req`` is checked before anything is written; then ``config.json``, the
    stage checkpoints of every (method, seed), ``metrics.json`` and ``report.md``.

    Args:
        req: the run asked for.

    Returns:
        The run folder, ``req.out / run id``.

    Raises:
        ConfigError: an option is invalid (no method and no ``from_ckpt``, an unknown method
            or seed mode, workers < 1, seeds that are empty, repeated or negative), the run
            exists and ``resume`` is not set, there is nothing to resume, or resuming would
            change the run's config.
        DatasetError: the dataset cannot be read or lacks an environment of ``seq``.
        CheckpointError: ``from_ckpt`` cannot be read or does not fit this run.
        OutputError: another run holds the run folder.
        JobsFailed: a job failed (:func:`ctl_data.executor.raise_failures`; finished stages
            are kept).
    """
    card = open_dataset(req.data_dir)
    card.check_envs(req.seq)
    _check_request(req)
    plan = _run_plan(req, card)
    check_fits(card, [*plan["prior_envs"], *req.seq], req.workers)  # before anything is written
    run_id = req.run_id or _latest_or_new(req.out, req.resume)
    run_dir = req.out / run_id
    with output_lock(run_dir, "continual"):  # one run at a time in a run folder
        return _run_locked(req, plan, run_id, run_dir)


def _check_request(req: RunRequest) -> None:
    """Refuse the options of ``req`` that no run can have (a ConfigError naming the option)."""
    if req.methods is None and req.from_ckpt is None:
        raise ConfigError("--method is required (unless continuing with --from)")
    if req.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {req.workers}")
    if req.seed_block is not None and req.seed_block < 1:
        raise ConfigError(f"--seed-block must be >= 1, got {req.seed_block}")
    if req.seed_mode not in SEED_MODES:
        raise ConfigError(f"--seed-mode {req.seed_mode!r}: expected one of "
                          f"{', '.join(SEED_MODES)}")
    for name in req.methods or []:
        method_named(name)
    if not req.seeds or len(set(req.seeds)) != len(req.seeds) or min(req.seeds) < 0:
        raise ConfigError(f"seeds {req.seeds}: expected distinct integers >= 0 (at least one)")


def _check_resume(req: RunRequest, run_dir: Path, plan: RunPlan) -> None:
    """Refuse to start over an existing run without ``resume``, to resume none, or to resume
    one whose stored config differs from ``plan`` (other than the software version)."""
    cfg_path = run_dir / "config.json"
    if cfg_path.exists():
        if not req.resume:
            raise ConfigError(f"{run_dir}: run exists; pass --resume to continue it or choose "
                              "another --run-id")
        old = read_run_json(cfg_path, "the run's config")
        diffs = [d for d in _differences({k: v for k, v in old.items() if k != "run_id"},
                                         dict(plan))
                 if not d.startswith("software_version")]
        moved = same_data_moved(str(old.get("data")), plan["data"], run_dir) \
            if any(d.startswith("data:") for d in diffs) else None
        if moved:
            log.warning(moved)
            diffs = [d for d in diffs if not d.startswith("data:")]
        if diffs:
            raise ConfigError(f"{cfg_path}: cannot resume, incompatible changes: "
                              + "; ".join(diffs))
    elif req.resume:
        raise ConfigError(f"{run_dir}: nothing to resume (no config.json)")


def _run_locked(req: RunRequest, plan: RunPlan, run_id: str, run_dir: Path) -> Path:
    cfg_path = run_dir / "config.json"
    _check_resume(req, run_dir, plan)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_run_json(cfg_path, {"run_id": run_id, **plan})
    block = 1 if req.seed_mode == "per-seed" else req.seed_block or len(plan["seeds"])
    groups = [tuple(plan["seeds"][i:i + block]) for i in range(0, len(plan["seeds"]), block)]
    spec = req.executor or ExecutorSpec("local", req.workers)
    bars = progress.wanted(req.progress) and spec.kind != "ray"  # Ray: no terminal there
    jobs = [Job(run_dir, method_named(m), g, plan, bars, i % max(1, spec.workers or 1))
            for i, (m, g) in enumerate((m, g) for m in plan["methods"] for g in groups)]
    log.info(f"run {run_dir}: {len(jobs)} job(s) ({', '.join(plan['methods'])} x seeds "
             f"{plan['seeds']}, {req.seed_mode}) over {', '.join(req.seq)}, budget "
             f"{req.cfg.budget}")
    log.debug("config: %s", cfg_path)
    t0 = time.perf_counter()
    if spec.kind == "ray":  # a worker's folder is not this one
        jobs = [dataclasses.replace(j, run_dir=run_dir.resolve()) for j in jobs]
    # one job per method (its seeds together) or per (method, seed), its torch threads the
    # CPUs it declares
    names = [f"{j.method.name} seed{'s' if len(j.seeds) > 1 else ''} "
             f"{','.join(map(str, j.seeds))}" for j in jobs]
    # jobs run in this process (one worker, or one job): one bar over all of them
    inline = spec.kind != "ray" and ((spec.workers or 1) <= 1 or len(jobs) <= 1)
    with progress.run_bar(bars and inline, sum(job_epochs(j) for j in jobs) if inline else 0,
                          f"{run_id}: {len(jobs)} job(s)"):
        outcomes = run_jobs(run_job, jobs, names, spec, Resources(cpus=float(req.cfg.threads)))
    raise_failures(outcomes, spec, "jobs", lambda _: "done",
                   "finished stages are kept, --resume reruns the others")
    write_metrics(run_dir)
    write_report(run_dir)
    log.info(f"done in {time.perf_counter() - t0:.1f} s: {run_dir / 'metrics.json'}, "
             f"{run_dir / 'report.md'}")
    return run_dir


def _latest_or_new(out: Path, resume: bool) -> str:
    if resume:
        runs = sorted((p for p in out.glob("*/config.json")), key=lambda p: p.stat().st_mtime)
        if not runs:
            raise ConfigError(f"{out}: no run to resume (give --run-id)")
        return runs[-1].parent.name
    return time.strftime("%Y%m%d-%H%M%S")


# ---------------------------------------------------------------- the lineages of one job

def _stage_folders(job: Job) -> list[tuple[int, str, dict[int, Path]]]:
    """(stage index, environment, each seed's folder) of every stage of the job."""
    plan = job.plan
    return [(plan["start_index"] + off, env,
             {s: stage_dir(job.run_dir, job.method.name, s, plan["start_index"] + off, env)
              for s in job.seeds}) for off, env in enumerate(plan["seq"])]


def _phases(job: Job, cfg: TrainConfig) -> list[tuple[str, int]]:
    """The fit loops of one of the job's stages, in order, and their most epochs."""
    return [("T", cfg.t_budget.max_epochs),
            *([("R", cfg.r_budget.max_epochs)] if job.method.uses_recall else [])]


def job_epochs(job: Job) -> int:
    """The most epochs the job's unfinished stages train (the progress bar's total)."""
    cfg = train_config_from_dict(job.plan["train"])
    todo = [i for i, _, folders in _stage_folders(job)
            if any(not (f / "meta.json").exists() for f in folders.values())]
    return len(todo) * sum(n for _, n in _phases(job, cfg))


def run_job(job: Job) -> None:
    """Train the job's (method, seed) lineages stage by stage, all its seeds together (seeds as
    a batch dimension); a stage finished earlier for a seed is kept and only the others train."""
    cfg = train_config_from_dict(job.plan["train"])
    with progress.job_bar(job.progress, job_epochs(job), _job_name(job), job.position) as bar:
        _run_stages(job, cfg, bar)


def _job_name(job: Job) -> str:
    return f"{job.method.name} seed{'s' if len(job.seeds) > 1 else ''} " \
           f"{_seed_list(list(job.seeds))}"


def _run_stages(job: Job, cfg: TrainConfig, bar: progress.EpochBar) -> None:
    plan = job.plan
    torch.set_num_threads(cfg.threads)
    data_dir = Path(plan["data"])
    card = open_dataset(data_dir)
    method = job.method
    start = load_stage(plan["from"]) if plan["from"] else None
    prevs: dict[int, StageCheckpoint | None] = {s: start for s in job.seeds}
    envs = list(plan["prior_envs"])
    cache: dict[str, Split] = {}
    for index, env, folders in _stage_folders(job):
        envs.append(env)
        where = f"{_job_name(job)} stage {index} {env}"
        tag = f"[{_job_name(job)}] stage {index} {env}"
        todo = [s for s in job.seeds if not (folders[s] / "meta.json").exists()]
        if len(todo) < len(job.seeds):
            done = [s for s in job.seeds if s not in todo]
            log.info(f"{tag}: seed(s) {_seed_list(done)} finished earlier, kept")
        if todo:
            stage = StageInputs(index, env, list(envs), data_dir, card, cfg, method)
            with progress.stage(where, _phases(job, cfg), bar):
                train_stage(stage, {s: folders[s] for s in todo}, {s: prevs[s] for s in todo},
                            cache, tag)
        prevs = {s: load_stage(folders[s]) for s in job.seeds}


def _seed_list(seeds: list[int]) -> str:
    return ",".join(str(s) for s in seeds)
