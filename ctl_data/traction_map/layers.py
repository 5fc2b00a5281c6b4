"""The traction map of one snapshot: the robot placed at every cell, its predicted traction.

For each cell ``(r, c)`` of a snapshot the robot's base stands at the cell's centre with heading
``yaw``; its four wheel contacts are the contacts stage's (:func:`ctl_data.contacts.
wheel_positions`), each reads the cell it falls in (the snapshot's nearest-cell convention), and
the checkpoint's ensemble predicts from those phi and the state inputs ``v``
(:class:`~ctl_data.traction_map.predictor.MapPredictor`, the code path navigate's cost uses).

A placement with a wheel on an unseen cell (not ``is_valid``, a read layer NaN, or outside the
snapshot) has no prediction: its layers are NaN, as the contacts stage makes no sample of it;
``wheels_seen`` says how many of its wheels the map has seen.

Layers (:data:`PREDICTION_LAYERS`, per axis ``x`` = xi_x and ``z`` = xi_z, as ``ctl-train
predict`` names its columns): ``mu_*`` the ensemble mean (label units), ``s2_ale_*`` and
``s2_epi_*`` the aleatoric and epistemic variance (label units squared), ``s2_filter`` the
largest of s2_ale + s2_epi over the two outputs in the z-scored target units of stage 1 (what
the recall filter compares with tau), ``unfamiliar`` 1.0 where ``s2_filter >= tau`` (the filter
would drop such an input), else 0.0, and ``wheels_seen`` the fraction of the four wheel cells
seen (0, 0.25, ... 1; never NaN).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ctl_data.contacts import wheel_positions
from ctl_data.maps.snapshots import Snapshot
from ctl_data.traction_map.predictor import LocalMap, MapPredictor

#: The layers a traction map adds to a snapshot's, in order.
PREDICTION_LAYERS = ("mu_x", "mu_z", "s2_ale_x", "s2_ale_z", "s2_epi_x", "s2_epi_z",
                     "s2_filter", "unfamiliar", "wheels_seen")


def placement_cells(local: LocalMap, yaw: float, offsets: Sequence[tuple[float, float]]
                    ) -> torch.Tensor:
    """Flat (padded) cells (rows * cols, 4) under the wheels of the robot standing at every
    cell's centre (row-major) with heading ``yaw``."""
    snap = local.snapshot
    cx, cy = snap.cell_centers()
    n = cx.size
    wx, wy = wheel_positions(cx.reshape(-1).astype(np.float64), cy.reshape(-1).astype(np.float64),
                             np.full(n, float(yaw)), list(offsets))
    return local.cells(torch.from_numpy(wx), torch.from_numpy(wy))


def predict_snapshot(predictor: MapPredictor, snap: Snapshot, yaw: float, v: Sequence[float],
                     offsets: Sequence[tuple[float, float]]) -> dict[str, np.ndarray]:
    """The traction map of ``snap`` (module docstring): :data:`PREDICTION_LAYERS`, each
    (rows, cols) float32, for heading ``yaw`` (rad, odometry frame) and state inputs ``v`` (in
    the checkpoint's ``v_columns`` order, physical units)."""
    local = LocalMap(snap, predictor.layers)
    flat = placement_cells(local, yaw, offsets)
    seen = local.seen[flat]  # (n, 4)
    whole = seen.all(1)
    shape = (snap.rows, snap.cols)
    out: dict[str, np.ndarray] = {name: np.full(shape, np.nan, np.float32)
                                  for name in PREDICTION_LAYERS}
    out["wheels_seen"] = seen.float().mean(1).numpy().reshape(shape)
    idx = whole.nonzero().flatten()
    if len(idx) == 0:
        return out
    z_map = predictor.z_map(local)
    vv = torch.tensor([float(x) for x in v], dtype=torch.float32).expand(len(idx), -1)
    m = predictor.predict(z_map, flat[idx], vv)
    ale, epi = predictor.label_variance(m.s2_ale), predictor.label_variance(m.s2_epi)
    values = {"mu_x": m.mu[:, 0], "mu_z": m.mu[:, 1], "s2_ale_x": ale[:, 0],
              "s2_ale_z": ale[:, 1], "s2_epi_x": epi[:, 0], "s2_epi_z": epi[:, 1],
              "s2_filter": m.s2.max(-1).values,
              "unfamiliar": predictor.unfamiliar(m).float()}
    rows = idx.numpy()
    for name, val in values.items():
        flat_out = out[name].reshape(-1)
        flat_out[rows] = val.numpy().astype(np.float32)
    return out
