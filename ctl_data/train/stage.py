"""One stage of the continual update for the seeds of one method: train T^i (and R^i) on d^i,
evaluate each seed on the test split of every environment seen, write one checkpoint per seed.

What a stage trains on is a :class:`StageInputs`; the columns it trains on are picked once per
stage (:func:`ctl_data.train.data.train_columns`) and used for every split it reads, the sampler
and the checkpoint's meta. The fit loops are :mod:`ctl_data.train.fit`; the run that chains the
stages is :mod:`ctl_data.train.continual`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ctl_data.datasets import Dataset
from ctl_data.errors import ConfigError
from ctl_data.train.checkpoints import StageCheckpoint, parent_ref, save_stage
from ctl_data.train.config import TrainConfig
from ctl_data.train.data import (
    Split,
    env_fingerprint,
    read_training_split,
    seen_velocities,
    train_columns,
    velocity_limits,
)
from ctl_data.train.ensemble import Normaliser, VectorEnsemble, stack_ensembles
from ctl_data.train.fit import (
    FitResult,
    SeedStreams,
    sampler_for,
    train_recall,
    train_traversability,
    update_memory,
)
from ctl_data.train.metrics import test_nll
from ctl_data.train.recall import (
    RecallCVAE,
    RecallStack,
    VelocitySampler,
    recall_quality,
    seen_quality,
)
from ctl_data.train.registry import Method
from ctl_data.train.terms import Previous, StageTensors

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StageInputs:
    """What one stage trains on: stage ``index`` (1 for a lineage's first) on environment
    ``env``, ``envs`` the environments seen up to it (this one last; each is evaluated), from
    the dataset ``data_dir`` (opened as ``card``), with ``cfg`` and ``method``."""

    index: int
    env: str
    envs: list[str]
    data_dir: Path
    card: Dataset
    cfg: TrainConfig
    method: Method


@dataclass
class _Stage:
    """What a stage derived once for all its seeds: the columns, stage 1's normaliser, the
    sampler's limits (with this environment's seen velocities), d^i's train and val splits,
    and the job's cache of test splits."""

    inputs: StageInputs
    columns: dict[str, list[str]]
    norm: Normaliser
    limits: dict[str, Any]
    train: Split
    val: Split
    cache: dict[str, Split]

    def split(self, env: str, name: str) -> Split:
        s = self.inputs
        return read_training_split(s.data_dir, env, name, s.card, self.columns,
                                   s.cfg.label_timing)

    def test_split(self, env: str) -> Split:
        if env not in self.cache:
            self.cache[env] = self.split(env, "test")
        return self.cache[env]


@dataclass
class _SeedResult:
    """What one seed's training of the stage produced, to evaluate and write."""

    seed: int
    prev: StageCheckpoint | None
    ensemble: VectorEnsemble
    recall: RecallCVAE | None
    memory: dict[str, torch.Tensor]
    samples: torch.Tensor | None
    t_res: FitResult
    r_res: FitResult | None
    seconds: float


