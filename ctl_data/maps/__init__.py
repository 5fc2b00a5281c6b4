"""The gridmaps product: elevation fusion, visual latents per cell and the 2 Hz snapshots.

- :mod:`~ctl_data.maps.elevation`: the rolling elevation map and geometric traversability
  (stage ``elevation``);
- :mod:`~ctl_data.maps.mapper`: :class:`GridMapper`, elevation + visual latents -> snapshots
  (stages ``elevation``, ``visual``, ``snapshots`` together make ``gridmaps.parquet``);
- :mod:`~ctl_data.maps.snapshots`: the gridmaps data model (one snapshot, lookups);
- :mod:`~ctl_data.maps.render`: drawing one snapshot (``ctl-data show-map``).
"""

from ctl_data.maps.elevation import ElevationMap, geo_traversability
from ctl_data.maps.mapper import GridMapper, MapperSections, MapResult
from ctl_data.maps.render import render, show_map
from ctl_data.maps.snapshots import (
    BASE_LAYERS,
    Snapshot,
    SnapshotStore,
    feature_layers,
    lookup,
    nearest_row,
)

__all__ = [
    "BASE_LAYERS",
    "ElevationMap",
    "GridMapper",
    "MapResult",
    "MapperSections",
    "Snapshot",
    "SnapshotStore",
    "feature_layers",
    "geo_traversability",
    "lookup",
    "nearest_row",
    "render",
    "show_map",
]
