"""`ctl-data init-pipeline` speed on every real bag beside the clone and a simulated bag.

    .venv/bin/python -m bench.bench_init_pipeline [--sim-seconds 120] [--repeat 3]

Per bag: the library's time (survey + decisions + YAML, median of ``--repeat`` runs after one
warm-up read, in this process) and the whole command's wall time (a fresh ``python -m
ctl_data.cli init-pipeline`` process: interpreter start and imports included), with the load
average before each. The target is well under 2 s per bag. Writes
bench/results/init_pipeline.json. The simulated bag is written once to
bench/_data/init_pipeline/ (seed 0, park).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ctl_data.init_pipeline import draft_pipeline, render, survey_bag

ROOT = Path(__file__).resolve().parent.parent

REAL = ROOT.parent / "shared" / "realdata"
DATA = ROOT / "bench" / "_data" / "init_pipeline"
TARGET_S = 2.0


def bags(sim_seconds: float) -> list[Path]:
    found = sorted(p for p in (REAL / "neato").glob("*") if (p / "metadata.yaml").exists())
    found += sorted(REAL.glob("*.bag"))
    sim = DATA / f"park_{sim_seconds:g}s.mcap"
    if not sim.exists():
        DATA.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-m", "ctl_data.cli", "simulate", "--env", "park",
                        "--duration", f"{sim_seconds:g}", "--out", str(sim), "-q"], cwd=ROOT,
                       check=True)
    return [*found, sim]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-seconds", type=float, default=120.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "init_pipeline.json"))
    args = ap.parse_args()
    rows = []
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with tempfile.TemporaryDirectory() as tmp:
        for i, bag in enumerate(bags(args.sim_seconds)):
            survey_bag(bag)  # warm the page cache: every figure reads a cached file
            load = os.getloadavg()[0]
            times = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                s = survey_bag(bag)
                render(draft_pipeline(s, "bench"), s)
                times.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "ctl_data.cli", "init-pipeline", str(bag),
                            "--out", str(Path(tmp) / f"{i}.yaml"), "-q"], cwd=ROOT, env=env,
                           check=True, capture_output=True)
            command_s = time.perf_counter() - t0
            row = {"name": str(bag.relative_to(ROOT.parent)) if bag.is_relative_to(ROOT.parent)
                   else str(bag), "storage": s.storage, "duration_s": round(s.duration_s, 1),
                   "messages": sum(t.info.count for t in s.topics.values()),
                   "library_s_median": round(statistics.median(times), 3),
                   "command_wall_s": round(command_s, 3), "load_average_before": round(load, 2)}
            print(json.dumps(row), flush=True)
            rows.append(row)
    doc = {
        "bench": "init_pipeline",
        "command": "python -m bench.bench_init_pipeline " + " ".join(sys.argv[1:]),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "python": platform.python_version(),
        "target_s": TARGET_S,
        "library_s_max": max(r["library_s_median"] for r in rows),
        "command_wall_s_max": max(r["command_wall_s"] for r in rows),
        "results": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
