"""The continual loop (paper Algorithm 1) over stages, seeds and methods, with resume and --from.

A run is ``runs/ID/``: ``config.json`` (written before any training), one lineage of stage
checkpoints per (method, seed), then ``metrics.json`` and ``report.md``. Every (method, seed) is
an independent job; ``workers > 1`` runs jobs in spawned processes (one torch thread each), and
``executor`` Ray (one task per job, :mod:`ctl_data.executor`).
A stage is finished when its ``meta.json`` exists (written last, atomically), so ``resume`` skips
finished stages and redoes only the interrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypedDict

import torch

from ctl_data import __version__
from ctl_data.datasets import Dataset, open_dataset
from ctl_data.errors import CheckpointError, ConfigError
from ctl_data.executor import ExecutorSpec, Resources, raise_failures, run_jobs
from ctl_data.locks import output_lock
from ctl_data.train.checkpoints import (
    StageCheckpoint,
    lineage,
    load_stage,
    read_run_json,
    save_stage,
    stage_dir,
    write_run_json,
)
from ctl_data.train.config import TrainConfig, architecture_of, train_config_from_dict
from ctl_data.train.data import (
    Split,
    env_fingerprint,
    load_split,
    seen_velocities,
    train_columns,
    velocity_limits,
)
from ctl_data.train.ensemble import Normaliser, VectorEnsemble, stack_ensembles
from ctl_data.train.methods import (
    FitResult,
    Previous,
    SeedStreams,
    StageTensors,
    memory_bytes,
    sampler_for,
    train_recall,
    train_traversability,
    update_memory,
)
from ctl_data.train.metrics import (
    PAIRED_REFERENCE,
    diagnose_lineage,
    lineage_folders,
    paired_comparisons,
    summarise_method,
    test_nll,
)
from ctl_data.train.recall import RecallCVAE, RecallStack, VelocitySampler, recall_quality
from ctl_data.train.registry import Method, method_named
from ctl_data.train.stats import BOOTSTRAP
from ctl_data.versions import current_version

log = logging.getLogger(__name__)


def parse_seq(text: str) -> list[str]:
    """``d1..d5`` -> d1, d2, ..., d5; ``d1,d3,d5`` -> a list; both may be mixed with commas."""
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
    extra: dict[str, Any] = field(default_factory=dict)
    #: where the jobs run; None: the local pool of ``workers`` processes
    executor: ExecutorSpec | None = None


#: A key one side of a comparison does not have.
_MISSING = object()


def _differences(old: Any, new: Any, prefix: str = "",
                 added_default: dict[str, Any] | None = None) -> list[str]:
    """``key: old -> new`` for every leaf that differs. A key the old config lacks is no
    difference when its new value is the default ``added_default`` gives for it: a key a later
    version added, with the behaviour the run had before it existed (the convention for a new
    config key), e.g. ``train.method.epi_ratio`` of the proposed-epi variant."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new)):
            out += _differences(old.get(k, _MISSING), new.get(k, _MISSING), f"{prefix}{k}.",
                                added_default)
        return out
    key = prefix.rstrip(".")
    if old is _MISSING and added_default is not None and key in added_default \
            and added_default[key] == new:
        return []
    if old == new:
        return []
    shown = ["(absent)" if v is _MISSING else repr(v) for v in (old, new)]
    return [f"{key}: {shown[0]} -> {shown[1]}"]


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}."))
    return {k.rstrip("."): v for k, v in out.items()}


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
        chain = lineage(parent.folder)
        plan.update({"from": str(parent.folder.resolve()), "methods": [parent.meta["method"]],
                     "seeds": [int(parent.meta["seed"])],
                     "start_index": int(parent.meta["stage"]) + 1,
                     "prior_envs": [m["env"] for m in chain]})
    return plan


def run_continual(req: RunRequest) -> Path:
    """Run (or resume) the continual sequence for every method and seed; return the run dir."""
    card = open_dataset(req.data_dir)
    card.check_envs(req.seq)
    if req.methods is None and req.from_ckpt is None:
        raise ConfigError("--method is required (unless continuing with --from)")
    if req.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {req.workers}")
    plan = _run_plan(req, card)
    run_id = req.run_id or _latest_or_new(req.out, req.resume)
    run_dir = req.out / run_id
    with output_lock(run_dir, "continual"):  # one run at a time in a run folder
        return _run_locked(req, plan, run_id, run_dir)


