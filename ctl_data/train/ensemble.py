"""Probabilistic ensemble T (method.md section 4): M Gaussian MLPs as one vectorised module.

Every weight has a leading member axis M and a layer is one ``torch.baddbmm`` over all members, so
one forward/backward/Adam step trains all M members. Because the loss is the *sum* of the member
losses and Adam is element-wise, this is exactly M independent models with M independent Adam
optimisers (same maths as ``LoopEnsemble`` of ``tests/train/reference.py``, the reference the
benchmark and tests compare with).
Members differ by their initialisation (independent draws per member) and by their batch order
(one permutation per member, :func:`member_batches`).

Seeds are a batch dimension too: S seeds x M members are one VectorEnsemble of S*M members, seed
major (:func:`stack_ensembles`, :meth:`VectorEnsemble.slice`), each seed drawing its init and
batch order from its own ``torch.Generator``; :func:`seed_moments` takes moments per seed.

All tensors are in z-scored units (constants fixed at stage 1, :class:`Normaliser`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

LOG_2PI = math.log(2.0 * math.pi)


class VectorEnsemble(nn.Module):
    """M MLPs ``[in] -> hidden... -> (mu, s2)`` with batched weights ``(M, fan_in, fan_out)``."""

    def __init__(self, in_dim: int, out_dim: int, hidden: list[int], members: int = 5,
                 negative_slope: float = 0.01, min_variance: float = 1e-5,
                 generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.in_dim, self.out_dim, self.members = in_dim, out_dim, members
        self.hidden = list(hidden)
        self.negative_slope, self.min_variance = negative_slope, min_variance
        dims = [in_dim, *hidden]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in itertools.pairwise(dims):
            w, bias = _member_init(members, a, b, generator)
            self.weights.append(w)
            self.biases.append(bias)
        self.w_mu, self.b_mu = _member_init(members, dims[-1], out_dim, generator)
        self.w_var, self.b_var = _member_init(members, dims[-1], out_dim, generator)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``x`` (B, D) shared by all members, or (M, B, D) one batch per member.

        Returns per-member ``mu, s2`` of shape (M, B, out)."""
        h = x.unsqueeze(0).expand(self.members, -1, -1) if x.dim() == 2 else x
        for w, b in zip(self.weights, self.biases, strict=False):
            h = F.leaky_relu(torch.baddbmm(b, h, w), self.negative_slope)
        mu = torch.baddbmm(self.b_mu, h, self.w_mu)
        s2 = softplus(torch.baddbmm(self.b_var, h, self.w_var)) + self.min_variance
        return mu, s2

    def n_bytes(self) -> int:
        return sum(p.numel() * p.element_size() for p in self.parameters())

    def slice(self, start: int, count: int) -> VectorEnsemble:
        """Members ``start .. start + count - 1`` as an ensemble of their own (weights copied):
        one seed's M members of a seed-major stack."""
        out = VectorEnsemble(self.in_dim, self.out_dim, self.hidden, count, self.negative_slope,
                             self.min_variance)
        with torch.no_grad():
            for mine, theirs in zip(out.parameters(), self.parameters(), strict=True):
                mine.copy_(theirs[start:start + count])
        return out


def softplus(z: Tensor) -> Tensor:
    """log(1 + e^z), element by element, with a value that does not depend on where the element
    sits in its tensor.

    ``F.softplus``'s CPU kernel computes the last ``numel % 32`` elements on a scalar path that
    rounds differently from its vector loop, so a seed's variances depended on how many seeds
    were stacked beside it (docs/train.md, "Where equality fails"). relu, abs, exp and log1p
    give the same bits on every position. Differs from ``F.softplus`` by at most a few ulp; its
    gradient at exactly z = 0 is 0 (relu's and abs's subgradients) instead of 1/2."""
    return torch.relu(z) + torch.log1p(torch.exp(-z.abs()))


