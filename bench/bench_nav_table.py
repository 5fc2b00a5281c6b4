"""What one Table IV costs: ``ctl-train navigate`` wall time for a model over 1 and N trials
(the marginal cost of a trial: their difference over N - 1), in this process and on the local
pool of 2 workers, with the load average.

    python -m bench.bench_nav_table --checkpoint runs/ID/proposed/seed-0/stage-5-d5 --trials 3

Writes ``bench/results/nav_table.json``. A trial of a learnt model renders the camera and maps
online (docs/navigation.md, "Speed"), so its cost is far above a reference's; the table's cost
is about (models x seeds x trials) x the marginal cost, over the workers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results" / "nav_table.json"


def run(checkpoint: str, trials: int, workers: int, out: Path) -> dict[str, Any]:
    cmd = [sys.executable, "-c", "from ctl_data.cli import train_app; train_app()", "navigate",
           checkpoint, "--no-references", "--trials", str(trials), "--seed", "0",
           "--world-seed", "0", "--out", str(out), "--overwrite", "--workers", str(workers), "-q"]
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    doc = json.loads((out / "nav.json").read_text())
    per = next(v for k, v in doc["timing"].items() if k not in ("load_avg", "executor"))
    return {"trials": trials, "workers": workers, "wall_s": round(wall, 1),
            "trial_wall_s_sum": per["wall_s"], "trial_cpu_s_sum": per["cpu_s"],
            "sim_s": per["sim_s"], "load_before": round(load0, 2),
            "load_after": round(os.getloadavg()[0], 2)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--trials", type=int, default=3)
    a = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for trials, workers in ((1, 1), (a.trials, 1), (a.trials, 2)):
            rows.append(run(a.checkpoint, trials, workers, Path(tmp) / f"n{trials}w{workers}"))
            print(rows[-1], flush=True)
    one, many, pool = rows
    marginal = (many["wall_s"] - one["wall_s"]) / (a.trials - 1)
    doc = {"bench": "nav_table", "machine": platform.processor() or platform.machine(),
           "cpus": os.cpu_count(), "checkpoint": "a stage-5 checkpoint of the demo run",
           "runs": rows, "marginal_trial_wall_s": round(marginal, 1),
           "fixed_wall_s": round(one["wall_s"] - marginal, 1),
           "pool2_speedup": round(many["wall_s"] / pool["wall_s"], 2),
           "note": "wall s of the whole command; a shared machine: read load_before/after"}
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps({k: doc[k] for k in ("marginal_trial_wall_s", "fixed_wall_s",
                                            "pool2_speedup")}))


if __name__ == "__main__":
    main()
