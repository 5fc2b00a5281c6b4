"""An experiment of issue 26: is the signed slope along the heading what T^1 is missing?

The simulator's traction law has xi_x fall with the slope along the heading (uphill > 0) and
xi_z with its magnitude (``ctl_data.sim.terrain.traction_law``). The paper's phi (``geo_trav``,
direction-free, and the visual latents) cannot tell uphill from downhill. This copies a dataset
built with ``contacts.layers`` starting ``[elevation, ...]`` and makes each wheel's elevation
relative to the mean of the four wheels (front minus rear is then the height change along the
heading, whatever the place's absolute height), nothing else changed, and records the copy's
manifest again. Training on the copy (``experiments/generalise.py``) says how much of the
held-out drives' miscalibration that one signal explains.

    .venv/bin/python -m experiments.relative_elevation DATASET_WITH_ELEVATION OUT
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ctl_data.checked import write_manifest
from ctl_data.layout import WHEELS
from ctl_data.tables import parquet_options


def relative(src: Path, dst: Path) -> int:
    """Copy ``src`` to ``dst`` with every ``phi_<wheel>_elevation`` made relative to the four
    wheels' mean; returns the parts rewritten."""
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    parts = sorted(dst.glob("env=*/split=*/part-0.parquet"))
    for part in parts:
        t = pq.read_table(part)
        names = [f"phi_{w}_elevation" for w in WHEELS]
        missing = [n for n in names if n not in t.column_names]
        if missing:
            raise SystemExit(f"{part}: no column(s) {', '.join(missing)}: build the dataset "
                             "with --set contacts.layers=[elevation,...]")
        e = np.stack([t.column(n).to_numpy() for n in names], axis=1).astype(np.float64)
        rel = (e - e.mean(axis=1, keepdims=True)).astype(np.float32)
        for i, n in enumerate(names):
            j = t.schema.get_field_index(n)
            t = t.set_column(j, t.schema.field(j), pa.array(rel[:, i], pa.float32()))
        pq.write_table(t, part, **parquet_options(t.schema))
    write_manifest(dst)
    return len(parts)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("out", type=Path)
    a = ap.parse_args(argv)
    print(f"{a.out}: {relative(a.dataset, a.out)} parts with relative wheel elevations")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
