"""A relative layer (``elevation_rel``: each wheel's height less the four wheels' mean) through
the one per-cell prediction code path: the traction map reads what the contacts stage wrote,
and navigate's fused rollout (per-cell tables) equals the generic one."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from ctl_data.contacts import wheel_positions
from ctl_data.errors import CheckpointError
from ctl_data.maps.snapshots import Snapshot
from ctl_data.nav.config import build_nav_config
from ctl_data.nav.models import EnsembleTraction, LocalMap
from ctl_data.nav.mppi import Mppi
from ctl_data.traction_map import MapPredictor, phi_layout
from ctl_data.traction_map.layers import placement_cells
from ctl_data.train.checkpoints import StageCheckpoint
from ctl_data.train.config import TrainConfig
from ctl_data.train.ensemble import Normaliser, VectorEnsemble

pytestmark = pytest.mark.usefixtures("one_thread")
WHEELS = ((0.15, 0.20), (0.15, -0.20), (-0.15, 0.20), (-0.15, -0.20))
LAYERS = ("geo_trav", "elevation_rel", "feat_0")


def checkpoint(layers: tuple[str, ...] = LAYERS, v_columns: tuple[str, ...] = ("vx", "wz")
               ) -> StageCheckpoint:
    torch.manual_seed(3)
    phi = [f"phi_{w}_{layer}" for w in ("fl", "fr", "rl", "rr") for layer in layers]
    d = len(phi) + len(v_columns)
    ens = VectorEnsemble(d, 2, [16, 32, 32, 16], 5)
    rng = np.random.default_rng(5)
    mean = rng.normal(size=d).astype(np.float32)
    std = rng.uniform(0.5, 2, d).astype(np.float32)
    for i, col in enumerate(phi):  # relative heights: centimetres around 0
        if col.endswith("_rel"):
            mean[i], std[i] = 0.01 * rng.normal(), 0.05
    norm = Normaliser(mean, std, np.array([0.9, 0.8], np.float32),
                      np.array([0.1, 0.2], np.float32))
    meta = {"columns": {"phi_columns": phi, "v_columns": list(v_columns),
                        "label_columns": ["xi_x", "xi_z"]}}
    return StageCheckpoint(Path("random"), meta, TrainConfig(), norm, ens, None, {})


def tilted_map(n: int = 12, res: float = 0.25, datum: float = 3.0) -> LocalMap:
    """A slope with bumps 3 m above the odometry origin, some cells unseen."""
    rng = np.random.default_rng(4)
    r, c = np.mgrid[0:n, 0:n]
    layers = {k: rng.normal(size=(n, n)).astype(np.float32) for k in ("geo_trav", "feat_0")}
    layers["elevation"] = (datum + 0.15 * c * res - 0.05 * r * res
                           + 0.02 * rng.normal(size=(n, n))).astype(np.float32)
    layers["is_valid"] = (rng.uniform(size=(n, n)) > 0.2).astype(np.float32)
    layers["elevation"][3, 4] = np.nan  # seen by is_valid, but its height is missing
    return LocalMap(Snapshot(0, 0.4, -0.3, res, n, n, layers), ["geo_trav", "elevation", "feat_0"])


def test_the_layout_reads_the_base_layer() -> None:
    phi = [f"phi_{w}_{layer}" for w in ("fl", "fr", "rl", "rr") for layer in LAYERS]
    layers, li, wi, rel = phi_layout(phi)
    assert layers == ["geo_trav", "elevation", "feat_0"]
    assert li[:3] == [0, 1, 2]
    assert wi[3:6] == [1, 1, 1]
    assert rel[:3] == [False, True, False]
    with pytest.raises(CheckpointError, match="elevation_rel need a phi column for each"):
        phi_layout([c for c in phi if c != "phi_rr_elevation_rel"])


def test_inputs_are_the_contacts_stages_relative_heights() -> None:
    """At every placement with four seen wheels the predictor's input is the z-score of the
    wheel's height less the four wheels' mean, read as the contacts stage reads it."""
    ck = checkpoint()
    p = MapPredictor(ck)
    local = tilted_map()
    snap = local.snapshot
    flat = placement_cells(local, 0.6, WHEELS)
    whole = local.seen[flat].all(1)
    assert 0 < int(whole.sum()) < len(whole)
    x = p.inputs(p.z_map(local), flat, torch.zeros(len(flat), 2))[whole].double().numpy()
    cx, cy = snap.cell_centers()
    wx, wy = wheel_positions(cx.ravel(), cy.ravel(), np.full(cx.size, 0.6), list(WHEELS))
    e = snap.lookup("elevation", wx, wy)[whole.numpy()].astype(np.float64)
    rel = e - e.mean(1, keepdims=True)
    mean, std = ck.norm.x_mean.astype(np.float64), ck.norm.x_std.astype(np.float64)
    for w in range(4):
        col = 3 * w + 1
        np.testing.assert_allclose(x[:, col], (rel[:, w] - mean[col]) / std[col], atol=2e-4)
        g = snap.lookup("geo_trav", wx, wy)[whole.numpy(), w]
        np.testing.assert_allclose(x[:, 3 * w], (g - mean[3 * w]) / std[3 * w], atol=1e-5)


def test_the_height_datum_does_not_reach_the_prediction() -> None:
    p = MapPredictor(checkpoint())
    low, high = tilted_map(datum=0.0), tilted_map(datum=250.0)
    flat = placement_cells(low, 0.3, WHEELS)
    v = torch.tensor([[0.5, 0.1]]).expand(len(flat), 2)
    a = p.predict(p.z_map(low), flat, v)
    b = p.predict(p.z_map(high), flat, v)
    torch.testing.assert_close(a.mu, b.mu, atol=2e-4, rtol=1e-4)


@pytest.mark.parametrize("layers", [LAYERS, ("elevation_rel",), ("elevation", "elevation_rel")])
def test_fused_rollout_equals_the_generic_one_with_relative_heights(
        layers: tuple[str, ...]) -> None:
    ck = checkpoint(layers)
    model = EnsembleTraction(ck, "m", unit="tau")
    base = MapPredictor(ck).layers
    full = tilted_map()
    snap = full.snapshot
    model.set_map(LocalMap(snap, base))  # 3 m square: many rollouts leave it (unseen border)
    cfg = build_nav_config(["nav.mppi.rollouts=64", "nav.mppi.horizon=20",
                            "nav.cost.unseen=0.5"])
    mppi = Mppi(model, cfg.mppi, cfg.cost, (0, 1), (-0.5, 0.5), WHEELS, 0)
    controls = mppi.sample()
    state = (0.3, -0.2, 0.4, 0.5, 0.1)
    fused, generic = mppi.rollout(state, controls), mppi.rollout_generic(state, controls)
    for name in ("pos", "mu", "s2", "unseen", "s2_epi"):
        torch.testing.assert_close(getattr(fused, name), getattr(generic, name),
                                   atol=5e-5, rtol=1e-5)
    assert bool((generic.unseen == 0).any())
    assert bool((generic.unseen >= 0.5).any())
