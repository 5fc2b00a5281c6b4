"""`make bench`: run every benchmark in one go on this machine, collect bench/results.json.

Each ``bench/bench_<name>.py`` is run as its own process, ``python -m bench.bench_<name>`` (so
its peak memory is its own, measured with ``wait4``) and writes ``bench/results/<name>.json``.
This script gathers them into ``bench/results.json`` with the command, wall time and peak RSS of
each, and prints one table. Absolute times vary between machines; the ratios are what count.

    python -m bench.run                    # every benchmark (what `make bench` runs)
    python -m bench.run nav seeds          # some of them; the others' entries are kept
    python -m bench.run --collect [NAMES]  # no run: gather the results/<name>.json written by
                                           # benchmarks run one by one into results.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results"
# Order matters: later benchmarks reuse the bags and datasets the earlier ones leave in
# bench/_data (each benchmark's ``DATA`` folder).
ORDER = ["sim", "init_pipeline", "traction", "elevation", "visual", "precision", "dataset",
         "executor", "train", "outputs", "tf", "inputs", "seeds", "nav", "predict_map", "export",
         "scaling"]


def _run(name: str) -> dict[str, Any]:
    cmd = [sys.executable, "-m", f"bench.bench_{name}"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    rc = os.waitstatus_to_exitcode(status)
    out: dict[str, Any] = {"command": " ".join(["python", *cmd[1:]]), "exit_code": rc,
                           "wall_s": round(wall, 2),
                           "peak_rss_mb": round(usage.ru_maxrss / 1024, 1)}
    path = RESULTS / f"{name}.json"
    if rc == 0 and path.exists():
        out["results"] = json.loads(path.read_text())
    return out


def _flatten(prefix: str, obj: Any, rows: list[tuple[str, Any]]) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, rows)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            name = v.get("env", v.get("name", i)) if isinstance(v, dict) else i
            _flatten(f"{prefix}[{name}]", v, rows)
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        rows.append((prefix, obj))


def main(names: list[str]) -> int:
    RESULTS.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "python": platform.python_version()},
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "benchmarks": {},
    }
    failed = []
    for name in names:
        print(f"== bench {name}", flush=True)
        res = _run(name)
        report["benchmarks"][name] = res
        if res["exit_code"] != 0:
            failed.append(name)
    out_path = ROOT / "bench" / "results.json"
    if len(names) < len(ORDER) and out_path.exists():  # a partial rerun: keep the others
        old = json.loads(out_path.read_text()).get("benchmarks", {})
        report["benchmarks"] = {**{k: v for k, v in old.items() if k not in names},
                                **report["benchmarks"]}
    out_path.write_text(json.dumps(report, indent=2) + "\n")
    print()
    print(f"{'benchmark / figure':<58} {'value':>14}")
    print("-" * 73)
    for name, res in report["benchmarks"].items():
        # an entry gathered by --collect has no wall time or peak RSS of its own
        wall, rss = res.get("wall_s", "-"), res.get("peak_rss_mb", "-")
        print(f"{name + ': wall s / peak RSS MB':<58} {wall:>7} / {rss:<6}")
        rows: list[tuple[str, Any]] = []
        _flatten("", res.get("results", {}), rows)
        for key, val in rows:
            shown = f"{val:.4g}" if isinstance(val, float) else str(val)
            print(f"  {key[:56]:<56} {shown:>14}")
    print(f"\nwritten: {out_path}")
    if failed:
        print(f"failed: {', '.join(failed)}")
        return 1
    return 0


def collect(names: list[str]) -> int:
    """``--collect``: refresh bench/results.json from the results/<name>.json the benchmarks
    wrote when run one by one (each figure keeps the command and load average its script
    recorded); the wall time and peak RSS of an entry stay those of its last ``make bench`` run."""
    out_path = ROOT / "bench" / "results.json"
    report = json.loads(out_path.read_text()) if out_path.exists() else {
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "python": platform.python_version()}, "benchmarks": {}}
    for name in names:
        path = RESULTS / f"{name}.json"
        if not path.exists():
            continue
        entry = report["benchmarks"].setdefault(name, {
            "command": f"python -m bench.bench_{name}", "exit_code": 0})
        entry["results"] = json.loads(path.read_text())
        entry["collected"] = time.strftime("%Y-%m-%d %H:%M:%S %Z",
                                           time.gmtime(path.stat().st_mtime))
    report["collected"] = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    out_path.write_text(json.dumps(report, indent=2) + "\n")
    print(f"written: {out_path} ({len(report['benchmarks'])} benchmarks)")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", metavar="NAME",
                    help=f"Benchmarks to run (default: all, in this order: {' '.join(ORDER)}).")
    ap.add_argument("--collect", action="store_true",
                    help="Run nothing: gather the results/NAME.json into results.json.")
    args = ap.parse_args()
    unknown = [n for n in args.names if n not in ORDER]
    if unknown:
        ap.error(f"unknown benchmark {', '.join(unknown)} (known: {', '.join(ORDER)})")
    names = args.names or ORDER
    sys.exit(collect(names) if args.collect else main(names))
