"""The transform buffer (ctl_data/tf.py): lookups per second, vectorised over stamps.

    python -m bench.bench_tf            # 100k stamps, best of 5, one thread

Tree (a robot as recorded): ``map -> odom`` dynamic at 1 Hz, ``odom -> base_footprint`` dynamic at
50 Hz (10 min: 30k samples), ``base_footprint -> base_link -> laser_mount -> laser`` static. Three
lookups of 100k random stamps inside the span, each one call with the stamp array: ``map <-
laser`` (5 links, 2 dynamic), ``odom <- base_footprint`` (1 dynamic link), ``base_footprint <-
laser`` (static, folded once). For comparison the same chain one stamp per Python call (1000
stamps). Target (issue 13): >= 100k lookups/s vectorised. Also: every stamp of the real Neato
bag ``drive_square`` (its clouds' stamps, frame ``odom``, looked up into ``base_footprint``), when
``../shared/realdata`` is there. Writes ``bench/results/tf.json`` with the load average.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from ctl_data.bags import open_bag
from ctl_data.bags.decode import header_or_log_ns
from ctl_data.frames import transform_matrix
from ctl_data.tf import TransformBuffer

ROOT = Path(__file__).resolve().parent.parent

NEATO = ROOT.parent / "shared" / "realdata" / "neato" / "drive_square"
N = 100_000


def _yaw_q(yaw: np.ndarray) -> np.ndarray:
    return np.stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)], 1)


def _tree(seconds: float = 600.0) -> TransformBuffer:
    rng = np.random.default_rng(0)
    tf = TransformBuffer("bench")
    t1 = np.arange(0, int(seconds) + 1) * 1_000_000_000
    tf.add_samples("map", "odom", t1, rng.normal(0, 0.1, (len(t1), 3)),
                   _yaw_q(rng.normal(0, 0.05, len(t1))))
    t50 = np.arange(0, int(seconds * 50) + 1) * 20_000_000
    tf.add_samples("odom", "base_footprint", t50, np.cumsum(rng.normal(0, 0.01, (len(t50), 3)), 0),
                   _yaw_q(np.cumsum(rng.normal(0, 0.01, len(t50)))))
    tf.set_static("base_footprint", "base_link", transform_matrix((0, 0, 0.1), (0, 0, 0, 1)))
    tf.set_static("base_link", "laser_mount", transform_matrix((0.2, 0, 0.3), (0, 0, 0.1, 1)))
    tf.set_static("laser_mount", "laser", transform_matrix((0, 0, 0.05), (0, 0, 1, 0)))
    return tf


def _best(fn: Any, repeat: int = 5) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> int:
    load0 = list(os.getloadavg())
    tf = _tree()
    rng = np.random.default_rng(1)
    stamps = np.sort(rng.integers(0, 600 * 1_000_000_000, N))
    res: dict[str, Any] = {"command": "python -m bench.bench_tf", "stamps": N,
                           "load_average_before": load0}
    for name, (target, source) in {"map<-laser (5 links, 2 dynamic)": ("map", "laser"),
                                   "odom<-base_footprint (1 dynamic)": ("odom", "base_footprint"),
                                   "base_footprint<-laser (static)": ("base_footprint", "laser"),
                                   }.items():
        s = _best(lambda t=target, so=source: tf.lookup(t, so, stamps))
        res[name] = {"seconds": round(s, 4), "lookups_per_s": round(N / s)}
    few = stamps[:: N // 1000]
    s = _best(lambda: [tf.lookup("map", "laser", int(t)) for t in few], repeat=3)
    res["map<-laser one stamp per call"] = {"stamps": len(few), "seconds": round(s, 4),
                                            "lookups_per_s": round(len(few) / s)}
    if NEATO.exists():
        t0 = time.perf_counter()
        real = TransformBuffer(str(NEATO))
        cloud_ns = []
        with open_bag(NEATO) as bag:
            for topic, _, log_ns, msg in bag.messages(["/tf", "/tf_static",
                                                       "/projected_stable_scan"]):
                if topic == "/projected_stable_scan":
                    cloud_ns.append(header_or_log_ns(msg, log_ns))
                else:
                    real.add_message(msg, topic, static=topic == "/tf_static", log_ns=log_ns)
        read_s = time.perf_counter() - t0
        first, last = real.span("base_laser_link", "odom") or (0, 0)
        ok = np.array([c for c in cloud_ns if first <= c <= last], dtype=np.int64)
        s = _best(lambda: real.lookup("base_laser_link", "odom", ok))
        res["neato drive_square"] = {"read_tf_s": round(read_s, 3), "frames": len(real.frames),
                                     "clouds": len(cloud_ns), "clouds_inside_tf": len(ok),
                                     "seconds": round(s, 5), "lookups_per_s": round(len(ok) / s)}
    res["load_average_after"] = list(os.getloadavg())
    out = ROOT / "bench" / "results" / "tf.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
