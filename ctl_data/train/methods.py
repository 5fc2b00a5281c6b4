"""How one stage of the continual update trains, shared by every method (method.md section 6).

Every method trains T^i from T^{i-1} on d^i with the member NLL plus lambda times the method's
extra term, and carries its memory into the next stage; the methods themselves (which term,
which memory, whether a recall model R is trained) are the entries of
:mod:`ctl_data.train.registry`. The terms and memory updates the six entries use live here:

- ``distillation_kl`` (lwf): KL(T^i || T^{i-1}) per member on d^i's own inputs (the paper's
  definition; the released code's lwf branch never computes it and degenerates to wvn).
- ``recall_consistency`` (proposed, ngr): symmetrised KL per member between T^i and T^{i-1} on
  a fresh recall batch from R^{i-1}. R^i is trained on d^i plus recalls of R^{i-1}; a method's
  recall filter (proposed: ``below_tau``, max over outputs of (s2_ale + s2_epi) under T^{i-1}
  below tau) decides which recalls are kept; without one (ngr) all are.
- ``union_with_memory`` with memory ``keep_all`` (cm, ``method.cm_update``): ``union`` (paper)
  trains T^i on d^1..d^i (the kept past training sets plus d^i) with plain NLL;
  ``per_env_lambda`` (released code) trains on d^i with ``replay_per_env``: lambda x the member
  NLL on one batch of each past d^k, summed over k.
- ``replay_cluster`` with memory ``keep_novel_clusters`` (imost): member NLL on one random
  cluster of an incremental buffer per step; after the stage a batch of d^i becomes a new
  cluster only if its input Gaussian is farther than ``imost_threshold`` (symmetrised KL,
  0.5 KL(a||b) + 0.5 KL(b||a), summed over input dims) from every stored cluster.
- no term and no memory (wvn): fast adaptation.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from ctl_data.train.config import BudgetConfig, TrainConfig
from ctl_data.train.ensemble import (
    VectorEnsemble,
    ensemble_nll,
    gaussian_kl,
    gaussian_nll,
    kl_per_member,
    member_batches,
    predict,
    symmetrised_kl,
)
from ctl_data.train.recall import (
    RecallBatch,
    RecallCVAE,
    VelocitySampler,
    recall,
    recall_loss,
    recall_reconstruction,
    tau_filter,
)

if TYPE_CHECKING:
    from ctl_data.train.registry import Method


@dataclass
class StageTensors:
    """d^i in z-scored units: inputs x = [phi, v], targets y."""

    train_x: Tensor
    train_y: Tensor
    val_x: Tensor
    val_y: Tensor
    phi_dim: int


@dataclass
class Previous:
    """What stage i may use from stage i-1: frozen models and the method's kept memory."""

    ensemble: VectorEnsemble | None = None
    recall: RecallCVAE | None = None
    memory: dict[str, Tensor] = field(default_factory=dict)


@dataclass
class FitResult:
    train_losses: list[float]
    val_losses: list[float]
    epochs: int
    best_val: float
    extra: dict[str, Any] = field(default_factory=dict)


def _early_stopping_fit(model: torch.nn.Module, budget: BudgetConfig, epoch_fn: Callable[[], float],
                        val_fn: Callable[[], float]) -> FitResult:
    """Run epochs, validate every ``check_every``, stop after ``patience`` checks without
    improvement; restore the best validated weights if ``budget.restore_best``, else keep the
    last ones (the released code)."""
    best, best_state, bad = math.inf, copy.deepcopy(model.state_dict()), 0
    train_losses, val_losses = [], []
    epoch = 0
    for epoch in range(1, budget.max_epochs + 1):
        train_losses.append(epoch_fn())
        if epoch % budget.check_every == 0 or epoch == budget.max_epochs:
            val = val_fn()
            val_losses.append(val)
            if val < best - 1e-6:
                best, best_state, bad = val, copy.deepcopy(model.state_dict()), 0
            else:
                bad += 1
                if bad >= budget.patience:
                    break
    if budget.restore_best:
        model.load_state_dict(best_state)
    return FitResult(train_losses, val_losses, epoch, best)


