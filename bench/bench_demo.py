"""`make demo` on a fresh clone, setup included, against the 10-minute target (issue 31).

    python -m bench.bench_demo [--dest $TMPDIR/ctl-demo-clone] [--make-args 'DEMO_ARGS=...']

Clones this repository's committed HEAD into ``--dest`` (removed first), runs ``make demo`` there
(its own ``.venv`` from scratch: ``setup-run``, then the demo) and records the wall time, the CPU
time of the whole process tree (user + system, ``wait4``: every child is reaped), the peak RSS of
the largest process, the demo's own step times (``demo/steps.json``), the setup time (the wall
time before the demo's first step) and the load average before and after. Writes
``bench/results/demo.json``; the clone is left in place (``demo/report.md``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from experiments.paths import shown

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results"
TARGET_S = 10 * 60


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dest", type=Path, default=Path(tempfile.gettempdir()) / "ctl-demo-clone")
    ap.add_argument("--make-args", default="", help="Extra make arguments (e.g. DEMO_ARGS=...).")
    args = ap.parse_args()
    shutil.rmtree(args.dest, ignore_errors=True)
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                          text=True, check=True).stdout.strip()
    subprocess.run(["git", "clone", "-q", str(ROOT), str(args.dest)], check=True)
    la = [round(x, 2) for x in os.getloadavg()]
    cmd = ["make", "demo", *args.make_args.split()]
    t0 = time.perf_counter()
    with open(args.dest / "make.log", "wb") as logf:
        proc = subprocess.Popen(cmd, cwd=args.dest, stdout=logf, stderr=subprocess.STDOUT)
        _, status, ru = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    rc = os.waitstatus_to_exitcode(status)
    res: dict[str, Any] = {
        "command": f"git clone -q . {shown(args.dest)} && cd {shown(args.dest)} && "
                   f"{' '.join(cmd)}",
        "bench_command": "python -m bench.bench_demo " + " ".join(sys.argv[1:]),
        "commit": head, "exit_code": rc, "wall_s": round(wall, 1),
        "wall_min": round(wall / 60, 2), "target_min": TARGET_S / 60,
        "cpu_s": round(ru.ru_utime + ru.ru_stime, 1),
        "peak_rss_mb_largest_process": round(ru.ru_maxrss / 1024, 1),
        "load_avg_before": la, "load_avg_after": [round(x, 2) for x in os.getloadavg()],
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }
    steps_file = args.dest / "demo" / "steps.json"
    if steps_file.exists():
        st = json.loads(steps_file.read_text())
        res["steps"] = [{"step": s["step"], "seconds": s["seconds"]} for s in st["steps"]]
        res["report_s"] = st["report_s"]
        res["demo_total_s"] = st["total_s"]
        res["setup_s"] = round(wall - st["total_s"], 1)  # make's setup-run before the demo
    res["within_target"] = rc == 0 and "steps" in res and wall <= TARGET_S
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "demo.json").write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=2))
    return 0 if rc == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
