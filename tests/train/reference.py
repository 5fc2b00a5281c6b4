"""Reference implementations the tests and the training benchmark compare the package with: one
ensemble member as an ordinary ``nn.Module`` (:class:`GaussianMLP`) and an ensemble as a Python
list of them (:class:`LoopEnsemble`, one optimiser each when trained), against which
:class:`ctl_data.train.ensemble.VectorEnsemble` (batched weights, one ``baddbmm`` per layer)
must give the same numbers."""

from __future__ import annotations

import itertools

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from ctl_data.train.ensemble import VectorEnsemble, softplus


class GaussianMLP(nn.Module):
    """One member as an ordinary module (the reference implementation)."""

    def __init__(self, in_dim: int, out_dim: int, hidden: list[int],
                 negative_slope: float = 0.01, min_variance: float = 1e-5) -> None:
        super().__init__()
        dims = [in_dim, *hidden]
        pairs = itertools.pairwise(dims)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in pairs)
        self.mu = nn.Linear(dims[-1], out_dim)
        self.var = nn.Linear(dims[-1], out_dim)
        self.negative_slope, self.min_variance = negative_slope, min_variance

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        h = x
        for lin in self.layers:
            h = F.leaky_relu(lin(h), self.negative_slope)
        return self.mu(h), softplus(self.var(h)) + self.min_variance


def member(ens: VectorEnsemble, m: int) -> GaussianMLP:
    """Member ``m`` of ``ens`` as a stand-alone module with a copy of its weights."""
    net = GaussianMLP(ens.in_dim, ens.out_dim, ens.hidden, ens.negative_slope, ens.min_variance)
    with torch.no_grad():
        for lin, w, b in zip(net.layers, ens.weights, ens.biases, strict=True):
            assert isinstance(lin, nn.Linear)
            lin.weight.copy_(w[m].T)
            lin.bias.copy_(b[m, 0])
        net.mu.weight.copy_(ens.w_mu[m].T)
        net.mu.bias.copy_(ens.b_mu[m, 0])
        net.var.weight.copy_(ens.w_var[m].T)
        net.var.bias.copy_(ens.b_var[m, 0])
    return net


class LoopEnsemble(nn.Module):
    """Reference: a Python list of M :class:`GaussianMLP` (one optimiser each when trained)."""

    def __init__(self, members: list[GaussianMLP]) -> None:
        super().__init__()
        self.nets = nn.ModuleList(members)

    @classmethod
    def from_vectorised(cls, ens: VectorEnsemble) -> LoopEnsemble:
        return cls([member(ens, m) for m in range(ens.members)])

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        outs = [net(x if x.dim() == 2 else x[m]) for m, net in enumerate(self.nets)]
        return torch.stack([o[0] for o in outs]), torch.stack([o[1] for o in outs])
