"""Traction maps: a checkpoint's predicted traction and its uncertainty at every cell of an
extraction's snapshots (``ctl-train predict-map``), on the one prediction code path that
navigate's cost uses too.

- :mod:`~ctl_data.traction_map.predictor`: :class:`MapPredictor` (a checkpoint's ensemble over
  a :class:`LocalMap`), shared with :class:`ctl_data.nav.models.EnsembleTraction`.
"""

from ctl_data.traction_map.predictor import (
    LocalMap,
    MapPredictor,
    MemberStack,
    WheelMoments,
    phi_layout,
)

__all__ = ["LocalMap", "MapPredictor", "MemberStack", "WheelMoments", "phi_layout"]
