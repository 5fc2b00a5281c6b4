"""The loss terms, recall filters and memory updates the continual methods are made of
(method.md section 6), and what a term may read (:class:`StageContext`).

Every method trains T^i from T^{i-1} on d^i with the member NLL plus lambda times the method's
extra term, and carries its memory into the next stage; which term, memory and filter a method
uses is its entry in :mod:`ctl_data.train.registry`, and the loops that train with them are
:mod:`ctl_data.train.fit`. The pieces the entries use:

- ``distillation_kl`` (lwf): KL(T^i || T^{i-1}) per member on d^i's own inputs (the paper's
  definition; the released code's lwf branch never computes it and degenerates to wvn).
- ``recall_consistency`` (proposed, ngr): symmetrised KL per member between T^i and T^{i-1} on
  a fresh recall batch from R^{i-1}. R^i is trained on d^i plus recalls of R^{i-1}; a method's
  recall filter (proposed: ``below_tau``, max over outputs of (s2_ale + s2_epi) under T^{i-1}
  below tau) decides which recalls are kept; without one (ngr) all are.
- ``weighted_recall_consistency`` with filter ``epistemic_weights`` (proposed-epi, this
  project's memory-free variant): every recall weighted by w = 1 / (1 + r / epi_ratio), r = max
  over outputs of s2_epi / s2_ale under T^{i-1}, in both places proposed uses recalls: T^i's
  symmetrised KL is the w-weighted mean over the recall batch, and R^i trains on d^i plus the
  recalls with weights w rescaled to mean 1 (instead of tau's 0/1 cut on the total variance):
  the recalls keep their share of both losses, redistributed towards those T^{i-1} knows.
- ``union_with_memory`` with memory ``keep_all`` (cm, ``method.cm_update``): ``union`` (paper)
  trains T^i on d^1..d^i (the kept past training sets plus d^i) with plain NLL;
  ``per_env_lambda`` (released code) trains on d^i with ``replay_per_env``: lambda x the member
  NLL on one batch of each past d^k, summed over k.
- ``replay_cluster`` with memory ``keep_novel_clusters`` (imost): member NLL on one random
  cluster of an incremental buffer per step; after the stage a batch of d^i becomes a new
  cluster only if its input Gaussian is farther than ``imost_threshold`` (symmetrised KL,
  0.5 KL(a||b) + 0.5 KL(b||a), summed over input dims) from every stored cluster.
- no term and no memory (wvn): fast adaptation.

Each term takes the members' batches of S seeds (seed major, S*M members) and returns the term
per member; each seed draws from its own generator.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ctl_data.train.config import TrainConfig
from ctl_data.train.ensemble import (
    VectorEnsemble,
    gaussian_kl,
    gaussian_nll,
    kl_per_member,
    symmetrised_kl,
)
from ctl_data.train.recall import RecallBatch, RecallStack, VelocitySampler, recall, tau_filter


@dataclass
class StageTensors:
    """d^i in z-scored units: inputs x = [phi, v], targets y (the same for every seed)."""

    train_x: Tensor
    train_y: Tensor
    val_x: Tensor
    val_y: Tensor
    phi_dim: int


@dataclass
class Previous:
    """What stage i may use from stage i-1, for S seeds: the frozen models stacked (T^{i-1} as
    S*M members seed major, R^{i-1} as a stack of S) and each seed's kept memory."""

    ensemble: VectorEnsemble | None = None
    recall: RecallStack | None = None
    memory: list[dict[str, Tensor]] = field(default_factory=list)


@dataclass
class StageContext:
    """What a method's extra loss term may read in a continual stage (i > 1), for S seeds:
    ``model`` and ``teacher`` are seed-major stacks of S*M members, ``generators`` the seeds'
    training streams (one each)."""

    model: VectorEnsemble
    teacher: VectorEnsemble
    prev: Previous
    data: StageTensors
    cfg: TrainConfig
    sampler: VelocitySampler | None
    generators: Sequence[torch.Generator | None] = ()

    @property
    def members(self) -> int:
        """M, members per seed."""
        return self.model.members // max(len(self.generators), 1)


# ---------------------------------------------------------------- memory kept between stages

