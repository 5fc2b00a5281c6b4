"""Cost of the output safety of issue 16: fsync around every rename, the output lock, content
hashes.

    .venv/bin/python -m bench.bench_outputs [--files 300] [--reps 5]

Side by side in one process, alternating (A B A B ...), median of ``--reps``:
- ``--files`` small JSON files written with :func:`ctl_data.atomic.atomic_write_json`, with the
  fsyncs (as shipped) and with them turned off (the writes of before, less the rename);
- a synthetic dataset (3 environments x 2000 rows) written through the real writer, same pair;
- taking and releasing :func:`ctl_data.locks.output_lock` (per call);
- :func:`ctl_data.atomic.file_sha256` throughput (MB/s) on a 64 MB file (what a cache check
  reads per product file, once per rerun).

Writes bench/results/outputs.json. Times on a loaded shared machine vary: the load average is
recorded at the start and the end.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import ctl_data.atomic as atomic
from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.locks import output_lock

ROOT = Path(__file__).resolve().parent.parent


def _timed(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _pair(work: Path, reps: int, body: Callable[[Path], object]) -> dict[str, float]:
    """Median seconds of ``body`` with fsync (shipped) and without, alternating."""
    real = atomic._fsync
    times: dict[str, list[float]] = {"fsync": [], "no_fsync": []}
    for i in range(reps):
        for mode in ("fsync", "no_fsync"):
            d = work / f"{mode}-{i}"
            atomic._fsync = real if mode == "fsync" else (lambda *a, **k: None)  # type: ignore[assignment]
            try:
                times[mode].append(_timed(lambda d=d: body(d)))  # type: ignore[misc]
            finally:
                atomic._fsync = real  # type: ignore[assignment]
            shutil.rmtree(d, ignore_errors=True)
    a, b = statistics.median(times["fsync"]), statistics.median(times["no_fsync"])
    return {"fsync_s": round(a, 4), "no_fsync_s": round(b, 4), "ratio": round(a / b, 2)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", type=int, default=300)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "outputs.json"))
    args = ap.parse_args()
    load0 = os.getloadavg()
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-outputs-") as tmp:
        work = Path(tmp)

        def small(d: Path) -> None:
            for i in range(args.files):
                atomic.atomic_write_json(d / f"f{i}.json", {"i": i, "x": [1.0, 2.0]})

        results["small_json_files"] = {"files": args.files, **_pair(work, args.reps, small)}
        results["synthetic_dataset"] = {
            "envs": 3, "rows_per_env": 2000,
            **_pair(work, args.reps,
                    lambda d: make_synthetic_dataset(d / "data", envs=3, n=2000, seed=0))}
        n = 200
        t = _timed(lambda: [_lock_once(work / "out") for _ in range(n)])
        results["output_lock"] = {"cycles": n, "ms_per_cycle": round(1000 * t / n, 3)}
        big = work / "big.bin"
        big.write_bytes(os.urandom(64 << 20))
        secs = statistics.median(_timed(lambda: atomic.file_sha256(big)) for _ in range(3))
        results["sha256"] = {"mb": 64, "mb_per_s": round(64 / secs, 1)}
    report = {"bench": "outputs", "command": " ".join(["python", "-m", "bench.bench_outputs",
                                                          *sys.argv[1:]]),
              "cpu_count": os.cpu_count(), "python": platform.python_version(),
              "load_average_at_start": [round(x, 2) for x in load0],
              "load_average_at_end": [round(x, 2) for x in os.getloadavg()], **results}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    return 0


def _lock_once(folder: Path) -> None:
    with output_lock(folder, "bench"):
        pass


if __name__ == "__main__":
    sys.exit(main())
