"""The continual update of one stage for the proposed method and the five baselines (SPEC 6).

Every method trains T^i from T^{i-1} on d^i with the member NLL; they differ in the extra term
(weight lambda) added per step:

- ``wvn``: none (fast adaptation).
- ``lwf``: KL(T^i || T^{i-1}) per member on d^i's own inputs (the paper's definition; the
  released code's lwf branch never computes it and degenerates to wvn).
- ``cm``: member NLL on a replay batch drawn from every past training set (kept in memory).
- ``imost``: member NLL on one random cluster of an incremental buffer per step; after the stage
  a batch of d^i becomes a new cluster only if its input Gaussian is farther than
  ``imost_threshold`` (symmetrised KL, 0.5 KL(a||b) + 0.5 KL(b||a), summed over input dims) from
  every stored cluster.
- ``proposed`` / ``ngr``: symmetrised KL per member between T^i and T^{i-1} on a fresh recall
  batch from R^{i-1}. R^i is trained on d^i plus recalls of R^{i-1}; ``proposed`` keeps only
  recalls with max over outputs of (s2_ale + s2_epi) under T^{i-1} below tau, ``ngr`` keeps all.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ctl_data.train.config import RECALL_METHODS, BudgetConfig, TrainConfig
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
    RecallCVAE,
    VelocitySampler,
    recall,
    recall_loss,
    recall_reconstruction,
    tau_filter,
)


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
    extra: dict[str, float] = field(default_factory=dict)


def _early_stopping_fit(model: torch.nn.Module, budget: BudgetConfig, epoch_fn: Callable[[], float],
                        val_fn: Callable[[], float]) -> FitResult:
    """Run epochs, validate every ``check_every``, stop after ``patience`` checks without
    improvement, and restore the best validated weights."""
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
    model.load_state_dict(best_state)
    return FitResult(train_losses, val_losses, epoch, best)


def sampler_for(cfg: TrainConfig, low: Tensor, high: Tensor, v_mean: Tensor,
                v_std: Tensor) -> VelocitySampler:
    return VelocitySampler(low, high, v_mean, v_std, cfg.recall.velocity_sampling,
                           cfg.recall.num_recall)


def train_traversability(model: VectorEnsemble, data: StageTensors, cfg: TrainConfig,
                         method: str, prev: Previous, sampler: VelocitySampler | None
                         ) -> FitResult:
    """Train T^i (already initialised from T^{i-1}) with the method's loss."""
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, foreach=True)
    lam, m, bs = cfg.method.lam, model.members, cfg.batch_size
    teacher = prev.ensemble
    n_recall = cfg.recall.num_recall * bs
    x, y = data.train_x, data.train_y
    mem_x, mem_y = prev.memory.get("x"), prev.memory.get("y")
    continual = teacher is not None

    def extra_term(xb: Tensor, mu: Tensor, s2: Tensor) -> Tensor | float:
        if not continual or method == "wvn":
            return 0.0
        assert teacher is not None
        if method == "lwf":
            with torch.no_grad():
                mu_t, s2_t = teacher(xb)
            return kl_per_member(mu, s2, mu_t, s2_t)
        if method in RECALL_METHODS:
            assert prev.recall is not None and sampler is not None
            rb = recall(prev.recall, teacher, sampler, n_recall, xb[0, :, data.phi_dim:])
            mu_r, s2_r = model(rb.x)
            return symmetrised_kl(mu_r, s2_r, rb.mu_m, rb.s2_m)
        if method == "cm" and mem_x is not None and mem_y is not None:
            idx = torch.randint(len(mem_x), (m, bs))
            mu_c, s2_c = model(mem_x[idx])
            return gaussian_nll(mu_c, s2_c, mem_y[idx])
        if method == "imost" and mem_x is not None and mem_y is not None:
            c = int(torch.randint(len(mem_x), ()))
            mu_c, s2_c = model(mem_x[c])
            return gaussian_nll(mu_c, s2_c, mem_y[c])
        return 0.0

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


def train_recall(model: RecallCVAE, data: StageTensors, cfg: TrainConfig, method: str,
                 prev: Previous, sampler: VelocitySampler) -> FitResult:
    """Train R^i (initialised from R^{i-1}) on d^i plus (for i > 1) recalls of R^{i-1}."""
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
                assert prev.recall is not None and prev.ensemble is not None
                rb = recall(prev.recall, prev.ensemble, sampler,
                            cfg.recall.num_recall * len(xb), xb[:, p:])
                xr = rb.x
                if method == "proposed":
                    xr = xr[tau_filter(rb, cfg.method.tau)]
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


def update_memory(method: str, memory: dict[str, Tensor], data: StageTensors,
                  cfg: TrainConfig) -> dict[str, Tensor]:
    """Memory the method carries into the next stage (after training on d^i)."""
    if method == "cm":
        if not memory:
            return {"x": data.train_x.clone(), "y": data.train_y.clone()}
        return {"x": torch.cat([memory["x"], data.train_x]),
                "y": torch.cat([memory["y"], data.train_y])}
    if method != "imost":
        return {}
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


def memory_bytes(method: str, ensemble: VectorEnsemble, recall_model: RecallCVAE | None,
                 memory: dict[str, Tensor]) -> dict[str, int]:
    """Bytes kept between stages: model parameters and data/buffers."""
    models = ensemble.n_bytes() + (recall_model.n_bytes() if recall_model is not None else 0)
    data = sum(t.numel() * t.element_size() for t in memory.values())
    return {"models": models, "data": data, "total": models + data}