def train_stage(stage: StageInputs, folders: dict[int, Path],
                prevs: dict[int, StageCheckpoint | None], cache: dict[str, Split], tag: str
                ) -> dict[int, dict[str, Any]]:
    """Train T^i (and R^i) of one stage for every seed of ``folders`` together, evaluate each on
    every test split seen, and write one checkpoint per seed; the metas by seed.

    Args:
        stage: the stage and what it trains on.
        folders: each seed's checkpoint folder to write.
        prevs: each seed's stage i-1 (None at stage 1), for the seeds of ``folders``.
        cache: test splits by environment, kept between the stages of a job (filled here).
        tag: the start of the stage's log lines, e.g. ``[proposed seeds 0,1] stage 1 d2``.

    Raises:
        ConfigError: ``prevs`` is not for the seeds of ``folders``, or mixes first and
            continued stages.
        DatasetError: a split cannot be read (:func:`ctl_data.train.data.read_training_split`).
    """
    spec, cfg, card, env = stage.method, stage.cfg, stage.card, stage.env
    t0 = time.perf_counter()
    seeds = list(folders)
    if list(prevs) != seeds:
        raise ConfigError(f"{tag}: previous stages given for seeds {list(prevs)}, "
                          f"training seeds {seeds}")
    streams = SeedStreams(tuple(seeds), stage.index)
    cols = train_columns(card, cfg.v_columns)
    v_cols = cols["v_columns"]
    train, val = (read_training_split(stage.data_dir, env, name, card, cols, cfg.label_timing)
                  for name in ("train", "val"))
    p = train.phi.shape[1]
    first = prevs[seeds[0]]
    if first is None:
        if any(v is not None for v in prevs.values()):
            raise ConfigError(f"{tag}: seeds mix a first stage with continued ones")
        norm = Normaliser.fit(train.x, train.y)
        limits = velocity_limits(card, train.v, v_cols)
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
    sampler = sampler_for(cfg.recall, limits, v_cols, v_mean, v_std, spec.velocity_sampling)
    limits = {**limits, "seen": seen_velocities(train.v, limits)}
    sampler_next = sampler_for(cfg.recall, limits, v_cols, v_mean, v_std,
                               spec.velocity_sampling)
    derived = _Stage(stage, cols, norm, limits, train, val, cache)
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
                                      env, {e: val if e == env else derived.split(e, "val")
                                            for e in dict.fromkeys(stage.envs)
                                            if e in card.envs})
            res = r_res[k]
            assert res is not None
            res.extra.update(quality)
        memory = update_memory(spec, previous.memory[k] if previous.memory else {}, data, cfg,
                               streams.generator(seed, "memory"))
        result = _SeedResult(seed, prevs[seed], ens_k, rec_k, memory, samples, t_res[k],
                             r_res[k], seconds + time.perf_counter() - t1)
        metas[seed] = _finish_stage(derived, result, folders[seed])
    return metas


def _new_ensemble(cfg: TrainConfig, in_dim: int, out_dim: int,
                  generator: torch.Generator) -> VectorEnsemble:
    e = cfg.ensemble
    return VectorEnsemble(in_dim, out_dim, e.hidden, e.members, e.negative_slope, e.min_variance,
                          generator)


def _finish_stage(stage: _Stage, result: _SeedResult, folder: Path) -> dict[str, Any]:
    """One seed's evaluation on every test split seen, its meta and checkpoint."""
    s, prev, t_res, r_res = stage.inputs, result.prev, result.t_res, result.r_res
    env, data_dir = s.env, s.data_dir
    nll: dict[str, float | None] = {}
    for k_env in dict.fromkeys(s.envs):
        if k_env not in s.card.envs:
            nll[k_env] = None
            continue
        test = stage.test_split(k_env)
        nll[k_env] = test_nll(result.ensemble, stage.norm, test.x, test.y)
    meta = {
        "method": s.method.name, "seed": result.seed, "stage": s.index, "env": env,
        "parent": parent_ref(folder, prev.folder) if prev is not None else None,
        "envs_seen": list(s.envs),
        "config": s.cfg.to_dict(), "columns": stage.columns,
        "normalisation": stage.norm.to_dict(),
        "normalised_at": prev.meta["normalised_at"] if prev is not None else env,
        "velocity_limits": stage.limits,
        "dataset": {"path": str(data_dir.resolve()), "env": env,
                    "fingerprint": env_fingerprint(data_dir, env),
                    "samples": {"train": len(stage.train), "val": len(stage.val)}},
        "traversability": {"train_losses": t_res.train_losses, "val_losses": t_res.val_losses,
                           "epochs": t_res.epochs, "best_val_nll": t_res.best_val},
        "recall": None if r_res is None else {
            "train_losses": r_res.train_losses, "val_losses": r_res.val_losses,
            "epochs": r_res.epochs, "best_val_reconstruction": r_res.best_val, **r_res.extra},
        "memory_bytes": memory_bytes(result.ensemble, result.recall, result.memory,
                                     stage.limits.get("seen") if _uses_seen(s.method, s.cfg)
                                     else None),
        "test_nll": nll, "seconds": round(result.seconds, 3),
    }
    save_stage(folder, meta, result.ensemble, result.recall, result.memory, result.samples)
    tag = f"[{s.method.name} seed {result.seed}] stage {s.index} {env}"
    r_txt = "" if r_res is None else (f" | R {r_res.epochs} ep, best val reconstruction "
                                      f"{r_res.best_val:.3f}, kept weights' on val "
                                      f"{r_res.extra['heldout']['reconstruction']:.2f}"
                                      f"/{r_res.extra['heldout']['mean_reference']:.2f} spread "
                                      f"{r_res.extra['heldout']['spread']:.2f}"
                                      + (f" kept {r_res.extra['recall_kept_fraction']:.2f}"
                                         if "recall_kept_fraction" in r_res.extra else ""))
    nll_txt = " ".join(f"{k}={v:.3f}" for k, v in nll.items() if v is not None)
    log.info(f"{tag}: T {t_res.epochs} ep, train loss {t_res.train_losses[-1]:.3f}, "
             f"{_val_text(t_res, s.cfg.t_budget.restore_best)}{r_txt} | test NLL on the test "
             f"split {nll_txt} ({meta['seconds']:.1f} s)")
    log.debug(f"{tag}: T validation NLL per check {_curve(t_res.val_losses)}"
              + ("" if r_res is None else
                 f"; R validation reconstruction per check {_curve(r_res.val_losses)}"))
    return meta


