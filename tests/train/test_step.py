"""The step mechanics batched over seeds give the values of the per-seed code they replaced: one
reduction over an axis equals one reduction per row, and the recall sampler's draws for S seeds
are each seed's own draws."""

from __future__ import annotations

import pytest
import torch

from ctl_data.train.recall import VelocitySampler


@pytest.mark.parametrize("n", [5, 50, 128, 384, 512, 97])
@pytest.mark.parametrize("seeds", [1, 3, 10])
def test_one_reduction_over_an_axis_equals_one_per_row(n: int, seeds: int) -> None:
    x = torch.randn(seeds, n, generator=torch.Generator().manual_seed(n * 31 + seeds)) * 3.0
    per_row_sum = torch.stack([row.sum() for row in x])
    per_row_mean = torch.stack([row.mean() for row in x])
    assert torch.equal(x.sum(1), per_row_sum)
    assert torch.equal(x.mean(1), per_row_mean)
    assert torch.equal(x / x.mean(1, keepdim=True), torch.stack([r / r.mean() for r in x]))


def _sampler(mode: str) -> VelocitySampler:
    low, high = torch.tensor([-0.5, -1.0, -0.6, -1.2]), torch.tensor([1.0, 1.0, 1.2, 1.2])
    mean, std = torch.tensor([0.2, 0.0, 0.3, 0.1]), torch.tensor([0.4, 0.5, 0.45, 0.6])
    cells = torch.tensor([[1, 2, 3, 4], [5, 6, 7, 8], [15, 0, 15, 0]], dtype=torch.float32)
    mass = torch.tensor([0.5, 0.3, 0.2], dtype=torch.float64)
    return VelocitySampler(low, high, mean, std, mode, 3, ((0, 2, 0.7, 1.1), (1, 3, 0.5, 1.0)),
                           cells, mass, 16)


@pytest.mark.parametrize("mode", ["limits", "seen", "batch"])
def test_sampler_for_all_seeds_equals_each_seed_alone(mode: str) -> None:
    sampler = _sampler(mode)
    v_batch = torch.randn(4, 7, 4, generator=torch.Generator().manual_seed(3))

    def gens() -> list[torch.Generator]:
        return [torch.Generator().manual_seed(100 + s) for s in range(4)]
    together = sampler.sample_seeds(21, v_batch, gens())
    alone = torch.stack([sampler.sample(21, v_batch[s], g) for s, g in enumerate(gens())])
    assert together.shape == (4, 21, 4)
    assert torch.equal(together, alone)


def test_flat_adam_is_torch_adam_bit_for_bit() -> None:
    from ctl_data.train.adam import FlatAdam
    from ctl_data.train.config import RecallConfig
    from ctl_data.train.ensemble import VectorEnsemble, gaussian_nll
    from ctl_data.train.recall import RecallStack, recall_loss

    def run(flat: bool) -> list[torch.Tensor]:
        ens = VectorEnsemble(6, 2, [8, 8], 6, generator=torch.Generator().manual_seed(0))
        rec = RecallStack(2, 4, 2, [8], 3, generators=[torch.Generator().manual_seed(s)
                                                        for s in range(2)])
        opts = [FlatAdam(m.parameters(), lr=1e-2) if flat else
                torch.optim.Adam(m.parameters(), lr=1e-2, foreach=True) for m in (ens, rec)]
        g = torch.Generator().manual_seed(1)
        for _ in range(25):
            x, y = torch.randn(6, 17, 6, generator=g), torch.randn(6, 17, 2, generator=g)
            mu, s2 = ens(x)
            xr = torch.randn(2, 9, 6, generator=g)
            gens = [torch.Generator().manual_seed(7 + s) for s in range(2)]
            loss = gaussian_nll(mu, s2, y).sum() + recall_loss(
                rec, xr[..., :4], xr[..., 4:], torch.ones(2, 9), RecallConfig(), gens).sum()
            for o in opts:
                o.zero_grad(set_to_none=True)
            loss.backward()
            for o in opts:
                o.step()
        return [p.detach().clone() for m in (ens, rec) for p in m.parameters()]

    for a, b in zip(run(False), run(True), strict=True):
        assert torch.equal(a, b)
