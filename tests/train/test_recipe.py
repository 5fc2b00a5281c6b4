"""T's training recipe options (issue 26): weight decay, bootstrap, input noise; and ngr-seen."""

from __future__ import annotations

import pytest
import torch

from ctl_data.train.config import build_train_config
from ctl_data.train.ensemble import VectorEnsemble
from ctl_data.train.fit import SeedStreams, train_traversability
from ctl_data.train.registry import method_named
from ctl_data.train.terms import Previous, StageTensors

SHORT = ["train.t_budget.max_epochs=3", "train.t_budget.check_every=1",
         "train.batch_size=16", "train.ensemble.members=2", "train.ensemble.hidden=[8]"]


def _fit(extra: list[str]) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(64, 6, generator=g), torch.randn(64, 2, generator=g)
    data = StageTensors(x, y, x[:16], y[:16], 4)
    cfg = build_train_config("paper", [*SHORT, *extra])
    streams = SeedStreams((0,), 1)
    e = cfg.ensemble
    ens = VectorEnsemble(6, 2, e.hidden, e.members, e.negative_slope, e.min_variance,
                         streams.generator(0, "init_t"))
    train_traversability(ens, data, cfg, "wvn", Previous(), None, streams.generators("train_t"))
    return [p.detach().clone() for p in ens.parameters()]


@pytest.mark.parametrize("option", ["train.ensemble.weight_decay=0.5",
                                    "train.ensemble.bootstrap=true",
                                    "train.ensemble.input_noise=0.5"])
def test_each_option_changes_training_and_is_deterministic(option: str) -> None:
    base, a, b = _fit([]), _fit([option]), _fit([option])
    assert all(torch.equal(p, q) for p, q in zip(a, b, strict=True))
    assert any(not torch.equal(p, q) for p, q in zip(base, a, strict=True))


def test_defaults_are_the_paper_recipe() -> None:
    e = build_train_config("paper").ensemble
    assert (e.weight_decay, e.bootstrap, e.input_noise) == (0.0, False, 0.0)


def test_ngr_seen_is_ngr_with_the_seen_sampler() -> None:
    ngr, seen = method_named("ngr"), method_named("ngr-seen")
    assert seen.velocity_sampling == "seen"
    assert seen.recall_filter is None
    assert seen.extra_loss is ngr.extra_loss
    assert seen.memory_free
    assert not seen.in_all