def stack_ensembles(models: Sequence[VectorEnsemble]) -> VectorEnsemble:
    """One ensemble of all the members of ``models``, in order (seed major): the weights of each
    are copied into rows of the stack, so its member ``s * M + m`` is member m of models[s]."""
    first = models[0]
    out = VectorEnsemble(first.in_dim, first.out_dim, first.hidden,
                         sum(m.members for m in models), first.negative_slope, first.min_variance)
    with torch.no_grad():
        for mine, *theirs in zip(out.parameters(), *(m.parameters() for m in models),
                                 strict=True):
            mine.copy_(torch.cat([t.detach() for t in theirs]))
    return out


def _member_init(members: int, fan_in: int, fan_out: int,
                 generator: torch.Generator | None = None) -> tuple[nn.Parameter, nn.Parameter]:
    """nn.Linear's default init, drawn independently for every member."""
    bound = 1.0 / math.sqrt(fan_in)
    w = torch.empty(members, fan_in, fan_out).uniform_(-bound, bound, generator=generator)
    b = torch.empty(members, 1, fan_out).uniform_(-bound, bound, generator=generator)
    return nn.Parameter(w), nn.Parameter(b)


# ---------------------------------------------------------------- losses and moments

def gaussian_nll(mu: Tensor, s2: Tensor, y: Tensor) -> Tensor:
    """0.5 (log 2 pi s2 + (y - mu)^2 / s2), mean over samples and outputs (last two axes).

    For per-member inputs (M, B, O) the result has shape (M,)."""
    return (0.5 * (LOG_2PI + torch.log(s2) + (y - mu) ** 2 / s2)).mean(dim=(-2, -1))


def gaussian_kl(mu_p: Tensor, s2_p: Tensor, mu_q: Tensor, s2_q: Tensor) -> Tensor:
    """Element-wise KL(N(mu_p, s2_p) || N(mu_q, s2_q)) of diagonal Gaussians."""
    return 0.5 * (torch.log(s2_q / s2_p) + (s2_p + (mu_p - mu_q) ** 2) / s2_q - 1.0)


def kl_per_member(mu_p: Tensor, s2_p: Tensor, mu_q: Tensor, s2_q: Tensor) -> Tensor:
    """KL(p || q) summed over outputs, mean over samples: shape (M,) for (M, B, O) inputs."""
    return gaussian_kl(mu_p, s2_p, mu_q, s2_q).sum(-1).mean(-1)


def symmetrised_kl(mu_p: Tensor, s2_p: Tensor, mu_q: Tensor, s2_q: Tensor) -> Tensor:
    """0.5 KL(p||q) + 0.5 KL(q||p), summed over outputs, mean over samples.

    The paper calls this term Jensen-Shannon; it is the symmetrised KL (method.md section 6)."""
    return 0.5 * (kl_per_member(mu_p, s2_p, mu_q, s2_q) + kl_per_member(mu_q, s2_q, mu_p, s2_p))


@dataclass
class Moments:
    """Ensemble prediction: mu = mean_m mu_m, s2_ale = mean_m s2_m, s2_epi = var_m mu_m."""

    mu: Tensor
    s2_ale: Tensor
    s2_epi: Tensor

    @property
    def s2(self) -> Tensor:
        return self.s2_ale + self.s2_epi


def ensemble_moments(mu_m: Tensor, s2_m: Tensor) -> Moments:
    """Moments over the member axis 0. s2_epi is the *population* variance (divide by M), as
    the paper's 1/M sum; not the unbiased 1/(M-1) estimate."""
    mu = mu_m.mean(0)
    return Moments(mu=mu, s2_ale=s2_m.mean(0), s2_epi=((mu_m - mu) ** 2).mean(0))