def _run_locked(req: RunRequest, plan: RunPlan, run_id: str, run_dir: Path) -> Path:
    cfg_path = run_dir / "config.json"
    if cfg_path.exists():
        if not req.resume:
            raise ConfigError(f"{run_dir}: run exists; pass --resume to continue it or choose "
                              "another --run-id")
        old = read_run_json(cfg_path, "the run's config")
        defaults = _flat(TrainConfig().to_dict(), "train.")
        diffs = [d for d in _differences({k: v for k, v in old.items() if k != "run_id"},
                                         dict(plan), added_default=defaults)
                 if not d.startswith("software_version")]
        if diffs:
            raise ConfigError(f"{cfg_path}: cannot resume, incompatible changes: "
                              + "; ".join(diffs))
    elif req.resume:
        raise ConfigError(f"{run_dir}: nothing to resume (no config.json)")
    run_dir.mkdir(parents=True, exist_ok=True)
    write_run_json(cfg_path, {"run_id": run_id, **plan})
    if req.seed_mode not in SEED_MODES:
        raise ConfigError(f"--seed-mode {req.seed_mode!r}: expected one of "
                          f"{', '.join(SEED_MODES)}")
    groups = [tuple(plan["seeds"])] if req.seed_mode == "vectorised" else \
        [(s,) for s in plan["seeds"]]
    jobs = [Job(run_dir, method_named(m), g, plan) for m in plan["methods"] for g in groups]
    log.info(f"run {run_dir}: {len(jobs)} job(s) ({', '.join(plan['methods'])} x seeds "
             f"{plan['seeds']}, {req.seed_mode}) over {', '.join(req.seq)}, budget "
             f"{req.cfg.budget}")
    log.debug("config: %s", cfg_path)
    t0 = time.perf_counter()
    spec = req.executor or ExecutorSpec("local", req.workers)
    if spec.kind == "ray":  # a worker's folder is not this one
        jobs = [dataclasses.replace(j, run_dir=run_dir.resolve()) for j in jobs]
    # one job per method (its seeds together) or per (method, seed), its torch threads the
    # CPUs it declares
    names = [f"{j.method.name} seed{'s' if len(j.seeds) > 1 else ''} "
             f"{','.join(map(str, j.seeds))}" for j in jobs]
    outcomes = run_jobs(run_job, jobs, names, spec, Resources(cpus=float(req.cfg.threads)))
    raise_failures(outcomes, spec, "jobs", lambda _: "done",
                   "finished stages are kept, --resume reruns the others")
    write_metrics(run_dir)
    from ctl_data.train.report import write_report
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

def run_job(job: Job) -> None:
    """Train the job's (method, seed) lineages stage by stage, all its seeds together (seeds as
    a batch dimension); a stage finished earlier for a seed is kept and only the others train."""
    plan = job.plan
    cfg = train_config_from_dict(plan["train"])
    torch.set_num_threads(cfg.threads)
    data_dir, run_dir = Path(plan["data"]), job.run_dir
    card = open_dataset(data_dir)
    method = job.method
    start = load_stage(plan["from"]) if plan["from"] else None
    prevs: dict[int, StageCheckpoint | None] = {s: start for s in job.seeds}
    envs = list(plan["prior_envs"])
    cache: dict[str, Split] = {}
    for offset, env in enumerate(plan["seq"]):
        index = plan["start_index"] + offset
        envs.append(env)
        folders = {s: stage_dir(run_dir, method.name, s, index, env) for s in job.seeds}
        tag = f"[{method.name} seed{'s' if len(job.seeds) > 1 else ''} " \
              f"{_seed_list(list(job.seeds))}] stage {index} {env}"
        todo = [s for s in job.seeds if not (folders[s] / "meta.json").exists()]
        if len(todo) < len(job.seeds):
            done = [s for s in job.seeds if s not in todo]
            log.info(f"{tag}: seed(s) {_seed_list(done)} finished earlier, kept")
        if todo:
            train_stage({s: folders[s] for s in todo}, index, env, envs, data_dir, card, cfg,
                        method, {s: prevs[s] for s in todo}, cache, tag)
        prevs = {s: load_stage(folders[s]) for s in job.seeds}


def _seed_list(seeds: list[int]) -> str:
    return ",".join(str(s) for s in seeds)


