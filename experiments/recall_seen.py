"""R's recall quality on every environment seen, from a finished run's checkpoints ->
``experiments/results/recall_seen<TAG>.json``.

    .venv/bin/python -m experiments.recall_seen --world w0=DATA0,RUN0 [--world w1=...] \\
        [--methods proposed,ngr,proposed-seen,ngr-seen] [--tag=-full-rel]

The trainer measures R^i on the current environment's val rows (``recall_spread``,
``recall_mmd2``); R^i is trained to recall d^1..d^i (d^i and the kept recalls of R^{i-1}), so
at a v driven in several environments d^i's phi is only part of what it should draw. This
loads each stage's R^i (``ctl_data.train.checkpoints.load_stage``), pools the val rows of
d^1..d^i alike (:func:`ctl_data.train.recall.seen_quality`, the same count from each) and
reports per stage the spread (criterion [0.7, 1.5]) and the MMD two-sample test (level 0.05)
beside the trainer's current-environment numbers, mean over seeds and the count of seeds that
meet each criterion. Runs trained since ``heldout_seen`` exists record the same measure
themselves (``recall_seen_*`` in metrics.json); this script reads runs from before it. Its
draws use their own generator (seed 0 per stage and seed), so its MMD p values are not the
trainer's bits, only the same test.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path
from typing import Any

import torch

from ctl_data.datasets import open_dataset
from ctl_data.train.checkpoints import load_stage
from ctl_data.train.data import read_training_split
from ctl_data.train.recall import SPREAD_RANGE, equal_pool, seen_quality
from ctl_data.train.twosample import mmd_permutation_test
from experiments.paths import shown

RESULTS = Path(__file__).resolve().parent / "results"


def _stages(run: Path, method: str, seed: int) -> list[Path]:
    return sorted((run / method / f"seed-{seed}").glob("stage-*"),
                  key=lambda f: int(f.name.split("-")[1]))


def world_quality(data: Path, run: Path, methods: list[str]) -> dict[str, Any]:
    card = open_dataset(data)
    out: dict[str, Any] = {}
    vals: dict[Any, Any] = {}
    refs: dict[Any, dict[str, float | bool]] = {}
    for m in methods:
        seeds = sorted(int(f.name.split("-")[1]) for f in (run / m).glob("seed-*"))
        per_stage: list[list[dict[str, Any]]] = []
        for seed in seeds:
            for i, folder in enumerate(_stages(run, m, seed)):
                ck = load_stage(folder)
                assert ck.recall is not None, folder
                cols = ck.columns
                seen = list(ck.meta["envs_seen"])
                xs = []
                for e in seen:
                    key = (e, tuple(cols["v_columns"]))
                    if key not in vals:
                        vals[key] = read_training_split(data, e, "val", card, cols).x
                    xs.append(ck.norm.x(vals[key]))
                p = len(cols["phi_columns"])
                q = seen_quality(ck.recall, xs, p, torch.Generator().manual_seed(0))
                cur = ck.meta["recall"]["heldout"]
                ref_key = (tuple(seen), tuple(cols["v_columns"]))
                if ref_key not in refs:
                    refs[ref_key] = _real_reference(data, card, cols, seen, ck.norm, p)
                if len(per_stage) <= i:
                    per_stage.append([])
                per_stage[i].append({"seen": q, "current": cur, "envs": seen,
                                     "real": refs[ref_key]})
        out[m] = [_summary(cells) for cells in per_stage]
    return out


def _real_reference(data: Path, card: Any, cols: dict[str, list[str]], seen: list[str],
                    norm: Any, p: int) -> dict[str, float | bool]:
    """The same measures for the real training rows of the seen environments (pooled alike)
    against their val rows: how far the drives trained on are from the held-out drive. A
    recall no further than this is as close as the data it learnt from."""
    gen = torch.Generator().manual_seed(0)
    tr = equal_pool([norm.x(read_training_split(data, e, "train", card, cols).x)
                     for e in seen], gen)
    va = equal_pool([norm.x(read_training_split(data, e, "val", card, cols).x)
                     for e in seen], gen)
    out: dict[str, float | bool] = {
        "spread": float((tr[:, :p].std(0) / va[:, :p].std(0).clamp_min(1e-8)).mean())}
    out.update(mmd_permutation_test(tr[:, :p], va[:, :p], gen))
    return out


def _summary(cells: list[dict[str, Any]]) -> dict[str, Any]:
    def mean(which: str, key: str) -> float:
        return statistics.fmean(float(c[which][key]) for c in cells)

    lo, hi = SPREAD_RANGE
    return {
        "envs": cells[0]["envs"], "seeds": len(cells),
        "seen_spread": mean("seen", "spread"), "current_spread": mean("current", "spread"),
        "seen_spread_ok": sum(lo <= c["seen"]["spread"] <= hi for c in cells),
        "current_spread_ok": sum(lo <= c["current"]["spread"] <= hi for c in cells),
        "seen_mmd2": mean("seen", "mmd2"), "seen_mmd2_threshold": mean("seen", "mmd2_threshold"),
        "current_mmd2": mean("current", "mmd2"),
        "seen_indistinguishable": sum(bool(c["seen"]["indistinguishable"]) for c in cells),
        "current_indistinguishable": sum(bool(c["current"].get("indistinguishable"))
                                         for c in cells),
        "real_train_vs_val_spread": float(cells[0]["real"]["spread"]),
        "real_train_vs_val_mmd2": float(cells[0]["real"]["mmd2"]),
        "real_train_vs_val_mmd2_threshold": float(cells[0]["real"]["mmd2_threshold"]),
        "seen_mmd2_at_most_real": sum(c["seen"]["mmd2"] <= c["real"]["mmd2"] for c in cells),
        "seen_reconstruction_ratio": statistics.fmean(
            c["seen"]["reconstruction"] / c["seen"]["mean_reference"] for c in cells),
        "current_reconstruction_ratio": statistics.fmean(
            c["current"]["reconstruction"] / c["current"]["mean_reference"] for c in cells),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", action="append", required=True,
                    help="NAME=DATASET,RUN (repeatable).")
    ap.add_argument("--methods", default="proposed,ngr,proposed-seen,ngr-seen")
    ap.add_argument("--tag", default="")
    a = ap.parse_args(argv)
    methods = a.methods.split(",")
    res: dict[str, Any] = {"command": "recall_seen.py " + " ".join(
        f"--world {w.split('=')[0]}=..." for w in a.world) + f" --methods {a.methods}",
        "spread_range": list(SPREAD_RANGE), "worlds": {}}
    for w in a.world:
        name, paths = w.split("=", 1)
        data, run = (Path(x) for x in paths.split(","))
        res["worlds"][name] = {"data": shown(data), "run": shown(run),
                               "methods": world_quality(data, run, methods)}
        for m, stages in res["worlds"][name]["methods"].items():
            for i, s in enumerate(stages):
                print(f"{name} {m:14s} stage {i + 1}: spread seen {s['seen_spread']:.2f} "
                      f"({s['seen_spread_ok']}/{s['seeds']} ok), current "
                      f"{s['current_spread']:.2f} ({s['current_spread_ok']}/{s['seeds']}); "
                      f"MMD indistinguishable seen {s['seen_indistinguishable']}/{s['seeds']}, "
                      f"current {s['current_indistinguishable']}/{s['seeds']}; MMD2 seen "
                      f"{s['seen_mmd2']:.3f} real train-vs-val {s['real_train_vs_val_mmd2']:.3f} "
                      f"(<= in {s['seen_mmd2_at_most_real']}); recon ratio "
                      f"seen {s['seen_reconstruction_ratio']:.2f} current "
                      f"{s['current_reconstruction_ratio']:.2f}", flush=True)
    out = RESULTS / f"recall_seen{a.tag}.json"
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
