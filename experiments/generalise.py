"""Does T^1 generalise to drives it was not trained on? -> experiments/results/generalise<TAG>.json.

Stage 1 only (every method is plain NLL there), on a dataset whose environments are single
drives of one terrain (``--drives``, e.g. six ``ctl-data simulate --seed`` drives of the park:
six places). Fold f holds drive f out as the test drive and the next one as the validation
drive, and trains on the others' train splits (their val/test splits are blocks of the trained
drives: "in-drive"). For each ``--variant NAME=KEY=VALUE;...`` (``train.*`` overrides and the
options of :func:`parse_variant`) it trains ``--seeds`` seeds per fold (vectorised, as a stage
does) and writes, per split, the ensemble NLL, the 95 % coverage and the median variances
(mean over folds and seeds, and per fold and seed), on rows de-duplicated by their (phi, v, xi)
values (a state's identical copies count once).

    .venv/bin/python -m experiments.generalise --data $TMPDIR/gen/drives \\
        --drives p1,p2,p3,p4,p5,p6 --folds 3 --seeds 3 --budget quick \\
        --variant base= --variant wd=train.ensemble.weight_decay=0.1
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ctl_data.datasets import open_dataset
from ctl_data.layout import SPLITS
from ctl_data.train.config import build_train_config
from ctl_data.train.data import Split, read_training_split, train_columns
from ctl_data.train.ensemble import Normaliser, VectorEnsemble, stack_ensembles
from ctl_data.train.fit import SeedStreams, train_traversability
from ctl_data.train.metrics import calibration
from ctl_data.train.terms import Previous, StageTensors
from experiments.paths import shown

RESULTS = Path(__file__).resolve().parent / "results" / "generalise.json"


def distinct(s: Split) -> Split:
    """The split's distinct (phi, v, y) rows, in first-seen order."""
    rows = np.concatenate([s.phi, s.v, s.y], 1)
    _, first = np.unique(rows, axis=0, return_index=True)
    keep = np.sort(first)
    return Split(s.env, s.split, s.phi[keep], s.v[keep], s.y[keep])


def join(parts: list[Split]) -> Split:
    return Split(parts[0].env, "+".join(p.split for p in parts),
                 np.concatenate([p.phi for p in parts]), np.concatenate([p.v for p in parts]),
                 np.concatenate([p.y for p in parts]))


def parse_variant(text: str) -> tuple[str, list[str], dict[str, str]]:
    """``NAME=KEY=VALUE;...``: the ``train.*`` overrides and the options ``val`` (indrive or
    heldout), ``budget`` (a preset, default ``--budget``), ``train_drives`` (use only the
    first N drives of the training environment's train split) and ``train_splits`` (``all``:
    train on the training drives' every split, whole drives as the claim check's ``bag`` split
    does; with ``val=heldout`` only: their in-drive val/test then are training rows)."""
    name, _, rest = text.partition("=")
    sets = [s for s in rest.split(";") if s]
    opts = {"val": "indrive"}
    for s in list(sets):
        key, _, value = s.partition("=")
        if key in ("val", "budget", "train_drives", "train_splits"):
            opts[key] = value
            sets.remove(s)
    if opts["val"] not in ("indrive", "heldout"):
        raise SystemExit(f"--variant {text!r}: val must be indrive or heldout")
    if opts.get("train_splits", "train") not in ("train", "all"):
        raise SystemExit(f"--variant {text!r}: train_splits must be train or all")
    return name, sets, opts


def fold_envs(drives: list[str], fold: int) -> tuple[list[str], str, str]:
    """Fold ``fold`` of the drives: test = drive ``fold``, val = the next one (cyclic),
    train = the rest."""
    n = len(drives)
    test, val = drives[fold % n], drives[(fold + 1) % n]
    return [d for d in drives if d not in (test, val)], val, test


