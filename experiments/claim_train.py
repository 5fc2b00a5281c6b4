"""The paper's ordering claim on a dataset -> experiments/results/train_claim.json.

Runs ``--method all`` over d1..d5 with ``--seeds`` seeds (quick budget unless told) and reports
forgetting on d1 after d5 (mean +- std over seeds) per method, the mean forgetting over d1..d4
after d5, mean adaptation, and the memory kept; then states whether (a) cm forgets least on d1
and (b) proposed forgets least on d1 among the memory-free methods (wvn, lwf, ngr, proposed).
Without ``--data`` a synthetic dataset (ctl_data.datasets.synthetic.make_synthetic_dataset) is
used.

    .venv/bin/python -m experiments.claim_train --seeds 5 --workers 2 [--data datasets/NAME]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.executor import ExecutorSpec
from ctl_data.train.config import build_train_config
from ctl_data.train.continual import RunRequest, run_continual
from ctl_data.train.metrics import mean_std
from ctl_data.train.registry import parse_methods, registered
from experiments.paths import shown

RESULTS = Path(__file__).resolve().parent / "results" / "train_claim.json"
FREE = tuple(m.name for m in registered() if m.memory_free)


def summarise(metrics: dict) -> dict:
    n = len(metrics["envs"])
    out = {}
    for m, entry in metrics["methods"].items():
        seeds = list(entry["seeds"].values())
        fm_d1 = [s["fm"][0][n - 1] for s in seeds]
        fm_all = [sum(s["fm"][k][n - 1] for k in range(n - 1)) / (n - 1) for s in seeds]
        adapt = [sum(s["nll"][j][j] for j in range(n)) / n for s in seeds]
        out[m] = {k: dict(zip(("mean", "std", "n"), mean_std(v), strict=True))
                  for k, v in (("fm_d1_after_last", fm_d1), ("fm_mean_after_last", fm_all),
                               ("adaptation_mean", adapt))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--budget", default="quick")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--executor", default="local", choices=["local", "ray"],
                    help="Where the jobs run (ray: one task per job, as ctl-train continual).")
    ap.add_argument("--ray-address", default=None, help="Ray cluster to join, HOST:PORT.")
    ap.add_argument("--seed-block", type=int, default=None,
                    help="At most this many seeds per job (default: all of a method's).")
    ap.add_argument("--out", type=Path, default=Path("runs"))
    ap.add_argument("--n", type=int, default=4500, help="Samples per synthetic environment.")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    help="train.key=value override (repeatable), e.g. a longer R budget.")
    ap.add_argument("--tag", default="", help="Suffix of the results file (train_claim<TAG>.json).")
    args = ap.parse_args()
    data = args.data or make_synthetic_dataset(args.out / "synthetic-data", envs=5, n=args.n,
                                               seed=0)
    run_id = f"claim-{args.budget}-{time.strftime('%Y%m%d-%H%M%S')}"
    t0 = time.perf_counter()
    run_dir = run_continual(RunRequest(data, [f"d{i}" for i in range(1, 6)],
                                       parse_methods("all"), list(range(args.seeds)),
                                       build_train_config(args.budget, args.overrides),
                                       out=args.out, run_id=run_id, workers=args.workers,
                                       seed_block=args.seed_block,
                                       executor=ExecutorSpec(args.executor, args.workers,
                                                              args.ray_address)))
    metrics = json.loads((run_dir / "metrics.json").read_text())
    table = summarise(metrics)
    d1 = {m: v["fm_d1_after_last"]["mean"] for m, v in table.items()}
    free = {m: d1[m] for m in FREE if m in d1}
    result = {
        "data": shown(data), "synthetic": args.data is None, "budget": args.budget,
        "seeds": args.seeds, "run_dir": shown(run_dir),
        "wall_s": round(time.perf_counter() - t0, 1), "methods": table,
        "cm_lowest_fm_d1": min(d1, key=lambda m: d1[m]) == "cm",
        "proposed_lowest_fm_d1_among_memory_free": min(free, key=lambda m: free[m]) == "proposed",
        "order_fm_d1": sorted(d1, key=lambda m: d1[m]),
    }
    result["overrides"] = args.overrides
    dest = RESULTS.with_name(f"train_claim{args.tag}.json")
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