def seed_moments(mu_m: Tensor, s2_m: Tensor, seeds: int) -> Moments:
    """Moments per seed of a seed-major stack: (S*M, B, O) -> mu, s2_ale, s2_epi of (S, B, O),
    each seed over its own M members (as :func:`ensemble_moments`)."""
    sm, b, o = mu_m.shape
    mu_g, s2_g = mu_m.reshape(seeds, sm // seeds, b, o), s2_m.reshape(seeds, sm // seeds, b, o)
    mu = mu_g.mean(1)
    return Moments(mu=mu, s2_ale=s2_g.mean(1), s2_epi=((mu_g - mu.unsqueeze(1)) ** 2).mean(1))


@torch.no_grad()
def predict_seeds(model: VectorEnsemble, x: Tensor, seeds: int, chunk: int = 65536) -> Moments:
    """Per-seed ensemble moments (S, N, O) of a seed-major stack over shared inputs ``x``."""
    parts = []
    for i in range(0, len(x), chunk):
        mu_m, s2_m = model(x[i:i + chunk])
        parts.append(seed_moments(mu_m, s2_m, seeds))
    return Moments(torch.cat([p.mu for p in parts], 1), torch.cat([p.s2_ale for p in parts], 1),
                   torch.cat([p.s2_epi for p in parts], 1))


def ensemble_nll(mom: Moments, y: Tensor) -> Tensor:
    """Ensemble NLL, s2 = s2_ale + s2_epi, mean over samples and outputs (method.md section 7)."""
    return gaussian_nll(mom.mu, mom.s2, y)


@torch.no_grad()
def predict(model: VectorEnsemble, x: Tensor, chunk: int = 65536) -> Moments:
    """Ensemble moments over ``x`` (N, D), in chunks to bound memory."""
    parts = [ensemble_moments(*model(x[i:i + chunk])) for i in range(0, len(x), chunk)]
    if not parts:
        empty = torch.empty(0, model.out_dim)
        return Moments(empty, empty, empty)
    return Moments(torch.cat([p.mu for p in parts]), torch.cat([p.s2_ale for p in parts]),
                   torch.cat([p.s2_epi for p in parts]))


def member_batches(n: int, members: int, batch_size: int,
                   generator: torch.Generator | Sequence[torch.Generator | None] | None = None
                   ) -> Iterator[Tensor]:
    """Index batches (M, b): each member its own permutation of range(n) per epoch.

    With a list of generators (one per seed), (S*M, b), seed major: seed s's M permutations
    are drawn from its own generator, so they do not depend on the other seeds."""
    gens = list(generator) if isinstance(generator, Sequence) else [generator]
    perms = torch.cat([torch.stack([torch.randperm(n, generator=g) for _ in range(members)])
                       for g in gens])
    for s in range(0, n, batch_size):
        yield perms[:, s:s + batch_size]


# ---------------------------------------------------------------- normalisation

@dataclass
class Normaliser:
    """z-score constants of inputs x = [phi, v] and targets y, fixed at stage 1 from d1."""

    x_mean: np.ndarray
    x_std: np.ndarray
    y_mean: np.ndarray
    y_std: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray, y: np.ndarray) -> Normaliser:
        def std(a: np.ndarray) -> np.ndarray:
            s = a.std(0)
            return np.where(s > 1e-8, s, 1.0).astype(np.float32)  # constant columns stay put
        return cls(x.mean(0).astype(np.float32), std(x), y.mean(0).astype(np.float32), std(y))

    def x(self, x: np.ndarray) -> Tensor:
        return torch.from_numpy(((x - self.x_mean) / self.x_std).astype(np.float32))

    def y(self, y: np.ndarray) -> Tensor:
        return torch.from_numpy(((y - self.y_mean) / self.y_std).astype(np.float32))

    def to_dict(self) -> dict[str, list[float]]:
        return {k: [float(v) for v in getattr(self, k)]
                for k in ("x_mean", "x_std", "y_mean", "y_std")}

    @classmethod
    def from_dict(cls, d: dict[str, list[float]]) -> Normaliser:
        return cls(*(np.asarray(d[k], dtype=np.float32)
                     for k in ("x_mean", "x_std", "y_mean", "y_std")))
