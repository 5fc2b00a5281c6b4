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
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from ctl_data.train.config import BudgetConfig, TrainConfig
from ctl_data.train.ensemble import (
    VectorEnsemble,
    gaussian_kl,
    gaussian_nll,
    kl_per_member,
    member_batches,
    predict_seeds,
    symmetrised_kl,
)
from ctl_data.train.recall import (
    RecallBatch,
    RecallCVAE,
    RecallStack,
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
    """d^i in z-scored units: inputs x = [phi, v], targets y (the same for every seed)."""

    train_x: Tensor
    train_y: Tensor
    val_x: Tensor
    val_y: Tensor
    phi_dim: int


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
class Previous:
    """What stage i may use from stage i-1, for S seeds: the frozen models stacked (T^{i-1} as
    S*M members seed major, R^{i-1} as a stack of S) and each seed's kept memory."""

    ensemble: VectorEnsemble | None = None
    recall: RecallStack | None = None
    memory: list[dict[str, Tensor]] = field(default_factory=list)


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
    """(S*M,) -> (S,): each seed's members summed by a reduction of its own."""
    return torch.stack([row.sum() for row in per_member.reshape(seeds, -1)])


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
    for epoch in range(1, budget.max_epochs + 1):
        losses = epoch_fn(list(active))
        for s in range(seeds):
            if active[s]:
                train_losses[s].append(losses[s])
                epochs[s] = epoch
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
        if not any(active):
            break
    for s in range(seeds):
        rows = final[s]
        if rows is None and budget.restore_best:
            rows = best_rows[s]
        if rows is not None:
            _load_seed_rows(model, s, seeds, rows)
    return [FitResult(train_losses[s], val_losses[s], epochs[s], best[s]) for s in range(seeds)]


def sampler_for(cfg: TrainConfig, limits: dict[str, Any], v_columns: list[str], v_mean: Tensor,
                v_std: Tensor, mode: str | None = None) -> VelocitySampler:
    """The recall sampler of a stage: ``limits`` as :func:`ctl_data.train.data.velocity_limits`
    gives (a checkpoint's meta keeps them; one without ``ratios`` samples every column
    uniformly; ``seen``, the histogram of the velocities driven before, for mode ``seen``).
    ``mode`` overrides ``recall.velocity_sampling`` (a method's own sampler)."""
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
                           v_std, mode or cfg.recall.velocity_sampling, cfg.recall.num_recall,
                           pairs, cells, mass, bins)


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


def train_traversability(model: VectorEnsemble, data: StageTensors, cfg: TrainConfig,
                         method: str | Method, prev: Previous, sampler: VelocitySampler | None,
                         generators: Sequence[torch.Generator | None]) -> list[FitResult]:
    """Train T^i of S = len(generators) seeds (``model``: S*M members, already initialised from
    T^{i-1}) with the method's loss; one result per seed."""
    spec = method_named(method)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, foreach=True)
    lam, bs, seeds = cfg.method.lam, cfg.batch_size, len(generators)
    m = model.members // seeds
    x, y = (data.train_x, data.train_y) if spec.training_set is None else \
        spec.training_set(prev, data, cfg)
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
            xb, yb = x[idx], y[idx]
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
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, foreach=True)
    p, bs, seeds = data.phi_dim, cfg.batch_size, len(generators)
    x = data.train_x
    kept, offered = [0.0] * seeds, [0] * seeds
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
                for k in range(seeds):
                    if active[k]:
                        kept[k] += float(mask[k].sum())
                        offered[k] += mask.shape[1]
                if spec.redistribute_recalls:  # per seed, as a run of that seed alone
                    mask = torch.stack([row / row.mean() for row in mask])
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
        for k, res in enumerate(results):
            res.extra["recall_kept_fraction"] = kept[k] / max(offered[k], 1)
    return results


# ---------------------------------------------------------------- memory kept between stages

def _input_gaussian(xb: Tensor) -> tuple[Tensor, Tensor]:
    return xb.mean(0), xb.var(0, unbiased=False) + 1e-6


def cluster_distance(mean_a: Tensor, var_a: Tensor, mean_b: Tensor, var_b: Tensor) -> Tensor:
    """Symmetrised KL between diagonal Gaussians, summed over dims (broadcasts over clusters)."""
    return 0.5 * (gaussian_kl(mean_a, var_a, mean_b, var_b)
                  + gaussian_kl(mean_b, var_b, mean_a, var_a)).sum(-1)


def update_memory(method: str | Method, memory: dict[str, Tensor], data: StageTensors,
                  cfg: TrainConfig, generator: torch.Generator | None = None
                  ) -> dict[str, Tensor]:
    """Memory one seed's method carries into the next stage (after training on d^i)."""
    update = method_named(method).memory_update
    return {} if update is None else update(memory, data, cfg, generator)


def keep_all(memory: dict[str, Tensor], data: StageTensors, cfg: TrainConfig,
             generator: torch.Generator | None = None) -> dict[str, Tensor]:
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


def memory_bytes(ensemble: VectorEnsemble, recall_model: RecallCVAE | None,
                 memory: dict[str, Tensor]) -> dict[str, int]:
    """Bytes kept between stages: model parameters and data/buffers."""
    models = ensemble.n_bytes() + (recall_model.n_bytes() if recall_model is not None else 0)
    data = sum(t.numel() * t.element_size() for t in memory.values())
    return {"models": models, "data": data, "total": models + data}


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
    stages = [_memory_stages(mem) for mem in mems]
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


def method_named(method: str | Method) -> Method:
    # the registry imports this module for the terms above, so it is looked up at call time
    from ctl_data.train.registry import method_named as lookup

    return lookup(method)
