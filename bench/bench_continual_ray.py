"""`ctl-train continual --executor ray` against the local pool: the per-task overhead.

    .venv/bin/python -m bench.bench_continual_ray [--seeds 4] [--rounds 2]

The same small run (a synthetic d1, d2 of 300 samples, wvn, ``--seeds`` seeds with
``--seed-block 1``: one job per seed, a short quick budget) with the local pool (2 processes)
and on a Ray started for the run on 127.0.0.1 (at most 2 tasks in flight), alternating
``--rounds`` times; the wall time of each, whether the two runs' checkpoints are the same bytes,
and (ray - local) / tasks, the overhead a task adds (Ray's start and stop included: a fixed cost
spread over this run's few tasks, so an upper bound for a long run). Writes
``bench/results/continual_ray.json``.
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

from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.executor import ExecutorSpec
from ctl_data.train.config import build_train_config
from ctl_data.train.continual import RunRequest, run_continual

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results" / "continual_ray.json"
TINY = ["train.t_budget.max_epochs=2", "train.t_budget.check_every=1",
        "train.r_budget.max_epochs=2", "train.r_budget.check_every=1", "train.batch_size=64",
        "train.recall.samples_saved=16"]


def _tree(run: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*.safetensors"))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    cfg = build_train_config("quick", TINY)
    times: dict[str, list[float]] = {"local": [], "ray": []}
    loads: dict[str, list[list[float]]] = {"local": [], "ray": []}
    same = []
    with tempfile.TemporaryDirectory() as tmp:
        data = make_synthetic_dataset(Path(tmp) / "data", envs=2, n=300, seed=3)
        for k in range(args.rounds):
            runs: dict[str, Path] = {}
            for kind in (("local", "ray") if k % 2 == 0 else ("ray", "local")):
                load0 = os.getloadavg()
                t0 = time.perf_counter()
                runs[kind] = run_continual(RunRequest(
                    data, ["d1", "d2"], ["wvn"], list(range(args.seeds)), cfg,
                    out=Path(tmp) / kind, run_id=str(k), workers=2, seed_block=1,
                    executor=ExecutorSpec(kind, 2, None)))
                times[kind].append(time.perf_counter() - t0)
                loads[kind].append([round(x, 2) for x in (*load0, *os.getloadavg())])
                print(f"round {k} {kind}: {times[kind][-1]:.1f} s", flush=True)
            same.append(_tree(runs["local"]) == _tree(runs["ray"]))
    med = {k: statistics.median(v) for k, v in times.items()}
    out: dict[str, Any] = {
        "command": f"python -m bench.bench_continual_ray --seeds {args.seeds} --rounds "
                   f"{args.rounds}",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "cpus": os.cpu_count(),
        "machine_shared": True, "method": "wvn", "seeds": args.seeds, "tasks": args.seeds,
        "workers": 2, "wall_s": {k: [round(x, 2) for x in v] for k, v in times.items()},
        "loadavg_before_after": loads, "checkpoints_same_bytes": all(same),
        "overhead_per_task_s_upper_bound": round((med["ray"] - med["local"]) / args.seeds, 2)}
    print(json.dumps(out, indent=1), flush=True)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