def train_stage(folders: dict[int, Path], index: int, env: str, envs: list[str], data_dir: Path,
                card: Dataset, cfg: TrainConfig, method: str | Method,
                prevs: dict[int, StageCheckpoint | None], cache: dict[str, Split], tag: str
                ) -> dict[int, dict[str, Any]]:
    """Train T^i (and R^i) of one stage for every seed of ``folders`` together, evaluate each on
    every test split seen, and write one checkpoint per seed; the metas by seed.

    ``prevs`` holds each seed's stage i-1 (None at stage 1). ``tag`` starts the stage's log
    lines, e.g. ``[proposed seeds 0,1] stage 1 d2``."""
    spec = method_named(method)
    t0 = time.perf_counter()
    seeds = list(folders)
    if list(prevs) != seeds:
        raise ConfigError(f"{tag}: previous stages given for seeds {list(prevs)}, "
                          f"training seeds {seeds}")
    streams = SeedStreams(tuple(seeds), index)
    cols = train_columns(card, cfg.v_columns)

    def split_of(e: str, name: str) -> Split:
        return load_split(data_dir, e, name, card, cfg.v_columns, cfg.label_timing)

    train, val = split_of(env, "train"), split_of(env, "val")
    p = train.phi.shape[1]
    first = prevs[seeds[0]]
    if first is None:
        if any(v is not None for v in prevs.values()):
            raise ConfigError(f"{tag}: seeds mix a first stage with continued ones")
        norm = Normaliser.fit(train.x, train.y)
        limits = velocity_limits(card, train.v, cfg.v_columns)
    else:
        # the same data for every seed: the stage-1 constants and limits are the same for all
        norm, limits = first.norm, first.meta["velocity_limits"]
    data = StageTensors(norm.x(train.x), norm.y(train.y), norm.x(val.x), norm.y(val.y), p)
    old = [prevs[s] for s in seeds]
    previous = Previous()
    if first is None:
        ens = stack_ensembles([_new_ensemble(cfg, train.x.shape[1], train.y.shape[1],
                                             streams.generator(s, "init_t")) for s in seeds])
    else:
        ens = stack_ensembles([o.ensemble for o in old if o is not None])
        teacher = stack_ensembles([o.ensemble for o in old if o is not None]).eval()
        rec_models = [o.recall for o in old if o is not None and o.recall is not None]
        rec_prev = RecallStack.from_models(rec_models).eval().requires_grad_(False) \
            if len(rec_models) == len(seeds) else None
        previous = Previous(teacher.requires_grad_(False), rec_prev,
                            [o.memory for o in old if o is not None])
    v_mean, v_std = torch.from_numpy(norm.x_mean[p:]), torch.from_numpy(norm.x_std[p:])
    # the sampler recalls the past (the velocities seen before d^i); what this stage's R and
    # checkpoint hand on (its diagnostics, meta) includes d^i
    sampler = sampler_for(cfg, limits, cols["v_columns"], v_mean, v_std, spec.velocity_sampling)
    limits = {**limits, "seen": seen_velocities(train.v, limits)}
    sampler_next = sampler_for(cfg, limits, cols["v_columns"], v_mean, v_std,
                               spec.velocity_sampling)
    t_res = train_traversability(ens, data, cfg, spec, previous, sampler,
                                 streams.generators("train_t"))
    rec: RecallStack | None = None
    r_res: list[FitResult | None] = [None] * len(seeds)
    if spec.uses_recall:
        if previous.recall is not None:
            rec = RecallStack.from_models([previous.recall.model(k) for k in range(len(seeds))])
        else:
            r = cfg.recall
            rec = RecallStack(len(seeds), p, train.v.shape[1], r.hidden, r.latent,
                              r.negative_slope, streams.generators("init_r"))
        r_res = list(train_recall(rec, data, cfg, spec, previous, sampler,
                                  streams.generators("train_r")))
    seconds = (time.perf_counter() - t0) / len(seeds)
    metas = {}
    for k, seed in enumerate(seeds):
        t1 = time.perf_counter()
        ens_k = ens.slice(k * cfg.ensemble.members, cfg.ensemble.members)
        rec_k = rec.model(k) if rec is not None else None
        samples = None
        if rec_k is not None:
            samples = _recall_samples(rec_k, sampler_next, data, norm, cfg,
                                      streams.generator(seed, "samples"))
            quality = _recall_quality(rec_k, sampler_next, norm, p,
                                      streams.generator(seed, "quality"),
                                      env, {e: val if e == env else split_of(e, "val")
                                            for e in dict.fromkeys(envs) if e in card.envs})
            res = r_res[k]
            assert res is not None
            res.extra.update(quality)
        memory = update_memory(spec, previous.memory[k] if previous.memory else {}, data, cfg,
                               streams.generator(seed, "memory"))
        prev = prevs[seed]
        metas[seed] = _finish_stage(folders[seed], index, env, envs, data_dir, card, cfg, spec,
                                    seed, prev, cache, split_of, cols, norm, limits, train, val,
                                    ens_k, rec_k, memory, samples, t_res[k], r_res[k],
                                    seconds + time.perf_counter() - t1,
                                    f"[{spec.name} seed {seed}] stage {index} {env}")
    return metas