def _input_gaussian(xb: Tensor) -> tuple[Tensor, Tensor]:
    return xb.mean(0), xb.var(0, unbiased=False) + 1e-6


def cluster_distance(mean_a: Tensor, var_a: Tensor, mean_b: Tensor, var_b: Tensor) -> Tensor:
    """Symmetrised KL between diagonal Gaussians, summed over dims (broadcasts over clusters)."""
    return 0.5 * (gaussian_kl(mean_a, var_a, mean_b, var_b)
                  + gaussian_kl(mean_b, var_b, mean_a, var_a)).sum(-1)


def keep_all(memory: dict[str, Tensor], data: StageTensors, cfg: TrainConfig,
             generator: torch.Generator | None = None) -> dict[str, Tensor]:
    """Complete memory: every past training set, with each row's stage number (``stage``,
    0 for the first kept set) so the released per-environment replay can tell them apart."""
    here = {"x": data.train_x.clone(), "y": data.train_y.clone()}
    if not memory:
        return {**here, "stage": torch.zeros(len(data.train_x), dtype=torch.int64)}
    stage = memory["stage"]
    nxt = int(stage.max()) + 1 if len(stage) else 0
    return {"x": torch.cat([memory["x"], here["x"]]), "y": torch.cat([memory["y"], here["y"]]),
            "stage": torch.cat([stage, torch.full((len(here["x"]),), nxt, dtype=torch.int64)])}


def keep_novel_clusters(memory: dict[str, Tensor], data: StageTensors, cfg: TrainConfig,
                        generator: torch.Generator | None = None) -> dict[str, Tensor]:
    """IMOST's buffer: batches of d^i whose input Gaussian is far from every stored cluster."""
    bs = cfg.batch_size
    xs = list(memory["x"]) if memory else []
    ys = list(memory["y"]) if memory else []
    means = list(memory["mean"]) if memory else []
    vars_ = list(memory["var"]) if memory else []
    perm = torch.randperm(len(data.train_x), generator=generator)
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


# ---------------------------------------------------------------- the methods' extra terms
# Each returns the term per member, (S*M,), for member batches xb (S*M, b, D).

def distillation_kl(ctx: StageContext, xb: Tensor, mu: Tensor, s2: Tensor) -> Tensor | float:
    """KL(T^i || T^{i-1}) per member on the batch's own inputs."""
    with torch.no_grad():
        mu_t, s2_t = ctx.teacher(xb)
    return kl_per_member(mu, s2, mu_t, s2_t)


def _recall_for_step(ctx: StageContext, xb: Tensor) -> tuple[RecallBatch, Tensor, Tensor]:
    """A fresh recall batch of R^{i-1} per seed, labelled by T^{i-1}, and T^i's outputs on it
    (S*M members)."""
    assert ctx.prev.recall is not None
    assert ctx.sampler is not None
    n_recall = ctx.cfg.recall.num_recall * ctx.cfg.batch_size
    m = ctx.members
    # mode batch: each seed's v from its first member's batch
    rb = recall(ctx.prev.recall, ctx.teacher, ctx.sampler, n_recall, xb[::m, :, ctx.data.phi_dim:],
                ctx.generators)
    mu_r, s2_r = ctx.model(rb.x.repeat_interleave(m, 0))
    return rb, mu_r, s2_r


def recall_consistency(ctx: StageContext, xb: Tensor, mu: Tensor, s2: Tensor
                       ) -> Tensor | float:
    """Symmetrised KL between T^i and T^{i-1} on a fresh recall batch of R^{i-1} per seed."""
    rb, mu_r, s2_r = _recall_for_step(ctx, xb)
    return symmetrised_kl(mu_r, s2_r, rb.mu_m, rb.s2_m)


def epistemic_weights(batch: RecallBatch, cfg: TrainConfig) -> Tensor:
    """Weight (S, n) in (0, 1] of each recall by how much T^{i-1} knows it (proposed-epi):
    ``1 / (1 + r / rho)`` with r = max over outputs of s2_epi / s2_ale under T^{i-1} and rho =
    ``method.epi_ratio``. r compares the members' disagreement with the noise they predict, so
    it does not depend on an environment's noise level or on the units the targets are scaled
    in (tau thresholds s2_ale + s2_epi in d1's units); a recall whose members disagree as much
    as the noise they predict (r = rho) weighs 1/2, one they agree on ~1."""
    mom = batch.moments
    ratio = (mom.s2_epi / mom.s2_ale).max(-1).values
    return 1.0 / (1.0 + ratio / cfg.method.epi_ratio)