def run_variant(data: Path, args: argparse.Namespace, sets: list[str], opts: dict[str, str],
                fold: int) -> dict[str, Any]:
    """One variant on one fold: T^1 of ``--seeds`` seeds on the fold's train drives."""
    card = open_dataset(data)
    cfg = build_train_config(opts.get("budget", args.budget), sets)
    cols = train_columns(card, cfg.v_columns)
    val_from = opts["val"]
    train_envs, val_env, test_env = fold_envs(args.drives.split(","), fold)
    if "train_drives" in opts:
        train_envs = train_envs[:int(opts["train_drives"])]

    def read(envs: list[str], names: tuple[str, ...]) -> Split:
        return distinct(join([read_training_split(data, e, n, card, cols)
                              for e in envs for n in names]))

    if opts.get("train_splits") == "all" and val_from != "heldout":
        raise SystemExit("train_splits=all needs val=heldout (the in-drive val is trained on)")
    train = read(train_envs, SPLITS if opts.get("train_splits") == "all" else ("train",))
    evals = {"train": train, "val_indrive": read(train_envs, ("val",)),
             "test_indrive": read(train_envs, ("test",)),
             "val_heldout": read([val_env], SPLITS), "test_heldout": read([test_env], SPLITS)}
    val = evals["val_heldout"] if val_from == "heldout" else evals["val_indrive"]
    norm = Normaliser.fit(train.x, train.y)
    tensors = StageTensors(norm.x(train.x), norm.y(train.y), norm.x(val.x), norm.y(val.y),
                           train.phi.shape[1])
    seeds = list(range(args.seeds))
    streams = SeedStreams(tuple(seeds), 1)
    e = cfg.ensemble
    ens = stack_ensembles([VectorEnsemble(train.x.shape[1], train.y.shape[1], e.hidden, e.members,
                                          e.negative_slope, e.min_variance,
                                          streams.generator(s, "init_t")) for s in seeds])
    t0 = time.perf_counter()
    res = train_traversability(ens, tensors, cfg, "wvn", Previous(), None,
                               streams.generators("train_t"))
    seconds = time.perf_counter() - t0
    per_seed: dict[str, dict[str, dict[str, float]]] = {}
    for k, s in enumerate(seeds):
        member = ens.slice(k * e.members, e.members)
        per_seed[str(s)] = {name: calibration(member, norm, sp.x, sp.y)
                            for name, sp in evals.items()}
    return {"train_envs": train_envs, "val_env": val_env, "test_env": test_env,
            "rows": {n: len(s) for n, s in evals.items()}, "train_seconds": round(seconds, 1),
            "epochs": [r.epochs for r in res], "per_seed": per_seed}


def summary(folds: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Mean over folds and seeds of every split's numbers, and the worst fold's test
    coverage and test - val gap."""
    cells = [ps for f in folds for ps in f["per_seed"].values()]
    out = {name: {key: float(np.mean([c[name][key] for c in cells])) for key in cells[0][name]}
           for name in cells[0]}
    gaps = [c["test_heldout"]["nll"] - c["val_heldout"]["nll"] for c in cells]
    out["worst"] = {"test_coverage95": float(min(c["test_heldout"]["coverage95"]
                                                for c in cells)),
                    "test_minus_val_nll": float(max(gaps)), "mean_test_minus_val_nll":
                    float(np.mean(gaps))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--drives", required=True,
                    help="Comma list of the dataset's environments, one drive each.")
    ap.add_argument("--folds", type=int, default=3, help="Folds (test = drive f, val = f+1).")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--budget", default="quick")
    ap.add_argument("--variant", action="append", default=[],
                    help="NAME=train.key=value;...;val=heldout (repeatable).")
    ap.add_argument("--tag", default="")
    args = ap.parse_args()
    torch.set_num_threads(1)
    dest = RESULTS.with_name(f"generalise{args.tag}.json")
    command = " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]).replace(
        str(args.data), shown(args.data))
    out: dict[str, Any] = {"command": command,
                           "data": shown(args.data), "budget": args.budget,
                           "seeds": args.seeds, "variants": {}}
    for text in args.variant or ["base="]:
        name, sets, opts = parse_variant(text)
        folds = [run_variant(args.data, args, sets, opts, f) for f in range(args.folds)]
        m = summary(folds)
        out["variants"][name] = {"overrides": sets, "options": opts, "mean": m, "folds": folds}
        print(f"{name:>16}: " + " | ".join(
            f"{k} {m[k]['nll']:.2f}/{m[k]['coverage95']:.2f}" for k in
            ("train", "val_indrive", "val_heldout", "test_heldout"))
            + f" | worst cov {m['worst']['test_coverage95']:.2f} gap "
            f"{m['worst']['test_minus_val_nll']:.2f} | ep "
            f"{[f['epochs'] for f in folds]} {sum(f['train_seconds'] for f in folds):.0f} s",
            flush=True)
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_text(json.dumps(out, indent=1) + "\n")
    print(dest)


if __name__ == "__main__":
    main()