def _new_ensemble(cfg: TrainConfig, in_dim: int, out_dim: int,
                  generator: torch.Generator) -> VectorEnsemble:
    e = cfg.ensemble
    return VectorEnsemble(in_dim, out_dim, e.hidden, e.members, e.negative_slope, e.min_variance,
                          generator)


def _finish_stage(folder: Path, index: int, env: str, envs: list[str], data_dir: Path,
                  card: Dataset, cfg: TrainConfig, spec: Method, seed: int,
                  prev: StageCheckpoint | None, cache: dict[str, Split],
                  split_of: Callable[[str, str], Split], cols: dict[str, list[str]],
                  norm: Normaliser, limits: dict[str, Any], train: Split, val: Split,
                  ens: VectorEnsemble, rec: RecallCVAE | None, memory: dict[str, torch.Tensor],
                  samples: torch.Tensor | None, t_res: FitResult, r_res: FitResult | None,
                  seconds: float, tag: str) -> dict[str, Any]:
    """One seed's evaluation on every test split seen, its meta and checkpoint."""
    nll: dict[str, float | None] = {}
    for k_env in dict.fromkeys(envs):
        if k_env not in card.envs:
            nll[k_env] = None
            continue
        if k_env not in cache:
            cache[k_env] = split_of(k_env, "test")
        s = cache[k_env]
        nll[k_env] = test_nll(ens, norm, s.x, s.y)
    meta = {
        "method": spec.name, "seed": seed, "stage": index, "env": env,
        "parent": str(prev.folder.resolve()) if prev is not None else None,
        "config": cfg.to_dict(), "columns": cols, "normalisation": norm.to_dict(),
        "normalised_at": prev.meta["normalised_at"] if prev is not None else env,
        "velocity_limits": limits,
        "dataset": {"path": str(data_dir.resolve()), "env": env,
                    "fingerprint": env_fingerprint(data_dir, env),
                    "samples": {"train": len(train), "val": len(val)}},
        "traversability": {"train_losses": t_res.train_losses, "val_losses": t_res.val_losses,
                           "epochs": t_res.epochs, "best_val_nll": t_res.best_val},
        "recall": None if r_res is None else {
            "train_losses": r_res.train_losses, "val_losses": r_res.val_losses,
            "epochs": r_res.epochs, "best_val_reconstruction": r_res.best_val, **r_res.extra},
        "memory_bytes": memory_bytes(ens, rec, memory),
        "test_nll": nll, "seconds": round(seconds, 3),
    }
    save_stage(folder, meta, ens, rec, memory, samples)
    r_txt = "" if r_res is None else (f" | R {r_res.epochs} ep val {r_res.best_val:.3f} "
                                      f"held-out {r_res.extra['heldout']['reconstruction']:.2f}"
                                      f"/{r_res.extra['heldout']['mean_reference']:.2f} spread "
                                      f"{r_res.extra['heldout']['spread']:.2f}"
                                      + (f" kept {r_res.extra['recall_kept_fraction']:.2f}"
                                         if "recall_kept_fraction" in r_res.extra else ""))
    nll_txt = " ".join(f"{k}={v:.3f}" for k, v in nll.items() if v is not None)
    log.info(f"{tag}: T {t_res.epochs} ep train {t_res.train_losses[-1]:.3f} val "
             f"{t_res.best_val:.3f}{r_txt} | test nll {nll_txt} ({meta['seconds']:.1f} s)")
    log.debug(f"{tag}: T validation NLL per check {_curve(t_res.val_losses)}"
              + ("" if r_res is None else
                 f"; R validation reconstruction per check {_curve(r_res.val_losses)}"))
    return meta


def _curve(values: list[float]) -> str:
    return " ".join(f"{v:.3f}" for v in values)


