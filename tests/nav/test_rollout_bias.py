"""The fused MPPI rollout's kept head bias and strided first layer give the same bits."""

from __future__ import annotations

import torch

from ctl_data.nav.models import EnsembleTraction
from tests.nav.test_nav import random_ensemble_checkpoint


def test_fused_rollout_kept_head_bias_gives_the_broadcast_bias_sums() -> None:
    """The fused rollout's heads add a kept (M, K, 2 out) copy of the bias (faster to copy than
    the broadcast one): baddbmm must give the same bits as with the broadcast (M, 1, 2 out), and
    the first hidden layer the same from the strided view as from a contiguous copy."""
    model = EnsembleTraction(random_ensemble_checkpoint(["vx", "wz"]), "m")
    ens, k = model.ens, 257
    gen = torch.Generator().manual_seed(3)
    h = torch.randn(ens.members, k, ens.wh.shape[1], generator=gen)
    kept = model.head_bias(k)
    assert kept.shape == (ens.members, k, ens.wh.shape[2])
    assert kept.is_contiguous()
    assert model.head_bias(k) is kept
    assert torch.equal(torch.baddbmm(kept, h, ens.wh), torch.baddbmm(ens.bh, h, ens.wh))
    h0 = torch.randn(k, ens.members * ens.w[0].shape[1], generator=gen)
    view = h0.view(k, ens.members, -1).transpose(0, 1)
    assert torch.equal(torch.baddbmm(ens.b[0], view, ens.w[0]),
                       torch.baddbmm(ens.b[0], view.contiguous(), ens.w[0]))
