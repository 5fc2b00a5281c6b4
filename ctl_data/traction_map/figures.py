"""Pictures of a traction map: the terrain, the predicted traction and its uncertainty side by
side, one PNG per drawn snapshot (``ctl-train predict-map``).

Top row: elevation (m), the mean traction xi_x and xi_z (label units: actual over commanded
motion, one colour range for both), and the cells the recall filter's tau calls unfamiliar.
Bottom row: the aleatoric and epistemic standard deviations of xi_x and xi_z (square roots of
the variances, label units; one colour range for the four). Empty cells (no observation, or a
wheel of the robot placed there on an unseen cell) are hatched grey, as in ``show-map``
(:func:`ctl_data.maps.render.draw_layer`); the robot is drawn where its state was.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ctl_data.atomic import atomic_path
from ctl_data.maps.render import (
    LayerStyle,
    draw_layer,
    draw_robot,
    empty_legend,
    layer_style,
    snapshot_extent,
)
from ctl_data.maps.snapshots import Snapshot

MU_RANGE = (0.0, 1.2)  # the simulator clips traction to [0.05, 1.3]; 1 = no slip


def draw_traction_map(snap: Snapshot, path: Path, pose: tuple[float, float, float] | None,
                      offsets: Sequence[tuple[float, float]], tau: float,
                      inputs: dict[str, float], after_start_s: float) -> Path:
    """Write the picture of one traction map (``snap`` holds the prediction layers)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lay = snap.layers
    stds = {k: np.sqrt(lay[k]) for k in ("s2_ale_x", "s2_epi_x", "s2_ale_z", "s2_epi_z")}
    finite = np.concatenate([v[np.isfinite(v)] for v in stds.values()])
    top = float(finite.max()) if finite.size and finite.max() > 0 else 1.0
    mu = LayerStyle("traction (actual / commanded)", "RdYlGn", *MU_RANGE)
    panels = [
        ("terrain: elevation", lay["elevation"], layer_style("elevation")),
        ("mean traction xi_x (forward)", lay["mu_x"], mu),
        ("mean traction xi_z (yaw)", lay["mu_z"], mu),
        (f"unfamiliar: max s2 >= tau = {tau:g} (z-units)", lay["unfamiliar"],
         LayerStyle("recall filter", "coolwarm", 0.0, 1.0, ((0.0, "familiar"),
                                                            (1.0, "unfamiliar")))),
    ]
    for key, title in (("s2_ale_x", "aleatoric std xi_x"), ("s2_epi_x", "epistemic std xi_x"),
                       ("s2_ale_z", "aleatoric std xi_z"), ("s2_epi_z", "epistemic std xi_z")):
        panels.append((title, stds[key], LayerStyle("std (traction units)", "plasma", 0.0, top)))
    fig, axes = plt.subplots(2, 4, figsize=(15.5, 7.4), squeeze=False)
    extent = snapshot_extent(snap)
    for ax, (title, data, style) in zip(axes.ravel(), panels, strict=True):
        draw_layer(fig, ax, data, extent, style, title)
        draw_robot(ax, snap, pose, offsets)
    given = ", ".join(f"{k} {v:+.2f}" for k, v in inputs.items())
    fig.suptitle(f"traction map {after_start_s:+.1f} s after the bag's start (stamp "
                 f"{snap.stamp / 1e9:.3f} s): the robot's base at each cell, heading and inputs "
                 f"{given} (rad, m/s, rad/s)", fontsize=10)
    fig.tight_layout(rect=(0, 0.03, 1, 0.97))
    empty_legend(fig, "empty: not observed, or a wheel there on an unseen cell")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return path