def _val_text(res: FitResult, restore_best: bool) -> str:
    """The val NLL of the weights the stage keeps (the report's first-stage val number): the
    best check's where the budget restores it, else the last check's, with the best beside."""
    if restore_best or not res.val_losses:
        return f"val NLL {res.best_val:.3f} (best check, kept)"
    last = res.val_losses[-1]
    best = "" if f"{last:.3f}" == f"{res.best_val:.3f}" else f"; best {res.best_val:.3f}"
    return f"val NLL {last:.3f} (last check, kept{best})"


def _curve(values: list[float]) -> str:
    return " ".join(f"{v:.3f}" for v in values)


def memory_bytes(ensemble: VectorEnsemble, recall_model: RecallCVAE | None,
                 memory: dict[str, torch.Tensor], seen: dict[str, Any] | None = None
                 ) -> dict[str, int]:
    """Bytes kept between stages: model parameters, data/buffers and, for a method whose
    recall samples the seen velocities, their histogram ``seen`` (``velocity_limits.seen``) as
    its sampler holds it (cells float32, mass float64)."""
    models = ensemble.n_bytes() + (recall_model.n_bytes() if recall_model is not None else 0)
    data = sum(t.numel() * t.element_size() for t in memory.values())
    hist = 0 if seen is None else 4 * sum(len(c) for c in seen["cells"]) + 8 * len(seen["mass"])
    return {"models": models, "data": data, "histogram": hist, "total": models + data + hist}


def _uses_seen(method: Method, cfg: TrainConfig) -> bool:
    """The method's recall samples v^r from the seen-velocity histogram (it carries it on)."""
    return method.uses_recall and (method.velocity_sampling or
                                   cfg.recall.velocity_sampling) == "seen"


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
    the seen environments' pooled alike as ``heldout_seen``
    (:func:`ctl_data.train.recall.seen_quality`; the current one's at stage 1), and
    ``spread_sampler``: recalled phi std with v^r from the recall sampler over the current
    environment's real phi std. Own generator: the training draws do not depend on it."""
    per_env, xs = {}, {}
    for e, s in vals.items():
        x = xs[e] = norm.x(s.x)
        per_env[e] = recall_quality(rec, x[:, :p], x[:, p:], gen)
    current = per_env[env]
    x = xs[env]
    v_r = sampler.sample(len(x), x[:, p:], gen)
    fake = rec.decode(v_r, torch.randn(len(v_r), rec.latent, generator=gen))
    spread_sampler = float((fake.std(0) / x[:, :p].std(0).clamp_min(1e-8)).mean())
    # last: the draws above are those of runs before heldout_seen existed
    seen = current if len(vals) == 1 else seen_quality(rec, list(xs.values()), p, gen)
    return {"heldout": current, "spread_sampler": spread_sampler, "heldout_per_env": per_env,
            "heldout_seen": seen}
