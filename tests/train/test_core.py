"""Closed-form and reference checks of the trainer's maths (method.md sections 4-7)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ctl_data.errors import ConfigError
from ctl_data.train.config import build_train_config
from ctl_data.train.continual import parse_seq
from ctl_data.train.ensemble import (
    VectorEnsemble,
    ensemble_moments,
    gaussian_kl,
    gaussian_nll,
    member_batches,
    symmetrised_kl,
)
from ctl_data.train.fit import update_memory
from ctl_data.train.metrics import forgetting
from ctl_data.train.recall import RecallBatch, tau_filter
from ctl_data.train.registry import parse_methods
from ctl_data.train.terms import StageTensors, cluster_distance
from tests.train.reference import LoopEnsemble


def test_gaussian_nll_closed_form() -> None:
    mu, s2, y = torch.tensor([[0.5, -1.0]]), torch.tensor([[2.0, 0.25]]), torch.tensor([[1.0, 0.0]])
    want = np.mean([0.5 * (math.log(2 * math.pi * 2.0) + 0.25 / 2.0),
                    0.5 * (math.log(2 * math.pi * 0.25) + 1.0 / 0.25)])
    assert float(gaussian_nll(mu, s2, y)) == pytest.approx(want, rel=1e-6)


def test_kl_closed_form_and_symmetrised() -> None:
    m1, v1, m2, v2 = 0.3, 0.5, -0.4, 2.0
    kl12 = math.log(math.sqrt(v2) / math.sqrt(v1)) + (v1 + (m1 - m2) ** 2) / (2 * v2) - 0.5
    kl21 = math.log(math.sqrt(v1) / math.sqrt(v2)) + (v2 + (m1 - m2) ** 2) / (2 * v1) - 0.5
    t = torch.tensor
    assert float(gaussian_kl(t(m1), t(v1), t(m2), t(v2))) == pytest.approx(kl12, rel=1e-6)
    p = (t([[[m1, m1]]]), t([[[v1, v1]]]))
    q = (t([[[m2, m2]]]), t([[[v2, v2]]]))
    # summed over the two outputs, mean over the single sample, one member
    assert float(symmetrised_kl(*p, *q)[0]) == pytest.approx(2 * 0.5 * (kl12 + kl21), rel=1e-6)
    assert float(symmetrised_kl(*p, *p)[0]) == pytest.approx(0.0, abs=1e-7)


def test_moments_match_loop_over_members() -> None:
    torch.manual_seed(0)
    ens = VectorEnsemble(20, 2, [16, 32, 32, 16], members=5)
    loop = LoopEnsemble.from_vectorised(ens)
    x = torch.randn(64, 20)
    mu_v, s2_v = ens(x)
    mu_l, s2_l = loop(x)
    torch.testing.assert_close(mu_v, mu_l, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(s2_v, s2_l, rtol=1e-5, atol=1e-6)
    mom = ensemble_moments(mu_v, s2_v)
    mus = torch.stack([net(x)[0] for net in loop.nets])
    s2s = torch.stack([net(x)[1] for net in loop.nets])
    torch.testing.assert_close(mom.mu, mus.mean(0))
    torch.testing.assert_close(mom.s2_ale, s2s.mean(0))
    torch.testing.assert_close(mom.s2_epi, mus.var(0, unbiased=False))  # population variance
    torch.testing.assert_close(mom.s2, mom.s2_ale + mom.s2_epi)
    assert not torch.allclose(mu_v[0], mu_v[1])  # members differ by their initialisation


def test_member_batches_are_per_member_permutations() -> None:
    batches = list(member_batches(10, 3, 4, torch.Generator().manual_seed(1)))
    full = torch.cat(batches, dim=1)
    assert full.shape == (3, 10)
    for m in range(3):
        assert sorted(full[m].tolist()) == list(range(10))
    assert not torch.equal(full[0], full[1])


def test_forgetting_from_hand_made_matrix() -> None:
    n = [[1.0, 2.0, 0.5, 3.0], [None, 1.0, 0.8, 1.2], [None, None, 2.0, 1.0],
         [None, None, None, 0.1]]
    fm = forgetting(n)
    assert fm[0] == [None, 1.0, 0.0, 2.5]  # min over i<j of row 0: 1.0, 1.0, 0.5
    assert fm[1] == [None, None, 0.0, pytest.approx(0.4)]
    assert fm[2] == [None, None, None, 0.0]
    assert fm[3] == [None, None, None, None]


def test_tau_filter_keeps_exactly_below_tau() -> None:
    # 2 members, 4 samples, 2 outputs; s2 = s2_ale + s2_epi, max over outputs
    mu = torch.tensor([[[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 0.0]],
                       [[0.0, 0.0], [0.0, 0.0], [-1.0, 0.0], [0.0, 0.0]]])
    s2 = torch.tensor([[[1.0, 0.2], [1.49, 1.6], [0.2, 0.2], [1.5, 0.1]],
                       [[1.0, 0.2], [1.49, 1.4], [0.2, 0.2], [1.5, 0.1]]])
    # totals: sample0 max 1.0; sample1 max 1.5 (not < 1.5); sample2 0.2 + epi 1.0 = 1.2;
    # sample3 1.5 -> dropped
    batch = RecallBatch(x=torch.zeros(1, 4, 3), mu_m=mu, s2_m=s2)  # one seed
    assert tau_filter(batch, 1.5).tolist() == [[True, False, True, False]]
    assert tau_filter(batch, 1.21).tolist() == [[True, False, True, False]]
    assert tau_filter(batch, 1.19).tolist() == [[True, False, False, False]]
    # two seeds: each seed's moments over its own members
    two = RecallBatch(x=torch.zeros(2, 4, 3), mu_m=torch.cat([mu, torch.zeros_like(mu)]),
                      s2_m=torch.cat([s2, torch.full_like(s2, 0.1)]))
    assert tau_filter(two, 1.19).tolist() == [[True, False, False, False], [True] * 4]


def test_imost_buffer_grows_only_with_new_distributions() -> None:
    torch.manual_seed(0)
    cfg = build_train_config("quick", ["train.batch_size=32"])
    a = StageTensors(torch.randn(320, 4), torch.randn(320, 2), torch.zeros(1, 4),
                     torch.zeros(1, 2), 2)
    mem = update_memory("imost", {}, a, cfg)
    assert len(mem["x"]) == 1  # batches of one distribution are one cluster
    b = StageTensors(torch.randn(320, 4) + 6.0, torch.randn(320, 2), a.val_x, a.val_y, 2)
    mem = update_memory("imost", mem, b, cfg)
    assert len(mem["x"]) == 2
    d = cluster_distance(mem["mean"][0], mem["var"][0], mem["mean"][1], mem["var"][1])
    assert float(d) > cfg.method.imost_threshold


def test_seq_and_method_parsing() -> None:
    assert parse_seq("d1..d3") == ["d1", "d2", "d3"]
    assert parse_seq("d1,d3,d5") == ["d1", "d3", "d5"]
    assert parse_seq("d1..d2,d4") == ["d1", "d2", "d4"]
    assert parse_methods("all") == ["proposed", "ngr", "lwf", "wvn", "imost", "cm"]
    with pytest.raises(ConfigError, match="unknown foo"):
        parse_methods("foo")
    with pytest.raises(ConfigError, match="backwards"):
        parse_seq("d3..d1")


def test_config_presets_and_overrides() -> None:
    cfg = build_train_config("paper")
    assert (cfg.t_budget.max_epochs, cfg.t_budget.check_every, cfg.t_budget.patience) == (
        2000, 20, 300)
    assert cfg.r_budget.patience == 50
    assert cfg.lr == 1e-3
    assert cfg.batch_size == 128
    assert build_train_config("quick", ["train.method.tau=2.0"]).method.tau == 2.0
    with pytest.raises(ConfigError, match=r"unknown key 'train\.method\.nope'"):
        build_train_config("quick", ["train.method.nope=1"])
    with pytest.raises(ConfigError, match=r"train\.lr"):
        build_train_config("quick", ["train.lr=-1"])
    with pytest.raises(ConfigError, match="unknown budget"):
        build_train_config("slow")
