"""Traction maps: a checkpoint's predicted traction and its uncertainty at every cell of an
extraction's snapshots (``ctl-train predict-map``), on the one prediction code path that
navigate's cost uses too.

- :mod:`~ctl_data.traction_map.predictor`: :class:`MapPredictor` (a checkpoint's ensemble over
  a :class:`LocalMap`), shared with :class:`ctl_data.nav.models.EnsembleTraction`;
- :mod:`~ctl_data.traction_map.layers`: one snapshot's map (the robot placed at every cell);
- :mod:`~ctl_data.traction_map.config`: :class:`TractionMapConfig` (the command's options);
- :mod:`~ctl_data.traction_map.run`: ``ctl-train predict-map``;
- :mod:`~ctl_data.traction_map.grid_mcap`, :mod:`~ctl_data.traction_map.figures`: the
  ``foxglove.Grid`` MCAP and the pictures.

See ``docs/traction_map.md``.
"""

from ctl_data.traction_map.predictor import (
    LocalMap,
    MapPredictor,
    MemberStack,
    WheelMoments,
    phi_layout,
)

__all__ = ["LocalMap", "MapPredictor", "MemberStack", "WheelMoments", "phi_layout"]
