"""Per-image latent grids and per-pixel latents: backbone + frozen encoder (method.md section 2).

The gridmaps product (GridMapper, ctl_data/maps/mapper.py) codes against
:class:`FeatureExtractor`: ``latent_grids`` turns RGB images into patch-grid latents
``(B, Hp, Wp, p)`` and ``sample`` reads them bilinearly at pixels of the original image.

Pixel <-> patch geometry: the image (H, W) is resized to ``image_size`` (h, w), split into
14 px patches, so the grid is (Hp, Wp) = (h/14, w/14) and patch (i, j) is centred at resized
pixel (14 i + 6.5, 14 j + 6.5) with pixel centres at integers. In original pixel coordinates
(u = column, v = row, pixel centres at integers) the grid coordinate is
``gx = (u + 0.5) * Wp / W - 0.5`` and ``gy = (v + 0.5) * Hp / H - 0.5``, clamped to the grid
(edge patches extend to the border) — the same as bilinear up-sampling with
``align_corners=False``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ctl_data.config import VisualConfig
from ctl_data.errors import ConfigError
from ctl_data.visual.backbone import Backbone
from ctl_data.visual.encoder import LatentEncoder


def bilinear_sample(grid: np.ndarray, u: np.ndarray, v: np.ndarray,
                    image_hw: tuple[int, int]) -> np.ndarray:
    """Sample a (Hp, Wp, C) grid at original-image pixels (u column, v row) -> (N, C)."""
    grid = np.asarray(grid)
    if grid.ndim != 3:
        raise ValueError(f"grid must be (Hp, Wp, C), got shape {grid.shape}")
    hp, wp = grid.shape[:2]
    h, w = image_hw
    gx = (np.asarray(u, dtype=np.float64) + 0.5) * (wp / w) - 0.5
    gy = (np.asarray(v, dtype=np.float64) + 0.5) * (hp / h) - 0.5
    gx = np.clip(gx, 0.0, wp - 1)
    gy = np.clip(gy, 0.0, hp - 1)
    x0 = np.minimum(np.floor(gx).astype(np.int64), max(wp - 2, 0))
    y0 = np.minimum(np.floor(gy).astype(np.int64), max(hp - 2, 0))
    x1 = np.minimum(x0 + 1, wp - 1)
    y1 = np.minimum(y0 + 1, hp - 1)
    fx = (gx - x0)[:, None]
    fy = (gy - y0)[:, None]
    top = grid[y0, x0] * (1 - fx) + grid[y0, x1] * fx
    bottom = grid[y1, x0] * (1 - fx) + grid[y1, x1] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


class FeatureExtractor:
    """Images -> latent grids (backbone, then the frozen encoder) and pixel sampling."""

    latent_dim: int
    metadata: dict[str, Any]

    def __init__(self, backbone: Backbone, encoder: LatentEncoder) -> None:
        self.backbone = backbone
        self.encoder = encoder
        self.latent_dim = encoder.latent_dim
        em = encoder.metadata
        self.metadata = {
            **backbone.metadata,
            "encoder": em.get("path"),
            "encoder_sha256": em.get("weights_sha256"),
            "encoder_method": encoder.method,
            "latent_dim": encoder.latent_dim,
        }

    @classmethod
    def from_config(cls, cfg: VisualConfig) -> FeatureExtractor:
        """Backbone and encoder of ``cfg``; ConfigError naming visual.weights / visual.encoder."""
        if cfg.encoder is None:
            raise ConfigError("visual.encoder is not set; train one with `ctl-train encoder "
                              "--pipeline P --out encoders/NAME BAG...` and pass "
                              "--set visual.encoder=encoders/NAME")
        encoder = LatentEncoder.load(cfg.encoder)  # before the backbone: fail fast, cheaply
        encoder.metadata["path"] = str(Path(cfg.encoder))
        check_encoder_fits(encoder, cfg)
        backbone = Backbone.from_config(cfg)
        if encoder.token_dim != backbone.token_dim:
            raise ConfigError(f"visual.encoder {cfg.encoder}: trained on {encoder.token_dim}-d "
                              f"tokens, the backbone gives {backbone.token_dim}-d")
        return cls(backbone, encoder)

    def latent_grids(self, images: list[np.ndarray]) -> np.ndarray:
        """RGB uint8 (H, W, 3) images -> (B, Hp, Wp, p) float32 latents."""
        if not images:
            hp, wp = self.backbone.grid_hw
            return np.zeros((0, hp, wp, self.latent_dim), np.float32)
        return self.encoder.encode(self.backbone.patch_tokens(images))

    def sample(self, grid: np.ndarray, u: np.ndarray, v: np.ndarray,
               image_hw: tuple[int, int]) -> np.ndarray:
        """(N, p) latents, bilinear at pixels (u column, v row) of the ORIGINAL image size."""
        return bilinear_sample(grid, u, v, image_hw)


def check_encoder_fits(encoder: LatentEncoder, cfg: VisualConfig) -> None:
    """Refuse an encoder trained on another backbone (or seed) or with another latent size."""
    m = encoder.metadata
    trained = m.get("backbone", {}) or {}
    where = f"visual.encoder {cfg.encoder}"
    if trained.get("backbone") != cfg.backbone:
        raise ConfigError(f"{where}: trained on backbone {trained.get('backbone')!r}, the "
                          f"pipeline uses visual.backbone={cfg.backbone!r}; retrain the encoder "
                          f"or set visual.backbone to match")
    if cfg.backbone == "random-vit" and trained.get("seed") != cfg.seed:
        raise ConfigError(f"{where}: trained on random-vit seed {trained.get('seed')}, the "
                          f"pipeline uses visual.seed={cfg.seed}")
    if encoder.latent_dim != cfg.latent_dim:
        raise ConfigError(f"{where}: has {encoder.latent_dim} latent dimensions, "
                          f"visual.latent_dim is {cfg.latent_dim}")
