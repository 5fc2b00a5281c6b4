"""Generative recall model R (method.md section 5): a conditional VAE over terrain features
given velocity.

Encoder q(z | phi, v), decoder p(phi | v, z). Recall: sample v^r (uniform in the robot's velocity
limits, the paper; or the current batch's v repeated ``num_recall`` times, the released code),
z ~ N(0, I), decode phi^r, and label with the previous ensemble T^{i-1}: per member
xi^r_m ~ N(mu_m, s2_m). Everything is in the z-scored units of stage 1.

Training runs on :class:`RecallStack`, S CVAEs (one per seed) with batched weights, each seed
drawing its noise from its own generator; a checkpoint stores one seed's :class:`RecallCVAE`
(plain ``nn.Linear`` layers). A batch may carry per-sample weights 0/1 (recalls the filter
removed are weighted 0), so seeds that keep different numbers of recalls stay one tensor; the
losses below are then over the kept samples only, B their count.

Losses (``recall.loss``), all with KL(q || N(0, I)) summed over z and averaged over the batch:

- ``infovae`` (this project's variant): squared error summed over phi's features, mean over the
  batch, + kl_weight x KL + an RBF-kernel MMD between the posterior samples z and prior samples,
  the kernel *sums* weighted mmd_weight / (B (B-1)) (kernel exp(-|a-b|^2 / (2 latent))).
- ``released`` (the released code exactly): ``F.mse_loss`` (mean over features and samples) + KL
  + 99 / (B (B-1)) x MMD of the kernel *means*, kernel exp(-mean((a-b)^2) / (2 latent)). The
  MMD term is negligible and the reconstruction weight is 1/16 of the summed one, so the
  decoder can collapse to E[phi | v].
- ``elbo``: squared error summed over phi's features + kl_weight x KL (a plain ELBO with unit
  Gaussian decoder variance, up to constants).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ctl_data.train.config import RecallConfig
from ctl_data.train.ensemble import Moments, VectorEnsemble, _member_init, seed_moments
from ctl_data.train.twosample import mmd_permutation_test

#: The recall spread (recalled phi std / real phi std) counted as "as varied as the data".
SPREAD_RANGE = (0.7, 1.5)


def _mlp(dims: list[int], slope: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(dims)):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2:
            layers.append(nn.LeakyReLU(slope))
    return nn.Sequential(*layers)


class RecallCVAE(nn.Module):
    """CVAE with encoder [phi, v] -> hidden -> (mu_z, logvar_z), decoder [v, z] -> hidden -> phi.

    One seed's model as a checkpoint stores it; trained inside a :class:`RecallStack`."""

    def __init__(self, phi_dim: int, v_dim: int, hidden: list[int], latent: int = 6,
                 negative_slope: float = 0.01) -> None:
        super().__init__()
        self.phi_dim, self.v_dim, self.latent = phi_dim, v_dim, latent
        self.hidden, self.negative_slope = list(hidden), negative_slope
        self.encoder = _mlp([phi_dim + v_dim, *hidden, 2 * latent], negative_slope)
        self.decoder = _mlp([v_dim + latent, *hidden, phi_dim], negative_slope)

    def encode(self, phi: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        mu, logvar = self.encoder(torch.cat([phi, v], -1)).chunk(2, -1)
        return mu, logvar.clamp(-12.0, 8.0)

    def decode(self, v: Tensor, z: Tensor) -> Tensor:
        return self.decoder(torch.cat([v, z], -1))

    def n_bytes(self) -> int:
        return sum(p.numel() * p.element_size() for p in self.parameters())


def _linears(seq: nn.Sequential) -> list[nn.Linear]:
    return [m for m in seq if isinstance(m, nn.Linear)]


class RecallStack(nn.Module):
    """S recall CVAEs with batched weights ``(S, fan_in, fan_out)``; inputs ``(S, N, D)``."""

    def __init__(self, seeds: int, phi_dim: int, v_dim: int, hidden: list[int], latent: int = 6,
                 negative_slope: float = 0.01,
                 generators: Sequence[torch.Generator | None] | None = None) -> None:
        super().__init__()
        self.seeds, self.phi_dim, self.v_dim, self.latent = seeds, phi_dim, v_dim, latent
        self.hidden, self.negative_slope = list(hidden), negative_slope
        gens: list[torch.Generator | None] = list(generators) if generators is not None \
            else [None] * seeds
        self.enc_w, self.enc_b = self._layers([phi_dim + v_dim, *hidden, 2 * latent], gens)
        self.dec_w, self.dec_b = self._layers([v_dim + latent, *hidden, phi_dim], gens)

    @staticmethod
    def _layers(dims: list[int], gens: list[torch.Generator | None]
                ) -> tuple[nn.ParameterList, nn.ParameterList]:
        ws, bs = nn.ParameterList(), nn.ParameterList()
        for a, b in itertools.pairwise(dims):
            # nn.Linear's default init, each seed from its own generator
            drawn = [_member_init(1, a, b, g) for g in gens]
            ws.append(nn.Parameter(torch.cat([w.data for w, _ in drawn])))
            bs.append(nn.Parameter(torch.cat([bias.data for _, bias in drawn])))
        return ws, bs

    def _run(self, ws: nn.ParameterList, bs: nn.ParameterList, h: Tensor) -> Tensor:
        last = len(ws) - 1
        for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = torch.nn.functional.leaky_relu(h, self.negative_slope)
        return h

    def encode(self, phi: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        mu, logvar = self._run(self.enc_w, self.enc_b, torch.cat([phi, v], -1)).chunk(2, -1)
        return mu, logvar.clamp(-12.0, 8.0)

    def decode(self, v: Tensor, z: Tensor) -> Tensor:
        return self._run(self.dec_w, self.dec_b, torch.cat([v, z], -1))

    @classmethod
    def from_models(cls, models: Sequence[RecallCVAE]) -> RecallStack:
        """Stack one seed's model per row (weights copied)."""
        f = models[0]
        out = cls(len(models), f.phi_dim, f.v_dim, f.hidden, f.latent, f.negative_slope)
        with torch.no_grad():
            for ws, bs, name in ((out.enc_w, out.enc_b, "encoder"),
                                 (out.dec_w, out.dec_b, "decoder")):
                per = [_linears(getattr(m, name)) for m in models]
                for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
                    w.copy_(torch.stack([lin[i].weight.T for lin in per]))
                    b.copy_(torch.stack([lin[i].bias[None] for lin in per]))
        return out

    def model(self, s: int) -> RecallCVAE:
        """Seed ``s``'s CVAE as a stand-alone module (weights copied)."""
        out = RecallCVAE(self.phi_dim, self.v_dim, self.hidden, self.latent, self.negative_slope)
        with torch.no_grad():
            for ws, bs, name in ((self.enc_w, self.enc_b, "encoder"),
                                 (self.dec_w, self.dec_b, "decoder")):
                for lin, w, b in zip(_linears(getattr(out, name)), ws, bs, strict=True):
                    lin.weight.copy_(w[s].T)
                    lin.bias.copy_(b[s, 0])
        return out


def _randn(gens: Sequence[torch.Generator | None], n: int, d: int) -> Tensor:
    """(S, n, d) standard normal draws, seed s's rows from generator s."""
    return torch.stack([torch.randn(n, d, generator=g) for g in gens])


def _kernel(a: Tensor, b: Tensor, bandwidth: float, mean_over_dims: bool) -> Tensor:
    """exp(-|x-y|^2 / bandwidth) (or the mean over dims instead of the sum) for (S, N, L)
    batches: (S, N, N); |x-y|^2 by one batched matmul."""
    d2 = (a * a).sum(-1, keepdim=True) + (b * b).sum(-1).unsqueeze(-2) \
        - 2.0 * torch.bmm(a, b.transpose(1, 2))
    d2 = d2.clamp_min(0.0)
    return torch.exp(-(d2 / a.shape[-1] if mean_over_dims else d2) / bandwidth)


def _pair_sums(k: Tensor, w: Tensor) -> Tensor:
    """sum_ij w_i w_j k_ij per seed, (S,), by batched matrix products (each seed's slice is the
    same product whichever seeds run beside it)."""
    return torch.bmm(w.unsqueeze(1), torch.bmm(k, w.unsqueeze(2)))[:, 0, 0]


#: The released code's MMD weight numerator: alpha + reg_weight - 1 with alpha 0, reg_weight 100.
RELEASED_MMD = 99.0


def recall_loss(model: RecallStack, phi: Tensor, v: Tensor, weight: Tensor, cfg: RecallConfig,
                generators: Sequence[torch.Generator | None]) -> Tensor:
    """CVAE loss of ``cfg.loss`` (module docstring) per seed, (S,), over the samples of weight 1
    of ``phi, v`` (S, N, .); the reparameterisation and prior noise come from each seed's
    generator (drawn for all N rows, so a seed's draws do not depend on its kept count).

    Networks, kernels and pair sums run batched over seeds; the sums over samples run per seed,
    so they are the same floating-point operations whichever seeds run beside it (a reduction
    over a (1, N) tensor may take another summation order than one over an (S, N) tensor)."""
    mu, logvar = model.encode(phi, v)
    n, lat = mu.shape[1], mu.shape[2]
    z = mu + _randn(generators, n, lat) * torch.exp(0.5 * logvar)
    rec = model.decode(v, z)
    w = weight
    count = w.sum(1)

    def per_seed_sum(per_sample: Tensor) -> Tensor:
        # one reduction over the sample axis: the same sums, bit for bit, as one per seed row
        # (tests/train/test_step.py)
        return (w * per_sample).sum(1)

    se = per_seed_sum(((rec - phi) ** 2).sum(-1))
    kl = per_seed_sum((0.5 * (mu**2 + logvar.exp() - 1.0 - logvar)).sum(-1)) / count
    pairs = (count * (count - 1)).clamp_min(1.0)
    bw = 2.0 * model.latent
    if cfg.loss == "released":
        prior = _randn(generators, n, lat)

        def mean_k(a: Tensor, b: Tensor) -> Tensor:
            return _pair_sums(_kernel(a, b, bw, True), w) / count**2
        mmd = mean_k(prior, prior) + mean_k(z, z) - 2.0 * mean_k(prior, z)
        return se / (count * phi.shape[-1]) + kl + \
            torch.where(count > 1, RELEASED_MMD / pairs * mmd, 0.0)
    loss = se / count + cfg.kl_weight * kl
    if cfg.loss == "infovae":
        prior = _randn(generators, n, lat)
        kzz, kpp, kzp = (_kernel(a, b, bw, False) for a, b in ((z, z), (prior, prior), (z, prior)))
        diag = per_seed_sum(kzz.diagonal(dim1=1, dim2=2) + kpp.diagonal(dim1=1, dim2=2))
        off = _pair_sums(kzz, w) + _pair_sums(kpp, w) - diag
        mmd = off - 2.0 * _pair_sums(kzp, w) * (count - 1) / count
        loss = loss + torch.where(count > 1, cfg.mmd_weight / pairs * mmd, 0.0)
    return loss


@torch.no_grad()
def recall_reconstruction(model: RecallStack | RecallCVAE, phi: Tensor, v: Tensor) -> Tensor:
    """Validation score of R: squared error of the posterior-mean reconstruction, summed over
    features, mean over rows; per seed (S,) for a stack over shared (N, .) inputs."""
    if isinstance(model, RecallStack):
        phi_s = phi.unsqueeze(0).expand(model.seeds, -1, -1)
        v_s = v.unsqueeze(0).expand(model.seeds, -1, -1)
        mu, _ = model.encode(phi_s, v_s)
        se = ((model.decode(v_s, mu) - phi_s) ** 2).sum(-1)
        return se.mean(1)  # per seed: see recall_loss
    mu, _ = model.encode(phi, v)
    return ((model.decode(v, mu) - phi) ** 2).sum(-1).mean(-1)


@torch.no_grad()
def recall_quality(model: RecallCVAE, phi: Tensor, v: Tensor,
                   generator: torch.Generator | None = None) -> dict[str, float | bool]:
    """How well R knows held-out (phi, v), in z-scored units:

    - ``reconstruction``: squared error of the posterior-mean reconstruction, summed over phi's
      features, mean over rows;
    - ``mean_reference``: the same error when predicting the rows' mean phi (the sum of the
      features' variances; 16 for d1's 16 features in d1's units): R knows nothing at this value;
    - ``spread``: std of recalled phi (decoded from these rows' v and z ~ N(0, I)) over the real
      phi's std, per feature, mean over features (1 = recalls as varied as the data);
      ``spread_ok``: spread within :data:`SPREAD_RANGE`;
    - ``mmd2``, ``mmd2_threshold``, ``mmd_p``, ``indistinguishable``: the two-sample test of
      those recalled phi against the real phi (the same rows, so the same v)
      (:func:`ctl_data.train.twosample.mmd_permutation_test`, level 0.05)."""
    model.eval()
    mean_ref = float(((phi - phi.mean(0)) ** 2).sum(-1).mean())
    z = torch.randn(len(v), model.latent, generator=generator)
    fake = model.decode(v, z)
    real_std = phi.std(0).clamp_min(1e-8)
    spread = float((fake.std(0) / real_std).mean())
    out: dict[str, float | bool] = {
        "reconstruction": float(recall_reconstruction(model, phi, v)),
        "mean_reference": mean_ref, "spread": spread,
        "spread_ok": SPREAD_RANGE[0] <= spread <= SPREAD_RANGE[1]}
    if len(phi) >= 2:
        out.update(mmd_permutation_test(fake, phi, generator))
    return out


def equal_pool(xs: Sequence[Tensor], generator: torch.Generator | None = None) -> Tensor:
    """The rows of ``xs`` pooled with the same count from each (the smallest one's), drawn
    without replacement: the environments seen, weighted alike."""
    n = min(len(x) for x in xs)
    return torch.cat([x[torch.randperm(len(x), generator=generator)[:n]] for x in xs])


@torch.no_grad()
def seen_quality(model: RecallCVAE, xs: Sequence[Tensor], p: int,
                 generator: torch.Generator | None = None) -> dict[str, float | bool]:
    """:func:`recall_quality` on the held-out (phi, v) of every environment seen, pooled by
    :func:`equal_pool` (``xs``: one z-scored (phi | v) array per environment; ``p``: phi's
    width). R^i is trained to recall d^1..d^i, not d^i alone: at a v driven in several
    environments the real phi of one environment is a part of what R^i should draw, so the
    spread and the two-sample test against d^i's rows alone penalise remembering."""
    pool = equal_pool(xs, generator)
    return recall_quality(model, pool[:, :p], pool[:, p:], generator)


@dataclass
class VelocitySampler:
    """Draws v^r in z-scored units (``mode``):

    - ``limits``: each column uniform in its limits (raw units), except a measured column beside
      its command column (``pairs``: measured index, command index, ratio low, ratio high),
      which is the command times a traction ratio uniform in (low, high), clipped to the
      measured column's limits: recalled states are always physically possible;
    - ``batch``: the current batch's v repeated ``num_recall`` times (released code);
    - ``seen``: a cell of the seen-velocity histogram (``cells`` (K, n_v) bin indices over the
      limits, ``bins`` per column, drawn with probability ``mass``; see
      :func:`ctl_data.train.data.seen_velocities`), then uniform within the cell: v^r where the
      robot drove in the past environments, every column at once."""

    low: Tensor
    high: Tensor
    mean: Tensor
    std: Tensor
    mode: str = "limits"
    num_recall: int = 3
    pairs: tuple[tuple[int, int, float, float], ...] = ()
    cells: Tensor | None = None
    mass: Tensor | None = None
    bins: int = 16

    def sample(self, n: int, v_batch: Tensor | None = None,
               generator: torch.Generator | None = None) -> Tensor:
        if self.mode == "batch" and v_batch is not None:
            return v_batch.repeat(self.num_recall, 1)
        return (self.sample_raw(n, generator) - self.mean) / self.std

    def sample_raw(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` draws in raw units (mode ``limits``, or ``seen``)."""
        if self.mode == "seen":
            if self.cells is None or self.mass is None:
                raise ValueError("recall.velocity_sampling 'seen' needs the seen-velocity "
                                 "histogram of a previous stage (velocity_limits.seen)")
            k = torch.multinomial(self.mass, n, replacement=True, generator=generator)
            u = torch.rand(n, len(self.low), generator=generator)
            return self.low + (self.cells[k] + u) * ((self.high - self.low) / self.bins)
        raw = self.low + (self.high - self.low) * torch.rand(n, len(self.low), generator=generator)
        for i, j, lo, hi in self.pairs:
            ratio = lo + (hi - lo) * torch.rand(n, generator=generator)
            raw[:, i] = (raw[:, j] * ratio).clamp(float(self.low[i]), float(self.high[i]))
        return raw

    def sample_seeds(self, n: int, v_batch: Tensor | None,
                     generators: Sequence[torch.Generator | None]) -> Tensor:
        """(S, n, n_v): :meth:`sample` for each seed (``v_batch`` (S, b, n_v) in mode
        ``batch``), seed s's draws from generator s in the order :meth:`sample` draws them;
        the arithmetic on the draws runs once for all seeds (element-wise: the same values)."""
        if self.mode == "batch" and v_batch is not None:
            return v_batch.repeat(1, self.num_recall, 1)
        if self.mode == "seen":
            if self.cells is None or self.mass is None:
                return torch.stack([self.sample(n, None, g) for g in generators])
            drawn = [(torch.multinomial(self.mass, n, replacement=True, generator=g),
                      torch.rand(n, len(self.low), generator=g)) for g in generators]
            k = torch.stack([d[0] for d in drawn])
            u = torch.stack([d[1] for d in drawn])
            raw = self.low + (self.cells[k] + u) * ((self.high - self.low) / self.bins)
            return (raw - self.mean) / self.std
        draws = [(torch.rand(n, len(self.low), generator=g),
                  [torch.rand(n, generator=g) for _ in self.pairs]) for g in generators]
        raw = self.low + (self.high - self.low) * torch.stack([d[0] for d in draws])
        for p, (i, j, lo, hi) in enumerate(self.pairs):
            ratio = lo + (hi - lo) * torch.stack([d[1][p] for d in draws])
            raw[..., i] = (raw[..., j] * ratio).clamp(float(self.low[i]), float(self.high[i]))
        return (raw - self.mean) / self.std


@dataclass
class RecallBatch:
    """Recalled inputs x^r = [phi^r, v^r] of S seeds, (S, n, D), with the previous ensemble's
    per-member Gaussians (S*M, n, O), seed major."""

    x: Tensor
    mu_m: Tensor
    s2_m: Tensor

    @property
    def moments(self) -> Moments:
        """Per-seed moments, (S, n, O)."""
        return seed_moments(self.mu_m, self.s2_m, len(self.x))

    def labels(self, generators: Sequence[torch.Generator | None]) -> Tensor:
        """xi^r_m ~ N(mu_m, s2_m), one draw per member: (S*M, n, O), seed s's members from its
        generator."""
        sm, n, o = self.mu_m.shape
        noise = torch.cat([torch.randn(sm // len(generators), n, o, generator=g)
                           for g in generators])
        return self.mu_m + noise * self.s2_m.sqrt()


@torch.no_grad()
def recall(model: RecallStack, teacher: VectorEnsemble, sampler: VelocitySampler, n: int,
           v_batch: Tensor | None, generators: Sequence[torch.Generator | None]) -> RecallBatch:
    """A recall batch per seed with R^{i-1} (a stack of S), labelled with T^{i-1} (a stack of
    S*M members): v^r from the sampler (``v_batch`` (S, b, .) in mode ``batch``), z ~ N(0, I),
    both from each seed's generator."""
    v = sampler.sample_seeds(n, v_batch, generators)
    z = _randn(generators, v.shape[1], model.latent)
    x = torch.cat([model.decode(v, z), v], -1)
    members = teacher.members // len(generators)
    mu_m, s2_m = teacher(x.repeat_interleave(members, 0))
    return RecallBatch(x=x, mu_m=mu_m, s2_m=s2_m)


def tau_filter(batch: RecallBatch, tau: float) -> Tensor:
    """Mask (S, n) of recalled samples with max over outputs of (s2_ale + s2_epi) < tau."""
    return batch.moments.s2.max(-1).values < tau
