"""The feature extractor built on a thread (start-up off the critical path) is the extractor:
the same latents and metadata, and a build that fails raises its own error at the first use."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ctl_data.config import VisualConfig
from ctl_data.errors import ConfigError
from ctl_data.extract.pending import PendingFeatures
from ctl_data.visual import FeatureExtractor
from ctl_data.visual import backbone as bb
from ctl_data.visual.encoder import fit_encoder

TINY = bb.VitArch(hidden=24, layers=2, heads=2, registers=4, pos_grid=4)


def test_pending_features_are_the_extractor(monkeypatch: pytest.MonkeyPatch,
                                            tmp_path: Path) -> None:
    monkeypatch.setitem(bb.ARCHITECTURES, "random-vit", TINY)
    cfg = VisualConfig(backbone="random-vit", image_size=(56, 84), latent_dim=3)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (60, 90, 3), dtype=np.uint8) for _ in range(3)]
    backbone = bb.Backbone.from_config(cfg)
    enc, _ = fit_encoder(backbone.patch_tokens(images).reshape(-1, 24), 3, "pca")
    enc.save(tmp_path / "enc", {"backbone": dict(backbone.metadata)})
    cfg = cfg.model_copy(update={"encoder": str(tmp_path / "enc")})
    pending = PendingFeatures(cfg)
    assert pending.latent_dim == 3
    grids = pending.latent_grids(images)
    # after the thread's build: random-vit seeds torch's global generator while it builds
    built = FeatureExtractor.from_config(cfg)
    np.testing.assert_array_equal(grids, built.latent_grids(images))
    u, v = np.array([1.0, 40.5]), np.array([2.0, 30.0])
    np.testing.assert_array_equal(pending.sample(grids[0], u, v, (60, 90)),
                                  built.sample(grids[0], u, v, (60, 90)))
    assert pending.metadata == built.metadata

    missing = PendingFeatures(cfg.model_copy(update={"encoder": str(tmp_path / "missing")}))
    with pytest.raises(ConfigError, match=r"visual\.encoder .*missing: no such folder"):
        missing.latent_grids(images)
