"""`ctl-train encoder`: sample dense patch tokens from bags' images and fit the latent encoder.

Memory is bounded: images are decoded one at a time, pushed through the backbone in batches
of ``visual.batch_size``, and ``tokens_per_image`` random tokens of each go into a fixed-size
reservoir (``max_tokens``; uniform over all tokens seen, seeded), so a long bag never sits in
memory. Every ``every_k``-th image of each bag is used.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ctl_data.bags import decode as dec
from ctl_data.bags import open_bag
from ctl_data.config import PipelineConfig
from ctl_data.errors import ConfigError, MessageError, StageError
from ctl_data.visual.backbone import Backbone
from ctl_data.visual.encoder import Method, TrainResult, fit_encoder

log = logging.getLogger(__name__)


class TokenReservoir:
    """Uniform fixed-size sample of a token stream (reservoir sampling, seeded)."""

    def __init__(self, capacity: int, dim: int, rng: np.random.Generator) -> None:
        self.buf = np.empty((capacity, dim), dtype=np.float32)
        self.capacity = capacity
        self.seen = 0
        self.rng = rng

    def add(self, tokens: np.ndarray) -> None:
        n = len(tokens)
        fill = min(max(self.capacity - self.seen, 0), n)
        if fill:
            self.buf[self.seen:self.seen + fill] = tokens[:fill]
        rest = tokens[fill:]
        if len(rest):
            idx = np.arange(self.seen + fill, self.seen + n)  # global index of each token
            j = (self.rng.random(len(rest)) * (idx + 1)).astype(np.int64)
            keep = j < self.capacity
            self.buf[j[keep]] = rest[keep]  # a later duplicate index wins, as in the loop
        self.seen += n

    @property
    def tokens(self) -> np.ndarray:
        return self.buf[: min(self.seen, self.capacity)]


@dataclass
class BagTokens:
    """Per-bag sampling counts, recorded in encoder.json."""

    path: str
    images_seen: int = 0
    images_used: int = 0
    images_failed: int = 0


@dataclass
class EncoderReport:
    out: Path
    method: str
    result: TrainResult
    n_tokens: int
    bags: list[BagTokens] = field(default_factory=list)
    metadata: dict[str, Any] = field(default_factory=dict)


def sample_tokens(cfg: PipelineConfig, bags: Sequence[Path], backbone: Backbone
                  ) -> tuple[np.ndarray, list[BagTokens]]:
    """Reservoir sample of dense patch tokens from ``topics.image`` of each bag."""
    tc = cfg.visual.encoder_training
    rng = np.random.default_rng(tc.seed)
    res = TokenReservoir(tc.max_tokens, backbone.token_dim, rng)
    hp, wp = backbone.grid_hw
    per_image = min(tc.tokens_per_image, hp * wp)
    stats = []

    def flush(batch: list[np.ndarray]) -> None:
        toks = backbone.patch_tokens(batch).reshape(len(batch), hp * wp, -1)
        for t in toks:
            res.add(t[rng.choice(hp * wp, size=per_image, replace=False)])
        batch.clear()

    for path in bags:
        st = BagTokens(str(path))
        with open_bag(path) as bag:
            topic = cfg.topics.image
            bag.require(topic, "topics.image", dec.IMAGE_TYPES)
            assert topic is not None  # require() raised otherwise
            batch: list[np.ndarray] = []
            for _, msgtype, log_ns, msg in bag.messages([topic]):
                st.images_seen += 1
                if (st.images_seen - 1) % tc.every_k:
                    continue
                try:
                    batch.append(dec.image_rgb(msg, msgtype, log_ns))
                except MessageError:
                    st.images_failed += 1
                    continue
                st.images_used += 1
                if len(batch) == cfg.visual.batch_size:
                    flush(batch)
            if batch:
                flush(batch)
        if st.images_seen == 0:
            raise StageError(f"{path}: topic {topic} has no images")
        if st.images_used == 0:
            raise MessageError(f"{path}: topic {topic}: none of the "
                               f"{st.images_failed} sampled images decodes")
        log.info(f"{path}: {st.images_used} images used of {st.images_seen} "
                 f"({st.images_failed} failed to decode)")
        stats.append(st)
    return res.tokens.copy(), stats


def train_encoder(cfg: PipelineConfig, bags: Sequence[Path], out: Path, method: Method = "ae",
                  overwrite: bool = False) -> EncoderReport:
    """Sample tokens from ``bags``, fit the encoder, write ``out`` (safetensors + JSON).

    Args:
        cfg: the pipeline (its ``visual`` section: backbone, latent size, training settings).
        bags: the bags whose images the encoder is fitted on.
        out: the encoder folder.
        method: ``ae`` (an autoencoder) or ``pca``.
        overwrite: replace an existing encoder.

    Returns:
        The fit's report: reconstruction error on held-out tokens, timings, what was read.

    Raises:
        ConfigError: no bag, an unknown method, ``out`` exists and ``overwrite`` is not given,
            or the backbone's weights cannot be loaded.
        BagError: a bag cannot be read.
    """
    out = Path(out)
    if not bags:
        raise ConfigError("ctl-train encoder: give at least one bag")
    if out.exists() and not overwrite:
        raise ConfigError(f"encoder {out} exists; pass --overwrite to replace it")
    if method not in ("ae", "pca"):
        raise ConfigError(f"--method {method!r}: expected ae or pca")
    tc = cfg.visual.encoder_training
    t0 = time.perf_counter()
    backbone = Backbone.from_config(cfg.visual)
    tokens, stats = sample_tokens(cfg, bags, backbone)
    t1 = time.perf_counter()
    enc, result = fit_encoder(tokens, cfg.visual.latent_dim, method, seed=tc.seed,
                              epochs=tc.epochs, batch_size=tc.batch_size, lr=tc.lr,
                              val_fraction=tc.val_fraction)
    t2 = time.perf_counter()
    bm = backbone.metadata
    extra = {
        "backbone": {k: bm[k] for k in ("backbone", "random_init", "seed", "weights",
                                        "weights_sha256", "image_size", "token_dim",
                                        "precision")},
        "bags": [vars(s) for s in stats],
        "pipeline": cfg.name,
        "training": tc.model_dump(mode="json"),
        "n_tokens": len(tokens),
        "n_train": result.n_train,
        "n_val": result.n_val,
        "loss_curve": result.loss_curve,
        "reconstruction": {"mse": result.mse, "variance_explained": result.variance_explained,
                           "on": "held-out z-scored tokens"},
        "timing_s": {"sample_tokens": round(t1 - t0, 3), "fit": round(t2 - t1, 3)},
    }
    enc.save(out, extra, overwrite=overwrite)
    return EncoderReport(out, method, result, len(tokens), stats, enc.metadata)
