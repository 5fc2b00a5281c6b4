"""Adam over one flat buffer: the update of ``torch.optim.Adam(foreach=True)`` (no weight decay,
no amsgrad) bit for bit, in a dozen operators a step instead of a dozen per parameter.

On this CPU ``foreach`` Adam runs each of its ``_foreach_*`` operators as one operator per
parameter, and reads each parameter's step count back with ``.item()``; a stage-2 step of
proposed spent about a third of its operators there (bench/results/profile.json). Here the
parameters become views into one flat tensor, their gradients are gathered into one flat tensor
per step, and the same element-wise operators (lerp, mul, addcmul, sqrt, div, add, addcdiv with
the same Python scalars) run once on the flat tensors. These operators give an element the same
bits wherever it sits in its tensor (the property the seeds' bit-identity already rests on:
tests/train/test_seeds.py); ``fused=True`` does not (its vector loop and scalar tail round
differently), so a seed's numbers would depend on the seeds stacked beside it.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn


class FlatAdam:
    """Adam (Kingma & Ba; torch's defaults betas (0.9, 0.999), eps 1e-8) over ``params``."""

    def __init__(self, params: Iterable[nn.Parameter], lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        self.params = list(params)
        self.lr, self.betas, self.eps = lr, betas, eps
        self.sizes = [p.numel() for p in self.params]
        with torch.no_grad():
            flat = torch.cat([p.detach().reshape(-1) for p in self.params])
            offset = 0
            for p, n in zip(self.params, self.sizes, strict=True):
                p.data = flat[offset:offset + n].view_as(p)
                offset += n
        self.flat = flat
        self.exp_avg = torch.zeros_like(flat)
        self.exp_avg_sq = torch.zeros_like(flat)
        self.steps = 0

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        """One update of every parameter (a parameter without a gradient counts as zero)."""
        grad = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1)
                          for p in self.params])
        beta1, beta2 = self.betas
        self.steps += 1
        # the operators and scalars of torch.optim.adam._multi_tensor_adam, in its order
        self.exp_avg.lerp_(grad, 1 - beta1)
        self.exp_avg_sq.mul_(beta2)
        self.exp_avg_sq.addcmul_(grad, grad, value=1 - beta2)
        bias_correction1 = 1 - beta1 ** float(self.steps)
        bias_correction2 = 1 - beta2 ** float(self.steps)
        step_size = (self.lr / bias_correction1) * -1
        denom = torch.sqrt(self.exp_avg_sq)
        denom.div_(bias_correction2 ** 0.5)
        denom.add_(self.eps)
        self.flat.addcdiv_(self.exp_avg, denom, value=step_size)
