"""How much one drive's labels and inputs differ from another's, within one environment of a
dataset, and how a first-stage checkpoint is calibrated on each of its splits' drives.

The question (issue 26): T^1 early-stopped on a held-out val drive is calibrated there; is it
on the next drive? This prints, per drive (``bag_id``) of ``--env``: its split, rows, the 5 /
50 / 95 % quantiles of each label and velocity input in raw units, and, for every checkpoint
given, the ensemble's NLL and 95 % coverage on that drive's rows in the checkpoint's z-scored
units, and the median epistemic and aleatoric variances.

    .venv/bin/python -m experiments.drive_spread --data claim/world-0/dataset --env d1 \\
        --checkpoint claim/runs/RUN/proposed/seed-0/stage-1-d1 ... --out RESULT.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import torch

from ctl_data.datasets import open_dataset
from ctl_data.train.checkpoints import load_stage
from ctl_data.train.data import load_training_split
from ctl_data.train.metrics import calibration
from experiments.paths import shown

SPLITS = ("train", "val", "test")


def _quantiles(a: np.ndarray) -> list[float]:
    return [round(float(q), 4) for q in np.percentile(a, [5, 50, 95])]


def _named(ck: Path) -> str:
    """A checkpoint as results name it: relative where :func:`shown` can, else its
    ``METHOD/seed-S/stage-I-ENV`` (a folder outside the repository and the temporary one)."""
    s = shown(ck)
    return s if "/" in s else "/".join(Path(ck).parts[-3:])


def drive_rows(data: Path, env: str) -> dict[str, tuple[str, np.ndarray]]:
    """Per drive: its split and the indices of its rows in that split's table."""
    out = {}
    for split in SPLITS:
        files = sorted((data / f"env={env}" / f"split={split}").glob("*.parquet"))
        bags = np.concatenate([np.asarray(pq.read_table(f, columns=["bag_id"])
                                          .column("bag_id").to_pylist()) for f in files]) \
            if files else np.array([], dtype=str)
        for bag in sorted(set(bags.tolist())):
            out[bag] = (split, np.flatnonzero(bags == bag))
    return out


def spread(data: Path, env: str, checkpoints: list[Path]) -> dict[str, Any]:
    card = open_dataset(data)
    drives = drive_rows(data, env)
    cks = [load_stage(c) for c in checkpoints]
    first = cks[0] if cks else None
    v_cols = list(first.columns["v_columns"]) if first else list(card.columns["v_columns"])
    timing = first.config.label_timing if first else "state"
    splits = {s: load_training_split(data, env, s, card, v_cols, timing) for s in SPLITS}
    result: dict[str, Any] = {"data": shown(data), "env": env, "v_columns": v_cols,
                              "checkpoints": [_named(c) for c in checkpoints], "drives": {}}
    for split, sp in splits.items():
        n = sum(len(i) for s, i in drives.values() if s == split)
        if n != len(sp):
            raise SystemExit(f"error: {data} {env}/{split}: {len(sp)} training rows but {n} "
                             "Parquet rows: the rows cannot be told apart by drive")
    for bag, (split, idx) in drives.items():
        sp = splits[split]
        row: dict[str, Any] = {"split": split, "rows": int(len(idx)),
                               "labels": {c: _quantiles(sp.y[idx, j])
                                          for j, c in enumerate(card.columns["label_columns"])},
                               "inputs": {c: _quantiles(sp.v[idx, j])
                                          for j, c in enumerate(v_cols)}}
        cals = []
        for ck in cks:
            with torch.no_grad():
                cals.append(calibration(ck.ensemble, ck.norm, sp.x[idx], sp.y[idx]))
        if cals:
            row["calibration_mean"] = {k: round(float(np.mean([c[k] for c in cals])), 4)
                                       for k in cals[0]}
            row["calibration_per_checkpoint"] = cals
        result["drives"][bag] = row
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--env", default="d1")
    ap.add_argument("--checkpoint", type=Path, action="append", default=[])
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    res = spread(args.data, args.env, args.checkpoint)
    for bag, row in res["drives"].items():
        cal = row.get("calibration_mean", {})
        print(f"{bag} ({row['split']}, {row['rows']} rows): labels {row['labels']} inputs "
              f"{row['inputs']}" + (f"; NLL {cal['nll']:.3f}, coverage {cal['coverage95']:.3f},"
                                    f" s2_epi {cal['s2_epi_median']:.3f}, s2_ale "
                                    f"{cal['s2_ale_median']:.3f}" if cal else ""))
    if args.out:
        args.out.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
