"""The fit loops of one stage, shared by every method (method.md section 6): T^i with the
member NLL plus lambda times the method's extra term, R^i on d^i plus the recalls its filter
keeps, both with per-seed early stopping; the recall sampler and the memory a method carries on.

What differs between methods (term, filter, memory, training set) is read from their entries in
:mod:`ctl_data.train.registry`, the pieces themselves are in :mod:`ctl_data.train.terms`.

Seeds are a batch dimension: one call trains the S seeds of a method together (T as one
seed-major :class:`VectorEnsemble` of S*M members, R as a :class:`RecallStack` of S), each seed
with its own generators (:class:`SeedStreams`: init, data order, recall and noise draws), its
own early stopping and its own results, so a seed's numbers do not depend on which seeds train
beside it (a per-seed run is S = 1 of the same code).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ctl_data.train import progress
from ctl_data.train.adam import FlatAdam
from ctl_data.train.config import BudgetConfig, RecallConfig, TrainConfig
from ctl_data.train.ensemble import VectorEnsemble, gaussian_nll, member_batches, predict_seeds
from ctl_data.train.recall import (
    RecallStack,
    VelocitySampler,
    recall,
    recall_loss,
    recall_reconstruction,
)
from ctl_data.train.registry import Method, method_named
from ctl_data.train.terms import Previous, StageContext, StageTensors

#: What each seed's generators are for; each (seed, stage, purpose) has its own stream.
PURPOSES = ("init_t", "init_r", "train_t", "train_r", "memory", "samples", "quality")


@dataclass(frozen=True)
class SeedStreams:
    """The seeds trained together in one stage and their random streams: one
    ``torch.Generator`` per (seed, stage, purpose), seeded by ``numpy.random.SeedSequence`` of
    (seed, stage, purpose index), so a seed's draws do not depend on the other seeds, and the
    draws of one phase (T's training) do not shift another's (R's)."""

    seeds: tuple[int, ...]
    stage: int

    def __len__(self) -> int:
        return len(self.seeds)

    def generator(self, seed: int, purpose: str) -> torch.Generator:
        state = np.random.SeedSequence([seed, self.stage, PURPOSES.index(purpose)])
        return torch.Generator().manual_seed(int(state.generate_state(1, np.uint64)[0] >> 1))

    def generators(self, purpose: str) -> list[torch.Generator]:
        return [self.generator(s, purpose) for s in self.seeds]


@dataclass
class FitResult:
    train_losses: list[float]
    val_losses: list[float]
    epochs: int
    best_val: float
    extra: dict[str, Any] = field(default_factory=dict)


def _seed_rows(model: torch.nn.Module, s: int, seeds: int) -> list[Tensor]:
    """Copies of seed ``s``'s rows of every parameter (leading axis seed major)."""
    return [p.detach()[s * (len(p) // seeds):(s + 1) * (len(p) // seeds)].clone()
            for p in model.parameters()]


def _load_seed_rows(model: torch.nn.Module, s: int, seeds: int, rows: list[Tensor]) -> None:
    with torch.no_grad():
        for p, r in zip(model.parameters(), rows, strict=True):
            k = len(p) // seeds
            p[s * k:(s + 1) * k].copy_(r)


def _per_seed_sum(per_member: Tensor, seeds: int) -> Tensor:
    """(S*M,) -> (S,): each seed's members summed, one reduction over the member axis (the
    same sums, bit for bit, as a reduction per row: tests/train/test_step.py)."""
    return per_member.reshape(seeds, -1).sum(1)


def _early_stopping_fit(model: torch.nn.Module, seeds: int, budget: BudgetConfig,
                        epoch_fn: Callable[[list[bool]], list[float]],
                        val_fn: Callable[[], list[float]]) -> list[FitResult]:
    """Per seed: run epochs, validate every ``check_every``, stop after ``patience`` checks
    without improvement; restore the best validated weights if ``budget.restore_best``, else
    keep the last ones (the released code).

    The seeds train together; a seed that stops keeps the weights it had then (later epochs of
    the others change its rows, which are put back at the end), and ``epoch_fn`` is told which
    seeds are still active (counters of stopped seeds must not move)."""
    best = [math.inf] * seeds
    best_rows = [_seed_rows(model, s, seeds) for s in range(seeds)]
    final: list[list[Tensor] | None] = [None] * seeds
    bad, active = [0] * seeds, [True] * seeds
    train_losses: list[list[float]] = [[] for _ in range(seeds)]
    val_losses: list[list[float]] = [[] for _ in range(seeds)]
    epochs = [0] * seeds
    ran = 0
    for epoch in range(1, budget.max_epochs + 1):
        losses = epoch_fn(list(active))
        ran, was_active = epoch, list(active)
        for s in range(seeds):
            if active[s]:
                train_losses[s].append(losses[s])
                epochs[s] = epoch
        vals = None
        if epoch % budget.check_every == 0 or epoch == budget.max_epochs:
            vals = val_fn()
            for s in range(seeds):
                if not active[s]:
                    continue
                val_losses[s].append(vals[s])
                if vals[s] < best[s] - 1e-6:
                    best[s], best_rows[s], bad[s] = vals[s], _seed_rows(model, s, seeds), 0
                else:
                    bad[s] += 1
                    if bad[s] >= budget.patience:
                        active[s] = False
                        final[s] = best_rows[s] if budget.restore_best else \
                            _seed_rows(model, s, seeds)
        progress.epoch_end(epoch, budget.max_epochs, losses, vals, was_active)
        if not any(active):
            break
    progress.phase_end(ran, budget.max_epochs)
    for s in range(seeds):
        rows = final[s]
        if rows is None and budget.restore_best:
            rows = best_rows[s]
        if rows is not None:
            _load_seed_rows(model, s, seeds, rows)
    return [FitResult(train_losses[s], val_losses[s], epochs[s], best[s]) for s in range(seeds)]


def sampler_for(cfg: RecallConfig, limits: dict[str, Any], v_columns: list[str],
                v_mean: Tensor, v_std: Tensor, mode: str | None = None) -> VelocitySampler:
    """The recall sampler of a stage over the velocity inputs ``v_columns`` (z-scored with
    ``v_mean``, ``v_std``): ``limits`` as :func:`ctl_data.train.data.velocity_limits` gives (a
    checkpoint's meta keeps them; one without ``ratios`` samples every column uniformly;
    ``seen``, the histogram of the velocities driven before, for mode ``seen``). ``cfg`` is the
    train config's ``recall`` section; ``mode`` overrides its ``velocity_sampling`` (a method's
    own sampler)."""
    pairs = tuple((v_columns.index(name), v_columns.index(cmd), float(lo), float(hi))
                  for name, (cmd, lo, hi) in limits.get("ratios", {}).items())
    seen = limits.get("seen")
    cells = mass = None
    bins = 16
    if seen is not None:
        bins = int(seen["bins"])
        cells = torch.tensor(seen["cells"], dtype=torch.float32).reshape(-1, len(v_columns))
        mass = torch.tensor(seen["mass"], dtype=torch.float64)
    return VelocitySampler(torch.tensor(limits["low"]), torch.tensor(limits["high"]), v_mean,
                           v_std, mode or cfg.velocity_sampling, cfg.num_recall,
                           pairs, cells, mass, bins)


def _phi_noise(xb: Tensor, p: int, std: float, generators: Sequence[torch.Generator | None]
               ) -> Tensor:
    """``xb`` (S*M, b, D) with N(0, std^2) added to its first ``p`` columns (phi), each seed's
    rows from its own generator."""
    rows = xb.shape[0] // len(generators)
    noise = torch.cat([torch.randn(rows, xb.shape[1], p, generator=g) for g in generators])
    return torch.cat([xb[..., :p] + std * noise, xb[..., p:]], -1)


def train_traversability(model: VectorEnsemble, data: StageTensors, cfg: TrainConfig,
                         method: str | Method, prev: Previous, sampler: VelocitySampler | None,
                         generators: Sequence[torch.Generator | None]) -> list[FitResult]:
    """Train T^i of S = len(generators) seeds (``model``: S*M members, already initialised from
    T^{i-1}) with the method's loss; one result per seed."""
    spec = method_named(method)
    ens_cfg = cfg.ensemble
    # AdamW only where weight decay is asked for: FlatAdam is torch's Adam bit for bit
    opt: FlatAdam | torch.optim.AdamW = FlatAdam(model.parameters(), lr=cfg.lr) \
        if ens_cfg.weight_decay == 0 else \
        torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=ens_cfg.weight_decay,
                          foreach=True)
    lam, bs, seeds = cfg.method.lam, cfg.batch_size, len(generators)
    m = model.members // seeds
    x, y = (data.train_x, data.train_y) if spec.training_set is None else \
        spec.training_set(prev, data, cfg)
    # bootstrap: member k's row j is row boot[k, j] (one resample per member and stage)
    boot = None if not ens_cfg.bootstrap else torch.cat(
        [torch.randint(len(x), (m, len(x)), generator=g) for g in generators])
    # stage 1 has no T^{i-1}: every method is plain NLL there, so stage 1 is method-independent
    ctx = None if prev.ensemble is None else StageContext(model, prev.ensemble, prev, data, cfg,
                                                          sampler, generators)

    def extra_term(xb: Tensor, mu: Tensor, s2: Tensor) -> Tensor | float:
        if ctx is None or spec.extra_loss is None:
            return 0.0
        return spec.extra_loss(ctx, xb, mu, s2)

    def epoch(active: list[bool]) -> list[float]:
        model.train()
        total, steps = torch.zeros(seeds), 0
        for idx in member_batches(len(x), m, bs, generators):
            if boot is not None:
                idx = torch.gather(boot, 1, idx)
            xb, yb = x[idx], y[idx]
            if ens_cfg.input_noise > 0:
                xb = _phi_noise(xb, data.phi_dim, ens_cfg.input_noise, generators)
            mu, s2 = model(xb)
            per_member = gaussian_nll(mu, s2, yb) + lam * extra_term(xb, mu, s2)
            opt.zero_grad(set_to_none=True)
            per_member.sum().backward()
            opt.step()
            total, steps = total + _per_seed_sum(per_member.detach(), seeds) / m, steps + 1
        return (total / max(steps, 1)).tolist()

    def val() -> list[float]:
        mom = predict_seeds(model, data.val_x, seeds)
        # one reduction per seed, as a run of that seed alone (see recall_loss)
        return [float(gaussian_nll(mom.mu[k], mom.s2[k], data.val_y)) for k in range(seeds)]

    return _early_stopping_fit(model, seeds, cfg.t_budget, epoch, val)


def train_recall(model: RecallStack, data: StageTensors, cfg: TrainConfig, method: str | Method,
                 prev: Previous, sampler: VelocitySampler,
                 generators: Sequence[torch.Generator | None]) -> list[FitResult]:
    """Train R^i of S seeds (a stack, initialised from R^{i-1}) on d^i plus (for i > 1) recalls
    of R^{i-1}; the method's filter weights the recalls it removes 0 (proposed) or gives each
    recall a weight in (0, 1] (proposed-epi: rescaled to mean 1 over the recall batch, see
    ``Method.redistribute_recalls``); the kept fraction is the mean weight the filter gave."""
    spec = method_named(method)
    keep = spec.recall_filter
    opt = FlatAdam(model.parameters(), lr=cfg.lr)
    p, bs, seeds = data.phi_dim, cfg.batch_size, len(generators)
    x = data.train_x
    # counts as tensors, read once at the end (no per-seed float() in the step)
    kept = torch.zeros(seeds, dtype=torch.float64)
    offered = torch.zeros(seeds, dtype=torch.int64)
    use_recall = prev.recall is not None and prev.ensemble is not None

    def epoch(active: list[bool]) -> list[float]:
        model.train()
        total, steps = torch.zeros(seeds), 0
        perm = torch.stack([torch.randperm(len(x), generator=g) for g in generators])
        for s in range(0, len(x), bs):
            xb = x[perm[:, s:s + bs]]
            weight = torch.ones(xb.shape[:2])
            if use_recall:
                assert prev.recall is not None
                assert prev.ensemble is not None
                rb = recall(prev.recall, prev.ensemble, sampler,
                            cfg.recall.num_recall * xb.shape[1], xb[..., p:], generators)
                mask = keep(rb, cfg).float() if keep is not None else \
                    torch.ones(rb.x.shape[:2])
                on = torch.tensor(active)
                kept.add_(torch.where(on, mask.sum(1).double(), 0.0))
                offered.add_(on * mask.shape[1])
                if spec.redistribute_recalls:  # per seed, as a run of that seed alone
                    mask = mask / mask.mean(1, keepdim=True)
                xb = torch.cat([xb, rb.x], 1)
                weight = torch.cat([weight, mask], 1)
            losses = recall_loss(model, xb[..., :p], xb[..., p:], weight, cfg.recall, generators)
            opt.zero_grad(set_to_none=True)
            losses.sum().backward()
            opt.step()
            total, steps = total + losses.detach(), steps + 1
        return (total / max(steps, 1)).tolist()

    def val() -> list[float]:
        model.eval()
        return recall_reconstruction(model, data.val_x[:, :p], data.val_x[:, p:]).tolist()

    results = _early_stopping_fit(model, seeds, cfg.r_budget, epoch, val)
    if use_recall:
        kept_l, offered_l = kept.tolist(), offered.tolist()
        for k, res in enumerate(results):
            res.extra["recall_kept_fraction"] = kept_l[k] / max(offered_l[k], 1)
    return results



def update_memory(method: str | Method, memory: dict[str, Tensor], data: StageTensors,
                  cfg: TrainConfig, generator: torch.Generator | None = None
                  ) -> dict[str, Tensor]:
    """Memory one seed's method carries into the next stage (after training on d^i)."""
    update = method_named(method).memory_update
    return {} if update is None else update(memory, data, cfg, generator)

