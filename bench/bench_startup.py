"""Extraction start-up: the whole ``ctl-data extract`` of one simulated bag with the visual stage,
the code before (a git revision) and after (this checkout), alternating, in one run.

    .venv/bin/python -m bench.bench_startup [--bag BAG] [--encoder ENCODER_DIR] [--before REV]
        [--rounds 3]

Without ``--bag`` it first simulates the 60 s park bag (``ctl-data simulate --env park --duration
60``, seed 0) into a temporary folder (not timed); ``--encoder`` defaults to the demo's
(``demo/encoders/mixed``, ``make demo`` trains it). Each run is the command a user types
(``python -m ctl_data.cli extract BAG --out DIR --set visual.encoder=ENCODER``, a fresh output
folder), ``--before``'s ``ctl_data`` (``git archive``) first on the path for the before side.
Records per run the wall time, the real-time factor (bag seconds / wall), the CPU time of the
process and its children (``wait4``) and the load average; then ``python -m
tools.compare_outputs`` over the first before and after folders (the outputs must be the same).
The machine may be shared: wall times then mean little on their own, the ratio of the
alternating sides and the CPU times say more. Prints one line per side with the median
real-time factor and writes ``bench/results/startup.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.bench_step import export
from ctl_data.bags import bag_info

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results" / "startup.json"


def run_extract(src: Path, bag: Path, out: Path, encoder: Path) -> dict[str, Any]:
    cmd = [sys.executable, "-c",
           f"import sys; sys.path.insert(0, {str(src)!r}); from ctl_data.cli import data_app; "
           f"sys.argv = ['ctl-data', 'extract', {str(bag)!r}, '--out', {str(out)!r}, "
           f"'--set', 'visual.encoder={encoder}', '-q']; data_app()"]
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(src)})
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status):
        raise SystemExit(f"extract failed: {cmd}")
    return {"wall_s": round(wall, 2), "cpu_s": round(usage.ru_utime + usage.ru_stime, 2),
            "loadavg_before_after": [round(x, 2) for x in (*load0, *os.getloadavg())]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bag", type=Path, default=None,
                    help="Default: simulate the 60 s park bag (seed 0) first.")
    ap.add_argument("--encoder", type=Path, default=ROOT / "demo" / "encoders" / "mixed")
    ap.add_argument("--before", default="7c3a3b5", help="The revision before the change.")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    sides: dict[str, list[dict[str, Any]]] = {"before": [], "after": []}
    with tempfile.TemporaryDirectory() as tmp:
        if args.bag is None:
            args.bag = Path(tmp) / "park60.mcap"
            subprocess.run([sys.executable, "-m", "ctl_data.cli", "-q", "simulate", "--env",
                            "park", "--duration", "60", "--seed", "0", "--out", str(args.bag)],
                           cwd=ROOT, check=True)
        info = bag_info(args.bag)
        seconds = (info.end_ns - info.start_ns) / 1e9
        srcs = {"before": export(args.before, Path(tmp) / "src"), "after": ROOT}
        for k in range(args.rounds):
            for side in (("before", "after") if k % 2 == 0 else ("after", "before")):
                res = run_extract(srcs[side], args.bag.resolve(), Path(tmp) / f"{side}-{k}",
                                  args.encoder.resolve())
                res["real_time_factor"] = round(seconds / res["wall_s"], 2)
                sides[side].append(res)
                print(f"round {k} {side}: {res}", flush=True)
        cmp = subprocess.run([sys.executable, "-m", "tools.compare_outputs",
                              str(Path(tmp) / "before-0"), str(Path(tmp) / "after-0")],
                             cwd=ROOT, capture_output=True, text=True)
    med = {s: statistics.median(r["wall_s"] for r in v) for s, v in sides.items()}
    cpu = {s: statistics.median(r["cpu_s"] for r in v) for s, v in sides.items()}
    load = [x for v in sides.values() for r in v for x in r["loadavg_before_after"][::3]]
    out = {"command": f"python -m bench.bench_startup --before {args.before} "
                      f"--rounds {args.rounds}",
           "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "cpus": os.cpu_count(),
           "nice": os.nice(0), "bag_seconds": round(seconds, 1), "before": args.before,
           "runs": sides, "median_wall_s": med, "median_cpu_s": cpu,
           "median_real_time_factor": {s: round(seconds / w, 2) for s, w in med.items()},
           "wall_ratio_before_over_after": round(med["before"] / med["after"], 3),
           "cpu_ratio_before_over_after": round(cpu["before"] / cpu["after"], 3),
           "loadavg_1min_range": [min(load), max(load)],
           "outputs_same": cmp.returncode == 0,
           "compare_outputs_tail": cmp.stdout.strip().splitlines()[-3:]}
    print(json.dumps(out, indent=1), flush=True)
    for side in ("before", "after"):
        print(f"{side:6s}: median wall {med[side]:.2f} s = {seconds / med[side]:.2f}x real time "
              f"({seconds:.0f} s bag), median CPU {cpu[side]:.2f} s", flush=True)
    print(f"before/after: wall {out['wall_ratio_before_over_after']}x, CPU "
          f"{out['cpu_ratio_before_over_after']}x; load average {min(load)}-{max(load)}; "
          f"outputs the same: {out['outputs_same']}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