@torch.no_grad()
def _recall_samples(rec: RecallCVAE, sampler: VelocitySampler, data: StageTensors,
                    norm: Normaliser, cfg: TrainConfig, gen: torch.Generator) -> torch.Tensor:
    n = cfg.recall.samples_saved
    if n == 0:
        return torch.empty(0)
    rows = torch.randint(len(data.train_x), (max(1, n // cfg.recall.num_recall),), generator=gen)
    v = sampler.sample(n, data.train_x[rows, data.phi_dim:], gen)[:n]
    phi = rec.decode(v, torch.randn(len(v), rec.latent, generator=gen))
    p = data.phi_dim
    return phi * torch.from_numpy(norm.x_std[:p]) + torch.from_numpy(norm.x_mean[:p])


@torch.no_grad()
def _recall_quality(rec: RecallCVAE, sampler: VelocitySampler, norm: Normaliser, p: int,
                    gen: torch.Generator, env: str, vals: dict[str, Split]) -> dict[str, Any]:
    """R^i's held-out quality on the val split of every environment seen (z-scored in stage 1's
    units; :func:`ctl_data.train.recall.recall_quality`), the current one's at the top level,
    and ``spread_sampler``: recalled phi std with v^r from the recall sampler over the current
    environment's real phi std. Own generator: the training draws do not depend on it."""
    per_env = {}
    for e, s in vals.items():
        x = norm.x(s.x)
        per_env[e] = recall_quality(rec, x[:, :p], x[:, p:], gen)
    current = per_env[env]
    x = norm.x(vals[env].x)
    v_r = sampler.sample(len(x), x[:, p:], gen)
    fake = rec.decode(v_r, torch.randn(len(v_r), rec.latent, generator=gen))
    spread_sampler = float((fake.std(0) / x[:, :p].std(0).clamp_min(1e-8)).mean())
    return {"heldout": current, "spread_sampler": spread_sampler, "heldout_per_env": per_env}


# ---------------------------------------------------------------- metrics over the run

def _last_stages(run_dir: Path, cfg: dict[str, Any]) -> dict[str, dict[str, Path]]:
    out: dict[str, dict[str, Path]] = {}
    last = cfg["start_index"] + len(cfg["seq"]) - 1
    for m in cfg["methods"]:
        for s in cfg["seeds"]:
            folder = stage_dir(run_dir, m, s, last, cfg["seq"][-1])
            if (folder / "meta.json").exists():
                out.setdefault(m, {})[str(s)] = folder
    return out


def write_metrics(run_dir: Path) -> dict[str, Any]:
    """Assemble ``metrics.json`` (format :data:`ctl_data.versions.FORMATS` ``metrics``) from the
    finished stages of every lineage: per seed the n and f matrices, calibration and R's numbers
    per stage (:func:`ctl_data.train.metrics.diagnose_lineage`, which evaluates every stage's
    checkpoint on the test splits again), per method their statistics over seeds, and the paired
    per-seed differences of proposed against every other method."""
    cfg = json.loads((run_dir / "config.json").read_text())
    envs = list(cfg["prior_envs"]) + list(cfg["seq"])
    card = open_dataset(cfg["data"])
    splits: dict[tuple[str, str, tuple[str, ...], str], tuple[Any, Any]] = {}

    def load(env: str, split: str, v_cols: list[str], timing: str) -> tuple[Any, Any]:
        key = (env, split, tuple(v_cols), timing)
        if key not in splits:
            s = load_split(cfg["data"], env, split, card, v_cols, timing)
            splits[key] = (s.x, s.y)
        return splits[key]

    methods: dict[str, Any] = {}
    for m, seeds in _last_stages(run_dir, cfg).items():
        per_seed = {s: diagnose_lineage(envs, lineage_folders(folder)[-len(envs):], load)
                    for s, folder in seeds.items()}
        methods[m] = {"seeds": per_seed, "summary": summarise_method(per_seed)}
    out: dict[str, Any] = {
        "format_version": current_version("metrics"), "envs": envs,
        "statistics": {"bootstrap": dict(BOOTSTRAP), "interval": "percentile bootstrap of the "
                       "mean over seeds", "paired_test": "two-sided Wilcoxon signed-rank on the "
                       "per-seed differences (zero differences dropped)",
                       "reference": PAIRED_REFERENCE},
        "methods": methods, "paired": paired_comparisons(methods),
    }
    write_run_json(run_dir / "metrics.json", out)
    return out
