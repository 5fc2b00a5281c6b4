"""How each candidate unit of navigate's variance cost scores the park's terrain, per model.

For every given stage checkpoint, over snapshots of an extraction of the park (the maps the
robot built while recording, the same mapper navigate runs online), every seen cell is scored as
the cost scores it (all four wheels on the cell, state inputs at their training mean; the one
per-cell path, :class:`ctl_data.traction_map.predictor.MapPredictor`) under each unit of
``nav.cost.variance``:

- ``relative``: (s2_x + s2_z) over the model's own reference variance (the median of its
  predictions on d1's training samples; the default until this measurement);
- ``tau``: max over outputs of the total variance over tau (the recall filter's threshold);
- ``epistemic``: max over outputs of the epistemic variance over tau.

Per method (its seeds pooled) and true terrain class (the simulator's truth, never shown to the
controller): the median r, and the share of cells with r > 1 (the cost's variance term is
``max(0, r - 1)``: r <= 1 is free). A unit that compares across models prices the trail's
asphalt (driven while recording) at about the same for every model that knows it, and the lawn
(never driven) above it.

    python -m experiments.nav_cost_units --extraction demo/extracted/park \
        --runs demo/runs/demo --stage stage-5-d5 --world-seed 0 \
        --out experiments/results/nav_cost_units.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ctl_data.datasets.read import open_dataset
from ctl_data.nav.config import build_nav_config
from ctl_data.nav.methods import reference_s2
from ctl_data.nav.models import VARIANCE_UNITS, EnsembleTraction, variance_ratio
from ctl_data.sim.environments import build_world
from ctl_data.sim.terrain import CLASS_NAMES
from ctl_data.tables import read_table
from ctl_data.traction_map.predictor import LocalMap
from ctl_data.train.checkpoints import load_stage
from experiments.paths import shown


def score(ck_path: Path, snaps: list[Any], world: Any) -> dict[str, Any]:
    """Per unit and class: the r of every seen cell over the snapshots."""
    ck = load_stage(ck_path)
    model = EnsembleTraction(ck, str(ck_path))
    ds = open_dataset(Path(ck.meta["dataset"]["path"]))
    s2_ref = reference_s2(model, ck, ds, build_nav_config())["s2_ref"]
    core = model.core
    p = len(core.layer_idx)
    out: dict[str, dict[str, list[float]]] = {u: {} for u in VARIANCE_UNITS}
    for snap in snaps:
        local = LocalMap(snap, core.layers)
        z = core.z_map(local)
        seen = local.seen.nonzero().flatten()
        v = core.x_mean[p:].expand(len(seen), -1)
        m = core.predict(z, seen[:, None].expand(-1, 4), v)
        xy = local.centres(seen)
        cls = world.class_at(xy[:, 0], xy[:, 1])
        for u in VARIANCE_UNITS:
            r = variance_ratio(m.s2, m.s2_epi, u, s2_ref if u == "relative" else core.tau)
            rn = r.double().numpy()
            for k in np.unique(cls):
                out[u].setdefault(CLASS_NAMES[int(k)], []).extend(rn[cls == k].tolist())
    return {"method": ck.meta.get("method"), "seed": ck.meta.get("seed"), "s2_ref": s2_ref,
            "tau": core.tau, "r": out}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--extraction", type=Path, required=True)
    ap.add_argument("--runs", type=Path, required=True, help="runs/ID with METHOD/seed-S/...")
    ap.add_argument("--stage", default="stage-5-d5")
    ap.add_argument("--world-seed", type=int, default=0)
    ap.add_argument("--every", type=int, default=10, help="Use every N-th snapshot.")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    from ctl_data.maps.snapshots import Snapshot

    table = read_table(a.extraction / "gridmaps.parquet", "gridmaps")
    rows = table.to_pylist()[:: a.every]
    snaps = [Snapshot.from_row(r) for r in rows]
    world = build_world("park", a.world_seed)
    cks = sorted(a.runs.glob(f"*/seed-*/{a.stage}"))
    per: list[dict[str, Any]] = [score(ck, snaps, world) for ck in cks]
    summary: dict[str, Any] = {}
    for res in per:
        meth = summary.setdefault(res["method"], {u: {} for u in VARIANCE_UNITS})
        for u, by_cls in res["r"].items():
            for c, vals in by_cls.items():
                meth[u].setdefault(c, []).extend(vals)
    table_out: dict[str, Any] = {}
    for meth, units in summary.items():
        table_out[meth] = {}
        for u, by_cls in units.items():
            table_out[meth][u] = {c: {"median_r": round(float(np.median(v)), 4),
                                      "share_r_above_1": round(float(np.mean(np.array(v) > 1)), 4),
                                      "cells": len(v)}
                                  for c, v in sorted(by_cls.items())}
    doc = {"what": "median r and share of cells with r > 1 per method (seeds pooled), unit and "
                   "true class, over snapshots of the park extraction",
           "extraction": shown(a.extraction), "runs": shown(a.runs), "stage": a.stage,
           "snapshots": len(snaps), "checkpoints": len(cks),
           "per_checkpoint": [{k: v for k, v in r.items() if k != "r"} for r in per],
           "table": table_out}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(doc, indent=1) + "\n")
    for meth, units in table_out.items():
        for u, by_cls in units.items():
            cells = ", ".join(f"{c} {d['median_r']:.2f} ({100 * d['share_r_above_1']:.0f} % > 1)"
                              for c, d in by_cls.items())
            print(f"{meth:9s} {u:10s} {cells}")


if __name__ == "__main__":
    main()