def sampler_for(cfg: TrainConfig, limits: dict[str, Any], v_columns: list[str], v_mean: Tensor,
                v_std: Tensor) -> VelocitySampler:
    """The recall sampler of a stage: ``limits`` as :func:`ctl_data.train.data.velocity_limits`
    gives (a checkpoint's meta keeps them; one without ``ratios`` samples every column
    uniformly)."""
    pairs = tuple((v_columns.index(name), v_columns.index(cmd), float(lo), float(hi))
                  for name, (cmd, lo, hi) in limits.get("ratios", {}).items())
    return VelocitySampler(torch.tensor(limits["low"]), torch.tensor(limits["high"]), v_mean,
                           v_std, cfg.recall.velocity_sampling, cfg.recall.num_recall, pairs)


@dataclass
class StageContext:
    """What a method's extra loss term may read in a continual stage (i > 1)."""

    model: VectorEnsemble
    teacher: VectorEnsemble
    prev: Previous
    data: StageTensors
    cfg: TrainConfig
    sampler: VelocitySampler | None


def train_traversability(model: VectorEnsemble, data: StageTensors, cfg: TrainConfig,
                         method: str | Method, prev: Previous, sampler: VelocitySampler | None
                         ) -> FitResult:
    """Train T^i (already initialised from T^{i-1}) with the method's loss."""
    spec = method_named(method)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, foreach=True)
    lam, m, bs = cfg.method.lam, model.members, cfg.batch_size
    x, y = (data.train_x, data.train_y) if spec.training_set is None else \
        spec.training_set(prev, data, cfg)
    # stage 1 has no T^{i-1}: every method is plain NLL there, so stage 1 is method-independent
    ctx = None if prev.ensemble is None else StageContext(model, prev.ensemble, prev, data, cfg,
                                                          sampler)

    def extra_term(xb: Tensor, mu: Tensor, s2: Tensor) -> Tensor | float:
        if ctx is None or spec.extra_loss is None:
            return 0.0
        return spec.extra_loss(ctx, xb, mu, s2)

    def epoch() -> float:
        model.train()
        total, steps = 0.0, 0
        for idx in member_batches(len(x), m, bs):
            xb, yb = x[idx], y[idx]
            mu, s2 = model(xb)
            loss = (gaussian_nll(mu, s2, yb) + lam * extra_term(xb, mu, s2)).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total, steps = total + float(loss.detach()) / m, steps + 1
        return total / max(steps, 1)

    def val() -> float:
        return float(ensemble_nll(predict(model, data.val_x), data.val_y))

    return _early_stopping_fit(model, cfg.t_budget, epoch, val)


def train_recall(model: RecallCVAE, data: StageTensors, cfg: TrainConfig, method: str | Method,
                 prev: Previous, sampler: VelocitySampler) -> FitResult:
    """Train R^i (initialised from R^{i-1}) on d^i plus (for i > 1) recalls of R^{i-1}."""
    keep = method_named(method).recall_filter
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, foreach=True)
    p, bs = data.phi_dim, cfg.batch_size
    x = data.train_x
    kept, offered = [0], [0]
    use_recall = prev.recall is not None and prev.ensemble is not None

    def epoch() -> float:
        model.train()
        total, steps = 0.0, 0
        perm = torch.randperm(len(x))
        for s in range(0, len(x), bs):
            xb = x[perm[s:s + bs]]
            if use_recall:
                assert prev.recall is not None
                assert prev.ensemble is not None
                rb = recall(prev.recall, prev.ensemble, sampler,
                            cfg.recall.num_recall * len(xb), xb[:, p:])
                xr = rb.x
                if keep is not None:
                    xr = xr[keep(rb, cfg)]
                kept[0] += len(xr)
                offered[0] += len(rb.x)
                xb = torch.cat([xb, xr])
            loss = recall_loss(model, xb[:, :p], xb[:, p:], cfg.recall)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total, steps = total + float(loss.detach()), steps + 1
        return total / max(steps, 1)

    def val() -> float:
        model.eval()
        return recall_reconstruction(model, data.val_x[:, :p], data.val_x[:, p:])

    res = _early_stopping_fit(model, cfg.r_budget, epoch, val)
    if use_recall:
        res.extra["recall_kept_fraction"] = kept[0] / max(offered[0], 1)
    return res


