"""De-duplication's cost side: rows per environment and a short training's time, one dataset
built both ways (``dataset.dedupe`` on and off), in one run.

    .venv/bin/python -m bench.bench_dedupe [--duration 30 --routes 3 --rounds 2]
    .venv/bin/python -m bench.bench_dedupe --bags demo/bags --encoder demo/encoders/mixed

Simulates ``--routes`` drives of ``--envs`` worlds (cached in bench/_data/dedupe/bags; or takes
``--bags DIR`` holding ``<env>-r<k>.mcap``), extracts them once and builds the dataset twice with
the same split (``--split``, default bag), with and without de-duplication. Then trains
``ctl-train continual --seq d1..dN --method METHODS --seeds 1 --budget quick`` on each,
alternating (off, on, on, off, ...: a trend in the machine's load falls on both), and records per
round the wall time and the CPU time (user + sys of the trainer and its workers). Without
``--encoder`` the pipeline is geometry only (topics.image=null, contacts.layers=[geo_trav]), as
in bench_dataset. Writes bench/results/dedupe.json.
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
from statistics import median
from typing import Any

from bench.procs import run_two_at_a_time
from ctl_data.datasets import open_dataset

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "bench" / "_data" / "dedupe"
RESULTS = ROOT / "bench" / "results" / "dedupe.json"


def _timed(argv: list[str]) -> tuple[float, float]:
    """Wall and CPU time (user + sys of the command and its children) of one command."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    subprocess.run(argv, cwd=ROOT, check=True, env=env, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def _shown(p: Path) -> str:
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else p.name


def simulate(envs: list[str], routes: int, duration: float) -> dict[str, list[Path]]:
    folder = DATA / "bags" / f"{duration:g}s"
    bags = {e: [folder / f"{e}-r{k}.mcap" for k in range(routes)] for e in envs}
    todo = [(e, k, b) for e, bs in bags.items() for k, b in enumerate(bs) if not b.exists()]
    folder.mkdir(parents=True, exist_ok=True)
    run_two_at_a_time([[sys.executable, "-m", "ctl_data.cli", "simulate", "--env", e,
                        "--route", str(k), "--duration", f"{duration:g}", "--seed", "0",
                        "--out", str(b), "--workers", "1"] for e, k, b in todo], ROOT)
    return bags


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", default="park,sand")
    ap.add_argument("--routes", type=int, default=3)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--bags", type=Path, help="folder of <env>-r<k>.mcap (else simulated)")
    ap.add_argument("--encoder", type=Path, help="encoder folder: the visual stage too")
    ap.add_argument("--split", default="bag")
    ap.add_argument("--methods", default="proposed")
    ap.add_argument("--rounds", type=int, default=2, help="trainings per dataset, alternating")
    args = ap.parse_args()
    envs = args.envs.split(",")
    if args.bags:
        bags = {e: sorted(args.bags.glob(f"{e}-r*.mcap")) for e in envs}
    else:
        bags = simulate(envs, args.routes, args.duration)
    sets = (["--set", f"visual.encoder={args.encoder}"] if args.encoder else
            ["--set", "topics.image=null", "--set", "contacts.layers=[geo_trav]"])
    env_args = [f"d{i + 1}=" + ",".join(map(str, bags[e])) for i, e in enumerate(envs)]
    work = DATA / "work"
    data = {d: DATA / "datasets" / f"dedupe-{d}" for d in ("off", "on")}
    build: dict[str, Any] = {}
    for d, out in data.items():
        wall, cpu = _timed([sys.executable, "-m", "ctl_data.cli", "build-dataset",
                            "--pipeline", "sim", *sets, "--set", f"dataset.split={args.split}",
                            "--set", f"dataset.dedupe={'true' if d == 'on' else 'false'}",
                            "--out", str(out), "--work", str(work), "--workers", "2",
                            "--overwrite", "-q", *env_args])
        card = open_dataset(out).card
        build[d] = {"wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "rows": {
            e: {"train": c["samples"]["train"], "val": c["samples"]["val"],
                "test": c["samples"]["test"], "extracted": c["rows"]["extracted"],
                "distinct": c["rows"]["distinct"]} for e, c in card["envs"].items()}}
        print(f"build dedupe={d}: {wall:.0f} s", flush=True)
    runs = DATA / "runs"
    train: dict[str, list[dict[str, float]]] = {"off": [], "on": []}
    order = [("off", "on") if r % 2 == 0 else ("on", "off") for r in range(args.rounds)]
    for r, pair in enumerate(order):
        for d in pair:
            shutil.rmtree(runs / f"{d}-{r}", ignore_errors=True)
            load = os.getloadavg()[0]
            wall, cpu = _timed([sys.executable, "-c", "from ctl_data.cli import train_app; "
                                "train_app()", "continual", "--data", str(data[d]), "--seq",
                                f"d1..d{len(envs)}", "--method", args.methods, "--seeds", "1",
                                "--budget", "quick", "--out", str(runs), "--run-id",
                                f"{d}-{r}", "--workers", "1", "-q"])
            train[d].append({"wall_s": round(wall, 1), "cpu_s": round(cpu, 1),
                             "load_average_1min_before": round(load, 2)})
            print(f"train dedupe={d} round {r}: {wall:.0f} s wall, {cpu:.0f} s CPU", flush=True)
    rows = {d: sum(v["train"] for v in build[d]["rows"].values()) for d in build}
    med = {d: {k: median(x[k] for x in train[d]) for k in ("wall_s", "cpu_s")} for d in train}
    result = {
        "what": f"{len(envs)} environments ({', '.join(envs)}) x {len(bags[envs[0]])} drives"
                + (f" x {args.duration:g} s" if not args.bags else "")
                + f", split {args.split}; dataset built with dataset.dedupe off and on; "
                f"ctl-train continual --method {args.methods} --seeds 1 --budget quick on each, "
                f"{args.rounds} round(s) alternating",
        "bags": {e: [_shown(b) for b in bs] for e, bs in bags.items()},
        "visual": bool(args.encoder),
        "build": build,
        "train_rows": rows,
        "train_rows_ratio_off_over_on": round(rows["off"] / max(rows["on"], 1), 2),
        "train": train,
        "train_median": med,
        "train_cpu_ratio_off_over_on": round(med["off"]["cpu_s"] / max(med["on"]["cpu_s"], 1e-9),
                                             2),
        "train_wall_ratio_off_over_on": round(
            med["off"]["wall_s"] / max(med["on"]["wall_s"], 1e-9), 2),
        "note": "the machine is shared (load average per run): compare CPU times; the quick "
                "budget runs a fixed number of epochs at most, so its time follows the rows",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "platform": platform.platform()},
        "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: result[k] for k in ("train_rows", "train_median",
                                             "train_cpu_ratio_off_over_on")}, indent=2))


if __name__ == "__main__":
    main()
