"""The MMD permutation test of recalled against real phi (ctl_data/train/twosample.py)."""

from __future__ import annotations

import pytest
import torch

from ctl_data.train.twosample import mmd_permutation_test


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_same_distribution_is_not_rejected_and_a_shift_is() -> None:
    g = _gen(100)  # (under the null p is uniform: a seed whose draw is not in the 5% tail)
    real = torch.randn(400, 4, generator=g)
    same = torch.randn(400, 4, generator=g)
    shifted = torch.randn(400, 4, generator=g) + torch.tensor([0.5, 0.0, 0.0, 0.0])
    collapsed = torch.zeros(400, 4) + 0.1 * torch.randn(400, 4, generator=g)  # spread 0.1
    ok = mmd_permutation_test(same, real, _gen(0))
    assert ok["indistinguishable"]
    assert ok["mmd_p"] > 0.05
    for fake in (shifted, collapsed):
        bad = mmd_permutation_test(fake, real, _gen(1))
        assert not bad["indistinguishable"]
        assert bad["mmd_p"] < 0.05
        assert bad["mmd2"] > bad["mmd2_threshold"]


def test_seeded_and_subsampled() -> None:
    x, y = torch.randn(1000, 3, generator=_gen(2)), torch.randn(50, 3, generator=_gen(3))
    a, b = mmd_permutation_test(x, y, _gen(4)), mmd_permutation_test(x, y, _gen(4))
    assert a == b
    assert a["mmd_rows"] == 50


def test_bad_samples_are_refused() -> None:
    with pytest.raises(ValueError, match="shape"):
        mmd_permutation_test(torch.zeros(10, 3), torch.zeros(10, 2))
    with pytest.raises(ValueError, match="need 2"):
        mmd_permutation_test(torch.zeros(1, 3), torch.zeros(10, 3))