# ---------------------------------------------------------------- memory kept between stages

def _input_gaussian(xb: Tensor) -> tuple[Tensor, Tensor]:
    return xb.mean(0), xb.var(0, unbiased=False) + 1e-6


def cluster_distance(mean_a: Tensor, var_a: Tensor, mean_b: Tensor, var_b: Tensor) -> Tensor:
    """Symmetrised KL between diagonal Gaussians, summed over dims (broadcasts over clusters)."""
    return 0.5 * (gaussian_kl(mean_a, var_a, mean_b, var_b)
                  + gaussian_kl(mean_b, var_b, mean_a, var_a)).sum(-1)


def update_memory(method: str | Method, memory: dict[str, Tensor], data: StageTensors,
                  cfg: TrainConfig) -> dict[str, Tensor]:
    """Memory the method carries into the next stage (after training on d^i)."""
    update = method_named(method).memory_update
    return {} if update is None else update(memory, data, cfg)


def keep_all(memory: dict[str, Tensor], data: StageTensors, cfg: TrainConfig
             ) -> dict[str, Tensor]:
    """Complete memory: every past training set, with each row's stage number (``stage``,
    0 for the first kept set) so the released per-environment replay can tell them apart."""
    here = {"x": data.train_x.clone(), "y": data.train_y.clone()}
    if not memory:
        return {**here, "stage": torch.zeros(len(data.train_x), dtype=torch.int64)}
    stage = _memory_stages(memory)
    nxt = int(stage.max()) + 1 if len(stage) else 0
    return {"x": torch.cat([memory["x"], here["x"]]), "y": torch.cat([memory["y"], here["y"]]),
            "stage": torch.cat([stage, torch.full((len(here["x"]),), nxt, dtype=torch.int64)])}


def _memory_stages(memory: dict[str, Tensor]) -> Tensor:
    """Each kept row's stage number (a memory written before stages were kept: all one)."""
    stage = memory.get("stage")
    return torch.zeros(len(memory["x"]), dtype=torch.int64) if stage is None else stage


def keep_novel_clusters(memory: dict[str, Tensor], data: StageTensors, cfg: TrainConfig
                        ) -> dict[str, Tensor]:
    """IMOST's buffer: batches of d^i whose input Gaussian is far from every stored cluster."""
    bs = cfg.batch_size
    xs = list(memory["x"]) if memory else []
    ys = list(memory["y"]) if memory else []
    means = list(memory["mean"]) if memory else []
    vars_ = list(memory["var"]) if memory else []
    perm = torch.randperm(len(data.train_x))
    for s in range(0, len(perm) - bs + 1, bs):
        xb, yb = data.train_x[perm[s:s + bs]], data.train_y[perm[s:s + bs]]
        mean, var = _input_gaussian(xb)
        if means:
            d = cluster_distance(mean, var, torch.stack(means), torch.stack(vars_))
            if float(d.min()) <= cfg.method.imost_threshold:
                continue
        xs.append(xb)
        ys.append(yb)
        means.append(mean)
        vars_.append(var)
    return {"x": torch.stack(xs), "y": torch.stack(ys), "mean": torch.stack(means),
            "var": torch.stack(vars_)}