def weighted_recall_consistency(ctx: StageContext, xb: Tensor, mu: Tensor, s2: Tensor
                                ) -> Tensor | float:
    """proposed-epi's term: the symmetrised KL of :func:`recall_consistency` per recall,
    averaged over the recall batch with the weights of :func:`epistemic_weights` (sum w KL /
    sum w per member), so the adaptation weight lambda is spent on the recalls T^{i-1} knows
    rather than spread evenly over recalls it only extrapolates to."""
    rb, mu_r, s2_r = _recall_for_step(ctx, xb)
    w = epistemic_weights(rb, ctx.cfg).repeat_interleave(ctx.members, 0)
    per_recall = 0.5 * (gaussian_kl(mu_r, s2_r, rb.mu_m, rb.s2_m)
                        + gaussian_kl(rb.mu_m, rb.s2_m, mu_r, s2_r)).sum(-1)
    return (w * per_recall).sum(-1) / w.sum(-1)


def union_with_memory(prev: Previous, data: StageTensors, cfg: TrainConfig
                      ) -> tuple[Tensor, Tensor]:
    """cm's training set: d^1..d^i (kept memory + d^i) when ``cm_update`` is ``union`` (paper),
    else d^i alone (the released per-environment replay adds the past as a term)."""
    # every seed keeps the same past training sets: seed 0's stand for all
    mem = prev.memory[0] if prev.memory else {}
    mem_x, mem_y = mem.get("x"), mem.get("y")
    if cfg.method.cm_update != "union" or mem_x is None or mem_y is None:
        return data.train_x, data.train_y
    return torch.cat([mem_x, data.train_x]), torch.cat([mem_y, data.train_y])


def replay_per_env(ctx: StageContext, xb: Tensor, mu: Tensor, s2: Tensor) -> Tensor | float:
    """``per_env_lambda`` (released code): per member, the NLL on one random batch of each past
    d^k, summed over k, each seed drawing from its own memory with its own generator. Nothing
    under ``union`` (the past is in the training set)."""
    mems = ctx.prev.memory
    if ctx.cfg.method.cm_update == "union" or not mems or "x" not in mems[0]:
        return 0.0
    m, bs = ctx.members, ctx.cfg.batch_size
    stages = [mem["stage"] for mem in mems]
    total: Tensor | float = 0.0
    for k in torch.unique(stages[0]).tolist():
        xs, ys = [], []
        for mem, stage, g in zip(mems, stages, ctx.generators, strict=True):
            rows = torch.nonzero(stage == k).squeeze(1)
            idx = rows[torch.randint(len(rows), (m, bs), generator=g)]
            xs.append(mem["x"][idx])
            ys.append(mem["y"][idx])
        mu_c, s2_c = ctx.model(torch.cat(xs))
        total = total + gaussian_nll(mu_c, s2_c, torch.cat(ys))
    return total


def replay_cluster(ctx: StageContext, xb: Tensor, mu: Tensor, s2: Tensor) -> Tensor | float:
    """Member NLL on one random kept cluster per seed (the same for the seed's members)."""
    mems = ctx.prev.memory
    if not mems or "x" not in mems[0]:
        return 0.0
    m = ctx.members
    xs, ys = [], []
    for mem, g in zip(mems, ctx.generators, strict=True):
        c = int(torch.randint(len(mem["x"]), (), generator=g))
        xs.append(mem["x"][c].expand(m, -1, -1))
        ys.append(mem["y"][c].expand(m, -1, -1))
    mu_c, s2_c = ctx.model(torch.cat(xs))
    return gaussian_nll(mu_c, s2_c, torch.cat(ys))


def below_tau(batch: RecallBatch, cfg: TrainConfig) -> Tensor:
    """Keep recalls whose predictive variance under T^{i-1} is below tau (proposed): (S, n)."""
    return tau_filter(batch, cfg.method.tau)
