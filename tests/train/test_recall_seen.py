"""R's quality on every environment seen, pooled alike (ctl_data/train/recall.py seen_quality):
a recall that remembers two environments fails against the current one's rows alone and
passes against both."""

from __future__ import annotations

import torch

from ctl_data.train.recall import SPREAD_RANGE, equal_pool, recall_quality, seen_quality


class TwoEnvRecall(torch.nn.Module):
    """Decodes phi = 2 sign(z_0) + z_1: half its draws are environment A's (phi ~ N(-2, 1)),
    half B's (N(+2, 1)), whatever v; encodes phi back exactly."""

    latent = 2

    def encode(self, phi: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        s = torch.sign(phi[:, :1])
        mu = torch.cat([s, phi[:, :1] - 2 * s], 1)
        return mu, torch.zeros_like(mu)

    def decode(self, v: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return 2 * torch.sign(z[:, :1]) + z[:, 1:2]


def _env(mean: float, n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.cat([mean + torch.randn(n, 1, generator=g), torch.rand(n, 1, generator=g)], 1)


def test_equal_pool_takes_the_smallest_count_from_each() -> None:
    a, b = torch.zeros(50, 2), torch.ones(20, 2)
    pool = equal_pool([a, b], torch.Generator().manual_seed(0))
    assert pool.shape == (40, 2)
    assert int(pool[:, 0].sum()) == 20


def test_a_recall_of_two_environments_passes_on_both_not_on_the_last_alone() -> None:
    model, gen = TwoEnvRecall(), torch.Generator().manual_seed(3)
    env_a, env_b = _env(-2.0, 400, 1), _env(2.0, 400, 2)
    alone = recall_quality(model, env_b[:, :1], env_b[:, 1:], gen)  # type: ignore[arg-type]
    seen = seen_quality(model, [env_a, env_b], 1, gen)  # type: ignore[arg-type]
    assert alone["spread"] > SPREAD_RANGE[1]  # sqrt(5): A's half counts as scatter
    assert not alone["indistinguishable"]
    assert SPREAD_RANGE[0] <= seen["spread"] <= SPREAD_RANGE[1]
    assert seen["indistinguishable"]
    assert seen["reconstruction"] < 1e-10
    assert abs(seen["mean_reference"] - 5.0) < 0.5  # the pool's variance: 4 + 1
