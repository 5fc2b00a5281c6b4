"""The visual stage's feature extractor, built on a thread while the bag pass starts.

Building a :class:`ctl_data.visual.FeatureExtractor` imports torch and builds (or loads) the
backbone: about 2.5 s of an idle machine, before the first message of the bag was read. None of
it is needed before the first batch of images: the pass reads the bag, runs the traction inputs
and fuses the first clouds meanwhile. :class:`PendingFeatures` stands in for the extractor: it
starts the build on a thread of its own and every use of the extractor (``latent_grids``,
``sample``, ``metadata``) waits for it; an error of the build (a missing encoder or weights, an
encoder that does not fit) is raised there, at the first use, as the build raised it. The
latent size is the config's (``visual.latent_dim``: the build refuses an encoder of another).

The build seeds torch's global generator (random-vit's init, in ``fork_rng``): nothing else may
draw from it while the build runs; in an extraction nothing does (the pass uses numpy; the
mapper's first torch call waits for the build).

This module does not import torch (ctl_data.visual does): that is the point.
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

from ctl_data.config import VisualConfig

if TYPE_CHECKING:
    import numpy as np

    from ctl_data.visual import FeatureExtractor


log = logging.getLogger(__name__)


def _build(cfg: VisualConfig) -> tuple[FeatureExtractor, float]:
    t0 = time.perf_counter()
    from ctl_data.visual import FeatureExtractor

    return FeatureExtractor.from_config(cfg), time.perf_counter() - t0


class PendingFeatures:
    """A :class:`FeatureExtractor` of ``cfg`` being built on a thread (module doc)."""

    def __init__(self, cfg: VisualConfig) -> None:
        self.latent_dim = cfg.latent_dim
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="ctl-backbone-build")
        self._future: Future[tuple[FeatureExtractor, float]] = self._pool.submit(_build, cfg)
        self._pool.shutdown(wait=False)  # the thread ends with the build
        self._started = time.perf_counter()
        self._waited: float | None = None

    def ready(self) -> FeatureExtractor:
        """The extractor, once built (the build's error, if it failed)."""
        if self._waited is None:  # the first use: how much of the build was still ahead
            t0 = time.perf_counter()
            built, seconds = self._future.result()
            self._waited = time.perf_counter() - t0
            log.debug("feature extractor built in %.2f s on a thread; its first use came "
                      "%.2f s after the start and waited %.2f s", seconds,
                      t0 - self._started, self._waited)
            return built
        return self._future.result()[0]

    @property
    def metadata(self) -> dict[str, Any]:
        return self.ready().metadata

    def latent_grids(self, images: list[np.ndarray]) -> np.ndarray:
        return self.ready().latent_grids(images)

    def sample(self, grid: np.ndarray, u: np.ndarray, v: np.ndarray,
               image_hw: tuple[int, int]) -> np.ndarray:
        return self.ready().sample(grid, u, v, image_hw)
