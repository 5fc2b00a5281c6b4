"""Dataset speed: five simulated bags -> `ctl-data build-dataset` (extract + split + write).

    .venv/bin/python -m bench.bench_dataset [--duration 120] [--visual ENCODER_DIR]

Simulates one bag per environment (park, gravel, sand, bikepath, forest; cached in
bench/_data/dataset/bags), then times `ctl-data build-dataset` as a user runs it, each time into
a fresh extraction folder: with --workers 1, with --workers 2, and a rerun of the latter (every
extraction cached: the split and write alone). Per stage it sums the manifests' timing_s over
the bags. By default the pipeline is geometry only (topics.image=null, contacts.layers =
[geo_trav]): the visual stage needs a trained encoder (--visual DIR, e.g. from `ctl-train
encoder`) and runs a ViT on every image. Writes bench/results/dataset.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from bench.procs import run_two_at_a_time
from ctl_data.datasets import open_dataset

ROOT = Path(__file__).resolve().parent.parent

BIN = Path(sys.executable).parent
DATA = ROOT / "bench" / "_data" / "dataset"
ENVS = ["park", "gravel", "sand", "bikepath", "forest"]


def _ctl(args: list[str]) -> tuple[float, float]:
    """Wall time and CPU time (user + sys of the command and its workers) of one command."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([str(BIN / "ctl-data"), *args], cwd=ROOT, check=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def simulate(duration: float) -> list[Path]:
    bags = [DATA / "bags" / f"{e}_{duration:g}s_seed0.mcap" for e in ENVS]
    todo = [(e, b) for e, b in zip(ENVS, bags, strict=True) if not b.exists()]
    run_two_at_a_time([[str(BIN / "ctl-data"), "simulate", "--env", e, "--duration",
                        f"{duration:g}", "--seed", "0", "--out", str(b), "--workers", "1"]
                       for e, b in todo], ROOT)  # one render process per core
    return bags


def stage_times(work: Path) -> dict[str, float]:
    total: dict[str, float] = {}
    for m in sorted(work.glob("*/manifest.json")):
        for k, v in json.loads(m.read_text()).get("timing_s", {}).items():
            if isinstance(v, (int, float)):  # not "worker" (where it ran)
                total[k] = round(total.get(k, 0.0) + v, 3)
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--visual", help="encoder folder: run the visual stage too")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "dataset.json"))
    args = ap.parse_args()
    t0 = time.perf_counter()
    fresh_bags = not all((DATA / "bags" / f"{e}_{args.duration:g}s_seed0.mcap").exists()
                         for e in ENVS)
    bags = simulate(args.duration)
    sim_s = time.perf_counter() - t0 if fresh_bags else None
    sets = (["--set", f"visual.encoder={args.visual}"] if args.visual else
            ["--set", "topics.image=null", "--set", "contacts.layers=[geo_trav]"])
    env_args = [f"d{i + 1}={b}" for i, b in enumerate(bags)]
    runs: dict[str, Any] = {}
    for name, workers, fresh in [("workers_1", 1, True), ("workers_2", 2, True),
                                 ("workers_2_cached", 2, False)]:
        work = DATA / ("work_w1" if workers == 1 else "work_w2")
        out = DATA / "datasets" / name
        if fresh:
            shutil.rmtree(work, ignore_errors=True)
        load0 = os.getloadavg()[0]
        wall, cpu = _ctl(["build-dataset", "--pipeline", "sim", *sets, "--out", str(out),
                     "--work", str(work), "--workers", str(workers), "--overwrite", "-q",
                     *env_args])
        card = open_dataset(out).card
        runs[name] = {
            "wall_s": round(wall, 2),
            "cpu_s": round(cpu, 2),
            # cpu / wall: how many cores the run got (2 at most here; less when others load it)
            "cores_used": round(cpu / wall, 2),
            "stage_s_summed_over_bags": stage_times(work) if fresh else "cached",
            "samples": {e: c["samples"] for e, c in card["envs"].items()},
            "load_average_1min_before": round(load0, 2),
        }
        print(f"{name}: {wall:.1f} s", flush=True)
    w1, w2 = runs["workers_1"]["wall_s"], runs["workers_2"]["wall_s"]
    result = {
        "what": f"{len(bags)} simulated bags x {args.duration:g} s -> ctl-data build-dataset "
                f"({'with' if args.visual else 'without'} the visual stage)",
        "bags": [str(b.relative_to(ROOT)) for b in bags],
        "bag_mb": [round(b.stat().st_size / 1e6, 1) for b in bags],
        "simulate_s": round(sim_s, 1) if sim_s is not None else "bags cached",
        "runs": runs,
        "speedup_workers_2": round(w1 / w2, 2),
        "note": "wall times depend on what else runs on the machine: compare cores_used and "
                "load_average_1min_before between runs",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "platform": platform.platform()},
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
