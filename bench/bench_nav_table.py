"""What one Table IV costs: ``ctl-train navigate`` wall time for one or more models over 1 and N
trials (the marginal cost of a model trial: their difference over (N - 1) x models), in this
process and on the local pool of 2 workers, with the load average.

    python -m bench.bench_nav_table --checkpoint runs/ID/proposed/seed-0/stage-5-d5 \
        [--checkpoint runs/ID/wvn/seed-0/stage-5-d5 ...] --trials 3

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


def run(checkpoints: list[str], trials: int, workers: int, out: Path) -> dict[str, Any]:
    cmd = [sys.executable, "-c", "from ctl_data.cli import train_app; train_app()", "navigate",
           *checkpoints, "--no-references", "--trials", str(trials), "--seed", "0",
           "--world-seed", "0", "--out", str(out), "--overwrite", "--workers", str(workers), "-q"]
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    doc = json.loads((out / "nav.json").read_text())
    per = [v for k, v in doc["timing"].items() if k not in ("load_avg", "executor")]
    return {"trials": trials, "models": len(per), "workers": workers, "wall_s": round(wall, 1),
            "trial_wall_s_sum": round(sum(v["wall_s"] for v in per), 1),
            "trial_cpu_s_sum": round(sum(v["cpu_s"] for v in per), 1),
            "sim_s": round(sum(v["sim_s"] for v in per), 1), "load_before": round(load0, 2),
            "load_after": round(os.getloadavg()[0], 2)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", action="append", required=True)
    ap.add_argument("--trials", type=int, default=3)
    a = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for trials, workers in ((1, 1), (a.trials, 1), (a.trials, 2)):
            rows.append(run(a.checkpoint, trials, workers, Path(tmp) / f"n{trials}w{workers}"))
            print(rows[-1], flush=True)
    one, many, pool = rows
    models = len(a.checkpoint)
    extra = (a.trials - 1) * models  # model trials the longer run adds
    marginal = (many["wall_s"] - one["wall_s"]) / extra
    marginal_cpu = (many["trial_cpu_s_sum"] - one["trial_cpu_s_sum"]) / extra
    doc = {"bench": "nav_table", "machine": platform.processor() or platform.machine(),
           "cpus": os.cpu_count(), "checkpoints": f"{models} stage-5 checkpoint(s) of the demo run",
           "models": models, "runs": rows, "marginal_trial_wall_s": round(marginal, 1),
           "marginal_trial_cpu_s": round(marginal_cpu, 1),
           "fixed_wall_s": round(one["wall_s"] - marginal * models, 1),
           "pool2_speedup": round(many["wall_s"] / pool["wall_s"], 2),
           "table_300_trials_h_on_2_cores": round(300 * marginal_cpu / 2 / 3600, 2),
           "note": "wall s of the whole command; marginal CPU s from nav.json timing (the trial "
                   "loops); the table estimate is 300 model trials x the marginal CPU s over 2 "
                   "cores (idle cores: the wall time then follows the CPU time); a shared "
                   "machine: read load_before/after"}
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps({k: doc[k] for k in ("marginal_trial_wall_s", "marginal_trial_cpu_s",
                                            "fixed_wall_s", "pool2_speedup",
                                            "table_300_trials_h_on_2_cores")}))


if __name__ == "__main__":
    main()
