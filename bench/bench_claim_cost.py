"""What the claim check costs, per unit and extrapolated: the CPU time of one epoch of T and of R
per training row, per method, measured at stage 2 (10 seeds together, one torch thread) with the
code before (``--before``) and after (this checkout), alternating; then the claim check's
``benchmark`` budget (T 300 epochs, R 200) over d1..d5 with the demo's row counts, per stage,
seed, method and world, and the total of ``--worlds`` worlds. An extrapolation, not a run: it
assumes cost in proportion to rows (every step is a batch of 128), stage 1 costing as stage 2
(stage 1 has no recall term: an upper bound), 10 seeds per job, and ``--workers`` jobs keeping
as many cores busy all the time (a perfect packing; CPU time, so a shared machine counts less).

    .venv/bin/python -m bench.bench_claim_cost [--methods all] [--rounds 1] [--dedupe 6,21]

Writes ``bench/results/claim_cost.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.bench_step import ROOT, export, run_child
from bench.stage2 import CLAIM_EPOCHS_R, CLAIM_EPOCHS_T, DEMO_D2_SAMPLES, prepare
from ctl_data.train.registry import method_named, parse_methods

RESULTS = ROOT / "bench" / "results" / "claim_cost.json"
#: The demo dataset's samples per environment d1..d5 (random 80/10/10: 80% train).
DEMO_SAMPLES = [7804, 14688, 16588, 10728, 9780]


def stage_rows(method: str, train: list[int]) -> list[int]:
    """Rows T trains on per stage: cm (union) on d1..di, the others on d^i."""
    return [sum(train[:i + 1]) for i in range(len(train))] if method == "cm" else list(train)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="all")
    ap.add_argument("--before", default="02716b2")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--worlds", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--dedupe", default="6,21", help="Row reduction factors to extrapolate to.")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    methods = parse_methods(args.methods)
    child = argparse.Namespace(seeds=args.seeds, epochs_t=1, epochs_r=1)
    measured: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = args.work or Path(tmp)
        srcs = {"before": export(args.before, Path(tmp) / "src"), "after": ROOT}
        for m in methods:
            child.method = m
            stage1 = prepare(root, DEMO_D2_SAMPLES, m, args.seeds)
            runs: dict[str, list[dict[str, Any]]] = {"before": [], "after": []}
            for k in range(args.rounds):
                for side in (("before", "after") if k % 2 == 0 else ("after", "before")):
                    res = run_child(srcs[side], stage1, Path(tmp) / "out" / f"{m}-{side}-{k}",
                                    child, False)
                    runs[side].append(res)
                    print(f"{m} round {k} {side}: CPU T {res['t_fit_cpu_s']:.2f} s, R "
                          f"{res['r_fit_cpu_s']:.2f} s, load {res['loadavg_before_after']}",
                          flush=True)
            rows = runs["after"][0]["train_rows"]
            measured[m] = {"train_rows": rows, **{
                f"{side}_cpu_s_per_row_epoch_{part}": statistics.median(
                    r[f"{part}_fit_cpu_s"] for r in v) / rows
                for side, v in runs.items() for part in ("t", "r")},
                "runs": runs}
    train = [round(0.8 * n) for n in DEMO_SAMPLES]
    out_methods: dict[str, Any] = {}
    totals = {"before": 0.0, "after": 0.0}
    for m in methods:
        uses_recall = method_named(m).uses_recall
        per_stage: dict[str, list[float]] = {}
        for side in ("before", "after"):
            ct = measured[m][f"{side}_cpu_s_per_row_epoch_t"]
            cr = measured[m][f"{side}_cpu_s_per_row_epoch_r"] if uses_recall else 0.0
            per_stage[side] = [CLAIM_EPOCHS_T * ct * rt + CLAIM_EPOCHS_R * cr * r
                               for rt, r in zip(stage_rows(m, train), train, strict=True)]
            totals[side] += sum(per_stage[side])
        out_methods[m] = {
            "cpu_s_per_stage_10_seeds": {s: [round(x, 1) for x in v]
                                         for s, v in per_stage.items()},
            "cpu_s_per_world_10_seeds": {s: round(sum(v), 1) for s, v in per_stage.items()},
            "cpu_s_per_seed_per_world": {s: round(sum(v) / args.seeds, 1)
                                         for s, v in per_stage.items()},
            "speedup": round(sum(per_stage["before"]) / sum(per_stage["after"]), 3),
            "measured": {k: v for k, v in measured[m].items() if k != "runs"},
            "runs": measured[m]["runs"]}
    factors = [float(f) for f in args.dedupe.split(",") if f]
    wall = {s: t * args.worlds / args.workers for s, t in totals.items()}
    out = {"command": "python -m bench.bench_claim_cost " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()
        if k not in ("work", "out") and v is not None),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "cpus": os.cpu_count(),
        "machine_shared": True, "extrapolated_not_run": True,
        "budget": {"t_epochs": CLAIM_EPOCHS_T, "r_epochs": CLAIM_EPOCHS_R},
        "train_rows_per_stage": train, "seeds": args.seeds, "methods": out_methods,
        "cpu_s_per_world_all_methods": {s: round(t, 1) for s, t in totals.items()},
        "worlds": args.worlds, "workers": args.workers,
        "wall_h_all_worlds_perfect_packing": {s: round(w / 3600, 2) for s, w in wall.items()},
        "wall_h_after_with_dedupe": {f"rows/{f:g}": round(wall["after"] / f / 3600, 2)
                                     for f in factors},
        "target_wall_h": 2.0}
    print(json.dumps({k: v for k, v in out.items() if k != "methods"}, indent=1), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
