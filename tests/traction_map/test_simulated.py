"""The traction map of a simulated drive ranks the simulator's low-traction terrain below its
high-traction terrain (the truth sidecar's terrain classes and traction law), end to end through
the CLI: simulate -> build-dataset (geometry only) -> continual (a small budget) -> predict-map.

The bike path's first 18 s (seed 0) drive 13 s on asphalt and paint, then 5 s onto the
shoulder grass (kx0 0.99 and 0.95 against 0.82), whose vegetation the elevation map and so
geo_trav see."""

from __future__ import annotations

from itertools import combinations
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from ctl_data.cli import data_app, train_app
from ctl_data.config import PipelineConfig
from ctl_data.contacts import wheel_positions
from ctl_data.sim import truth_path
from ctl_data.sim.terrain import traction_law
from ctl_data.tables import read_table
from ctl_data.traction_map.run import map_snapshot
from tests.conftest import SimBags

# ~15 s of CPU (the 18 s drive is most of it): in the normal suite, it is the check that
# the map ranks the simulator's terrains as the truth does
pytestmark = pytest.mark.usefixtures("one_thread")
runner = CliRunner()


def truth_by_class(table: Any, truth: Any) -> dict[str, tuple[list[float], list[float]]]:
    """Per terrain class, over the cells whose four wheels stand on it: the predicted mu_x and
    the simulator's noise-free xi_x there (its law at the map's commands, flat ground)."""
    res, origin, classes = float(truth["resolution"]), truth["origin"], truth["classes"]
    names = [str(n) for n in truth["class_names"]]
    offsets = PipelineConfig().robot.wheel_offsets
    out: dict[str, tuple[list[float], list[float]]] = {}
    for row in table.to_pylist():
        snap = map_snapshot(row)
        cx, cy = snap.cell_centers()
        wx, wy = wheel_positions(cx.ravel(), cy.ravel(), np.full(cx.size, row["yaw"]), offsets)
        c = np.clip(np.rint((wx - origin[0]) / res).astype(int), 0, classes.shape[1] - 1)
        r = np.clip(np.rint((wy - origin[1]) / res).astype(int), 0, classes.shape[0] - 1)
        k = classes[r, c]  # (cells, 4)
        law = traction_law(k, row["v_cmd"], row["w_cmd"], 0.0)[0].mean(1)
        mu = snap.layers["mu_x"].ravel()
        one = (k == k[:, :1]).all(1) & np.isfinite(mu)
        for cell in np.flatnonzero(one):
            pred, true = out.setdefault(names[k[cell, 0]], ([], []))
            pred.append(float(mu[cell]))
            true.append(float(law[cell]))
    return out


def test_simulated_traction_map_ranks_terrain_as_the_simulator(sim_bags: SimBags,
                                                               tmp_path: Path) -> None:
    bag = sim_bags.get("bikepath", 18, seed=0)
    ds = tmp_path / "ds"
    r = runner.invoke(data_app, ["build-dataset", "--out", str(ds), "-q", "--set",
                                 "topics.image=null", "--set", "contacts.layers=[geo_trav]",
                                 "--set", "dataset.split=random", f"d1={bag}"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(train_app, ["continual", "--data", str(ds), "--seq", "d1", "--method",
                                  "wvn", "--seeds", "1", "--out", str(tmp_path / "runs"),
                                  "--run-id", "r", "--budget", "quick", "-q", "--set",
                                  "train.t_budget.max_epochs=40", "--set",
                                  "train.t_budget.check_every=10"])
    assert r.exit_code == 0, r.output
    ck = tmp_path / "runs" / "r" / "wvn" / "seed-0" / "stage-1-d1"
    ex = tmp_path / "_extracted" / "ds" / bag.stem
    out = tmp_path / "map"
    r = runner.invoke(train_app, ["predict-map", str(ck), str(ex), "--out", str(out),
                                  "--pictures", "0"])
    assert r.exit_code == 0, r.output
    table = read_table(out / "tractionmaps.parquet", "tractionmaps")
    by = truth_by_class(table, np.load(truth_path(bag)))
    means = {n: (float(np.mean(p)), float(np.mean(t))) for n, (p, t) in by.items()
             if len(p) >= 100}
    pairs = [(a, b) for a, b in combinations(sorted(means), 2)
             if abs(means[a][1] - means[b][1]) >= 0.1]
    assert pairs, means  # at least one pair of terrains the simulator tells apart
    for a, b in pairs:
        # the lower-traction terrain of the simulator is the lower one of the map
        assert (means[a][0] < means[b][0]) == (means[a][1] < means[b][1]), (a, b, means)
    assert {"bike_asphalt", "shoulder_grass"} <= set(means)