def memory_bytes(ensemble: VectorEnsemble, recall_model: RecallCVAE | None,
                 memory: dict[str, Tensor]) -> dict[str, int]:
    """Bytes kept between stages: model parameters and data/buffers."""
    models = ensemble.n_bytes() + (recall_model.n_bytes() if recall_model is not None else 0)
    data = sum(t.numel() * t.element_size() for t in memory.values())
    return {"models": models, "data": data, "total": models + data}


# ---------------------------------------------------------------- the methods' extra terms

def distillation_kl(ctx: StageContext, xb: Tensor, mu: Tensor, s2: Tensor) -> Tensor | float:
    """KL(T^i || T^{i-1}) per member on the batch's own inputs."""
    with torch.no_grad():
        mu_t, s2_t = ctx.teacher(xb)
    return kl_per_member(mu, s2, mu_t, s2_t)


def recall_consistency(ctx: StageContext, xb: Tensor, mu: Tensor, s2: Tensor
                       ) -> Tensor | float:
    """Symmetrised KL between T^i and T^{i-1} on a fresh recall batch of R^{i-1}."""
    assert ctx.prev.recall is not None
    assert ctx.sampler is not None
    n_recall = ctx.cfg.recall.num_recall * ctx.cfg.batch_size
    rb = recall(ctx.prev.recall, ctx.teacher, ctx.sampler, n_recall,
                xb[0, :, ctx.data.phi_dim:])
    mu_r, s2_r = ctx.model(rb.x)
    return symmetrised_kl(mu_r, s2_r, rb.mu_m, rb.s2_m)


def union_with_memory(prev: Previous, data: StageTensors, cfg: TrainConfig
                      ) -> tuple[Tensor, Tensor]:
    """cm's training set: d^1..d^i (kept memory + d^i) when ``cm_update`` is ``union`` (paper),
    else d^i alone (the released per-environment replay adds the past as a term)."""
    mem_x, mem_y = prev.memory.get("x"), prev.memory.get("y")
    if cfg.method.cm_update != "union" or mem_x is None or mem_y is None:
        return data.train_x, data.train_y
    return torch.cat([mem_x, data.train_x]), torch.cat([mem_y, data.train_y])


def replay_per_env(ctx: StageContext, xb: Tensor, mu: Tensor, s2: Tensor) -> Tensor | float:
    """``per_env_lambda`` (released code): per member, the NLL on one random batch of each past
    d^k, summed over k. Nothing under ``union`` (the past is in the training set)."""
    mem_x, mem_y = ctx.prev.memory.get("x"), ctx.prev.memory.get("y")
    if ctx.cfg.method.cm_update == "union" or mem_x is None or mem_y is None:
        return 0.0
    stage = _memory_stages(ctx.prev.memory)
    total: Tensor | float = 0.0
    for k in torch.unique(stage).tolist():
        rows = torch.nonzero(stage == k).squeeze(1)
        idx = rows[torch.randint(len(rows), (ctx.model.members, ctx.cfg.batch_size))]
        mu_c, s2_c = ctx.model(mem_x[idx])
        total = total + gaussian_nll(mu_c, s2_c, mem_y[idx])
    return total


def replay_cluster(ctx: StageContext, xb: Tensor, mu: Tensor, s2: Tensor) -> Tensor | float:
    """Member NLL on one random kept cluster (the same for every member)."""
    mem_x, mem_y = ctx.prev.memory.get("x"), ctx.prev.memory.get("y")
    if mem_x is None or mem_y is None:
        return 0.0
    c = int(torch.randint(len(mem_x), ()))
    mu_c, s2_c = ctx.model(mem_x[c])
    return gaussian_nll(mu_c, s2_c, mem_y[c])


def below_tau(batch: RecallBatch, cfg: TrainConfig) -> Tensor:
    """Keep recalls whose predictive variance under T^{i-1} is below tau (proposed)."""
    return tau_filter(batch, cfg.method.tau)


def method_named(method: str | Method) -> Method:
    # the registry imports this module for the terms above, so it is looked up at call time
    from ctl_data.train.registry import method_named as lookup

    return lookup(method)
