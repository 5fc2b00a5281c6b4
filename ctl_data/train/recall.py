"""Generative recall model R (method.md section 5): a conditional VAE over terrain features
given velocity.

Encoder q(z | phi, v), decoder p(phi | v, z). Recall: sample v^r (uniform in the robot's velocity
limits, the paper; or the current batch's v repeated ``num_recall`` times, the released code),
z ~ N(0, I), decode phi^r, and label with the previous ensemble T^{i-1}: per member
xi^r_m ~ N(mu_m, s2_m). Everything is in the z-scored units of stage 1.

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
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ctl_data.train.config import RecallConfig
from ctl_data.train.ensemble import Moments, VectorEnsemble, ensemble_moments


def _mlp(dims: list[int], slope: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(dims)):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2:
            layers.append(nn.LeakyReLU(slope))
    return nn.Sequential(*layers)


class RecallCVAE(nn.Module):
    """CVAE with encoder [phi, v] -> hidden -> (mu_z, logvar_z), decoder [v, z] -> hidden -> phi."""

    def __init__(self, phi_dim: int, v_dim: int, hidden: list[int], latent: int = 6,
                 negative_slope: float = 0.01) -> None:
        super().__init__()
        self.phi_dim, self.v_dim, self.latent = phi_dim, v_dim, latent
        self.encoder = _mlp([phi_dim + v_dim, *hidden, 2 * latent], negative_slope)
        self.decoder = _mlp([v_dim + latent, *hidden, phi_dim], negative_slope)

    def encode(self, phi: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        mu, logvar = self.encoder(torch.cat([phi, v], -1)).chunk(2, -1)
        return mu, logvar.clamp(-12.0, 8.0)

    def decode(self, v: Tensor, z: Tensor) -> Tensor:
        return self.decoder(torch.cat([v, z], -1))

    def forward(self, phi: Tensor, v: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        mu, logvar = self.encode(phi, v)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        return self.decode(v, z), z, mu, logvar

    def n_bytes(self) -> int:
        return sum(p.numel() * p.element_size() for p in self.parameters())


def rbf_mmd_sum(a: Tensor, b: Tensor, bandwidth: float) -> Tensor:
    """sum k(a,a) + sum k(b,b) - 2 sum k(a,b) with k = exp(-|x-y|^2 / bandwidth), off-diagonal
    terms only in the two self sums."""
    def k(x: Tensor, y: Tensor) -> Tensor:  # |x-y|^2 by one matmul: cheaper than cdist
        d2 = (x * x).sum(-1, keepdim=True) + (y * y).sum(-1) - 2.0 * x @ y.T
        return torch.exp(-d2.clamp_min(0.0) / bandwidth)
    kaa, kbb = k(a, a), k(b, b)
    off = kaa.sum() - kaa.diagonal().sum() + kbb.sum() - kbb.diagonal().sum()
    return off - 2.0 * k(a, b).sum() * (len(a) - 1) / len(a)


def rbf_mmd_means(a: Tensor, b: Tensor, bandwidth: float) -> Tensor:
    """mean k(a,a) + mean k(b,b) - 2 mean k(a,b), k = exp(-mean over dims (x-y)^2 / bandwidth),
    diagonals included (the released code's ``compute_mmd``)."""
    def k(x: Tensor, y: Tensor) -> Tensor:
        return torch.exp(-((x.unsqueeze(-2) - y.unsqueeze(-3)) ** 2).mean(-1) / bandwidth)
    return k(a, a).mean((-2, -1)) + k(b, b).mean((-2, -1)) - 2.0 * k(a, b).mean((-2, -1))


#: The released code's MMD weight numerator: alpha + reg_weight - 1 with alpha 0, reg_weight 100.
RELEASED_MMD = 99.0


def recall_loss(model: RecallCVAE, phi: Tensor, v: Tensor, cfg: RecallConfig) -> Tensor:
    """CVAE loss of ``cfg.loss`` (module docstring), mean over the batch."""
    rec, z, mu, logvar = model(phi, v)
    kl = (0.5 * (mu**2 + logvar.exp() - 1.0 - logvar)).sum(-1).mean()
    b = len(z)
    if cfg.loss == "released":
        loss = ((rec - phi) ** 2).mean() + kl
        if b > 1:
            prior = torch.randn_like(z)
            loss = loss + RELEASED_MMD / (b * (b - 1)) * rbf_mmd_means(prior, z,
                                                                       2.0 * model.latent)
        return loss
    loss = ((rec - phi) ** 2).sum(-1).mean() + cfg.kl_weight * kl
    if cfg.loss == "infovae" and b > 1:
        prior = torch.randn_like(z)
        loss = loss + cfg.mmd_weight / (b * (b - 1)) * rbf_mmd_sum(z, prior, 2.0 * model.latent)
    return loss


@torch.no_grad()
def recall_reconstruction(model: RecallCVAE, phi: Tensor, v: Tensor) -> float:
    """Validation score of R: squared error of the posterior-mean reconstruction."""
    mu, _ = model.encode(phi, v)
    return float(((model.decode(v, mu) - phi) ** 2).sum(-1).mean())


@torch.no_grad()
def recall_quality(model: RecallCVAE, phi: Tensor, v: Tensor,
                   generator: torch.Generator | None = None) -> dict[str, float]:
    """How well R knows held-out (phi, v), in z-scored units:

    - ``reconstruction``: squared error of the posterior-mean reconstruction, summed over phi's
      features, mean over rows;
    - ``mean_reference``: the same error when predicting the rows' mean phi (the sum of the
      features' variances; 16 for d1's 16 features in d1's units): R knows nothing at this value;
    - ``spread``: std of recalled phi (decoded from these rows' v and z ~ N(0, I)) over the real
      phi's std, per feature, mean over features (1 = recalls as varied as the data)."""
    model.eval()
    mean_ref = float(((phi - phi.mean(0)) ** 2).sum(-1).mean())
    z = torch.randn(len(v), model.latent, generator=generator)
    fake = model.decode(v, z)
    real_std = phi.std(0).clamp_min(1e-8)
    return {"reconstruction": recall_reconstruction(model, phi, v), "mean_reference": mean_ref,
            "spread": float((fake.std(0) / real_std).mean())}


@dataclass
class VelocitySampler:
    """Draws v^r in z-scored units (``mode``):

    - ``limits``: each column uniform in its limits (raw units), except a measured column beside
      its command column (``pairs``: measured index, command index, ratio low, ratio high),
      which is the command times a traction ratio uniform in (low, high), clipped to the
      measured column's limits: recalled states are always physically possible;
    - ``batch``: the current batch's v repeated ``num_recall`` times (released code)."""

    low: Tensor
    high: Tensor
    mean: Tensor
    std: Tensor
    mode: str = "limits"
    num_recall: int = 3
    pairs: tuple[tuple[int, int, float, float], ...] = ()

    def sample(self, n: int, v_batch: Tensor | None = None,
               generator: torch.Generator | None = None) -> Tensor:
        if self.mode == "batch" and v_batch is not None:
            return v_batch.repeat(self.num_recall, 1)
        return (self.sample_raw(n, generator) - self.mean) / self.std

    def sample_raw(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` draws in raw units (mode ``limits``)."""
        raw = self.low + (self.high - self.low) * torch.rand(n, len(self.low), generator=generator)
        for i, j, lo, hi in self.pairs:
            ratio = lo + (hi - lo) * torch.rand(n, generator=generator)
            raw[:, i] = (raw[:, j] * ratio).clamp(float(self.low[i]), float(self.high[i]))
        return raw


@dataclass
class RecallBatch:
    """Recalled inputs x^r = [phi^r, v^r] with the previous ensemble's per-member Gaussians."""

    x: Tensor
    mu_m: Tensor
    s2_m: Tensor

    @property
    def moments(self) -> Moments:
        return ensemble_moments(self.mu_m, self.s2_m)

    def labels(self) -> Tensor:
        """xi^r_m ~ N(mu_m, s2_m), one draw per member: (M, B, O)."""
        return self.mu_m + torch.randn_like(self.mu_m) * self.s2_m.sqrt()


@torch.no_grad()
def recall(model: RecallCVAE, teacher: VectorEnsemble, sampler: VelocitySampler, n: int,
           v_batch: Tensor | None = None) -> RecallBatch:
    """Generate a recall batch with R^{i-1} and label it with T^{i-1}."""
    v = sampler.sample(n, v_batch)
    z = torch.randn(len(v), model.latent)
    x = torch.cat([model.decode(v, z), v], -1)
    mu_m, s2_m = teacher(x)
    return RecallBatch(x=x, mu_m=mu_m, s2_m=s2_m)


def tau_filter(batch: RecallBatch, tau: float) -> Tensor:
    """Mask of recalled samples with max over outputs of (s2_ale + s2_epi) < tau."""
    return batch.moments.s2.max(-1).values < tau


def phi_part(x: Tensor, phi_dim: int) -> tuple[Tensor, Tensor]:
    return x[:, :phi_dim], x[:, phi_dim:]

