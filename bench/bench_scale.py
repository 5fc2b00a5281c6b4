"""Scale held (issue 30): peak memory against the size of the input, at sizes beyond
``bench_scaling``'s.

    python -m bench.bench_scale --only continual --rows 20000 200000 1000000
    python -m bench.bench_scale --only extract --seconds 120 3600
    python -m bench.bench_scale --only dataset --bags 1 10 50
    python -m bench.bench_scale --only smoother --states 1200 6000 18000 36000

Every point is its own child process (:func:`bench.bench_scaling.measure`: wall, CPU, peak
RSS via ``os.wait4``), run with ``nice``; the machine is shared, so wall times are noisy and
the memory figures are the point.

- ``continual``: ``run_continual`` (``wvn``, 1 seed, d1..d2, 1 epoch of T, batch 4096) on
  synthetic datasets of ``--rows`` rows in all (two environments): the curve of peak RSS
  against rows, its slope per value (row x column) and intercept, which calibrate
  :mod:`ctl_data.train.footprint`; then the refusal of a run whose estimate exceeds the memory
  available (the largest dataset against a fraction of the memory it needed), before training.
- ``extract``: ``ctl-data extract`` (geometry: ``traction,elevation,snapshots``) of simulated
  ``park`` bags of ``--seconds`` (camera 160x90): peak RSS of the longest against the shortest
  (target 1.2x).
- ``smoother``: what the traction stage holds at once: ``run_ekf`` + ``rts_smooth`` (the
  whole series in memory) against ``filter_and_smooth`` (the same bits, bounded: the filter
  pass and the cyclic reduction on temporary files) on ``--states`` synthetic states (10 per
  second of bag at the default ``traction.rate_hz``), each in a child: the bytes
  ``tracemalloc`` traces at the peak (and held after the filter pass / the result), per state.
- ``dataset``: ``ctl-data build-dataset`` (geometry, ``contacts.layers=[geo_trav]``, one
  worker) over ``--bags`` simulated 30 s bags (seeds 0, 1, ...; dealt over up to five
  environments) into an empty ``--work``: peak RSS against bags.

Writes ``bench/results/scale_<part>.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

from bench.bench_scaling import DATA, PY, RESULTS, ROOT, measure, sim_bag

CONTINUAL_CHILD = """
import sys
from pathlib import Path
from pathlib import Path
from ctl_data.datasets import open_dataset
from ctl_data.train.config import build_train_config
from ctl_data.train.continual import RunRequest, run_continual
data, out = Path(sys.argv[1]), Path(sys.argv[2])
cfg = build_train_config("quick", ["train.batch_size=4096", "train.t_budget.max_epochs=1",
                                   "train.t_budget.check_every=1", "train.t_budget.patience=1000"])
run_continual(RunRequest(data, ["d1", "d2"], ["wvn"], [0], cfg, out=out, run_id="scale",
                         workers=1))
"""

MAKE_DATA = """
import sys
from pathlib import Path
from ctl_data.datasets.synthetic import make_synthetic_dataset
make_synthetic_dataset(sys.argv[1], envs=2, n=int(sys.argv[2]) // 2, seed=0)
"""


SMOOTHER_CHILD = """
import sys, time, tracemalloc
import numpy as np
from ctl_data.config import TractionConfig
from ctl_data.traction.filter import run_ekf, rts_smooth
from ctl_data.traction.smoother import filter_and_smooth
n, how = int(sys.argv[1]), sys.argv[2]
rng = np.random.default_rng(0)
meas = np.cumsum(rng.normal(size=(n, 5)) * 0.01, axis=0)
cmd, obs = rng.uniform(-0.5, 0.5, size=(n, 2)), rng.random((n, 2)) > 0.2
tracemalloc.start()
t0 = time.process_time()
if how == "in_memory":
    fp = run_ekf(meas, cmd, obs, TractionConfig())
    held = tracemalloc.get_traced_memory()[0]
    xs, ps = rts_smooth(fp)
else:
    fs = filter_and_smooth(meas, cmd, obs, TractionConfig())
    held = tracemalloc.get_traced_memory()[0]  # the result: 4 arrays (n, 7)
print(held, tracemalloc.get_traced_memory()[1], time.process_time() - t0)
"""


def _save(part: str, value: dict[str, Any]) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    value = {**value, "bench_command": "python -m bench.bench_scale " + " ".join(sys.argv[1:]),
             "machine": "shared (2 cores for 8 engineers); run with nice -n 10"}
    (RESULTS / f"scale_{part}.json").write_text(json.dumps(value, indent=2) + "\n")


def _nice(cmd: list[str]) -> list[str]:
    return ["nice", "-n", "10", *cmd]


def bench_continual(rows: list[int]) -> dict[str, Any]:
    from ctl_data.datasets import open_dataset
    from ctl_data.errors import DatasetError
    from ctl_data.train import footprint

    runs: list[dict[str, Any]] = []
    env = {"PYTHONPATH": str(ROOT)}
    width = 0
    for n in rows:
        base = DATA / "scale" / f"rows{n}"
        shutil.rmtree(base, ignore_errors=True)
        base.mkdir(parents=True)
        measure(_nice([PY, "-c", MAKE_DATA, str(base / "data"), str(n)]), env=env)
        card = open_dataset(base / "data")
        width = len(card.phi_columns) + len(card.v_columns) + len(card.label_columns)
        m = measure(_nice([PY, "-c", CONTINUAL_CHILD, str(base / "data"), str(base / "runs")]),
                    env=env)
        est, _ = footprint.need_bytes(card, ["d1", "d2"])
        m.update({"rows": n, "values": n * width, "estimate_mb": round(est / 1e6, 1)})
        runs.append(m)
        print(f"continual {n} rows: wall {m['wall_s']} s, peak RSS {m['peak_rss_mb']} MB "
              f"(estimate {m['estimate_mb']} MB)", flush=True)
        _save("continual", {"runs": runs, "partial": True})
    x = np.array([r["values"] for r in runs], float)
    y = np.array([r["peak_rss_mb"] for r in runs], float) * 1024 * 1024
    slope, icpt = (np.polyfit(x, y, 1) if len(runs) > 1 else (float("nan"), float("nan")))
    big = DATA / "scale" / f"rows{max(rows)}" / "data"
    card = open_dataset(big)
    peak = max(r["peak_rss_mb"] for r in runs) * 1024 * 1024
    try:
        footprint.check_fits(card, ["d1", "d2"], available=peak / 2)
        refusal = None
    except DatasetError as err:
        refusal = str(err).replace(str(big), "DATA")
    out = {"method": "wvn", "seeds": 1, "envs": 2, "epochs_t": 1, "batch_size": 4096,
           "values_per_row": width, "runs": runs,
           "fit": {"bytes_per_value": round(float(slope), 2),
                   "intercept_mb": round(float(icpt) / 1024 / 1024, 1)},
           "footprint_constants": {"BYTES_PER_VALUE": footprint.BYTES_PER_VALUE,
                                   "BASE_BYTES": footprint.BASE_BYTES},
           "estimate_covers_measured": all(r["estimate_mb"] >= r["peak_rss_mb"] * 1.048576
                                           for r in runs),
           "refusal_at_half_the_measured_peak": refusal}
    _save("continual", out)
    return out


def bench_extract(seconds: list[float]) -> dict[str, Any]:
    runs = []
    for s in seconds:
        bag = sim_bag(s, 0, (160, 90))
        out = DATA / "scale" / f"extract_{int(s)}"
        shutil.rmtree(out, ignore_errors=True)
        m = measure(_nice([PY, "-m", "ctl_data.cli", "extract", str(bag), "--out", str(out),
                           "--stages", "traction,elevation,snapshots", "--quiet"]))
        m["bag_s"] = s
        runs.append(m)
        print(f"extract {s:g} s: wall {m['wall_s']} s, peak RSS {m['peak_rss_mb']} MB",
              flush=True)
        _save("extract", {"runs": runs, "partial": True})
    by = sorted(runs, key=lambda r: r["bag_s"])
    for r in runs:
        r["peak_rss_ratio_to_shortest"] = round(r["peak_rss_mb"] / by[0]["peak_rss_mb"], 3)
    out = {"kind": "geometry (traction, elevation, snapshots)", "camera": [160, 90],
           "runs": runs, "peak_rss_ratio_longest_to_shortest":
               round(by[-1]["peak_rss_mb"] / by[0]["peak_rss_mb"], 3), "target": 1.2}
    _save("extract", out)
    return out


def bench_smoother(states: list[int]) -> dict[str, Any]:
    import subprocess

    runs = []
    for n in states:
        run: dict[str, Any] = {"states": n, "bag_s_at_10_hz": n / 10}
        for how in ("in_memory", "bounded"):  # alternating, each in its own child
            out = subprocess.run(_nice([PY, "-c", SMOOTHER_CHILD, str(n), how]), cwd=ROOT,
                                 check=True, capture_output=True, text=True,
                                 env={**os.environ, "PYTHONPATH": str(ROOT)})
            held, peak, cpu = (float(v) for v in out.stdout.split())
            run[how] = {"held_mb": round(held / 1e6, 1), "peak_mb": round(peak / 1e6, 1),
                        "peak_bytes_per_state": round(peak / n), "cpu_s": round(cpu, 2)}
            print(f"smoother {n} states, {how}: held {held / 1e6:.1f} MB, peak "
                  f"{peak / 1e6:.1f} MB, cpu {cpu:.2f} s", flush=True)
        runs.append(run)
    out = {"what": "tracemalloc peak of the traction filter + smoother on synthetic inputs "
                   "(default traction config); in_memory: run_ekf + rts_smooth, the whole "
                   "series at once (held: the filter pass); bounded: "
                   "traction.smoother.filter_and_smooth, the same bits (held: its result, "
                   "4 arrays (n, 7))", "runs": runs}
    _save("smoother", out)
    return out


def _envs(bags: list[Path], envs: int = 5) -> list[str]:
    """``dE=BAG,BAG,...``: the bags dealt round robin over at most ``envs`` environments."""
    return [f"d{e + 1}=" + ",".join(str(b) for b in bags[e::envs])
            for e in range(min(envs, len(bags)))]


def bench_dataset(counts: list[int]) -> dict[str, Any]:
    bags = [sim_bag(30, i, (160, 90)) for i in range(max(counts))]
    runs = []
    for k in counts:
        out, work = DATA / "scale" / f"ds_n{k}", DATA / "scale" / f"work_n{k}"
        shutil.rmtree(out, ignore_errors=True)
        shutil.rmtree(work, ignore_errors=True)
        m = measure(_nice([PY, "-m", "ctl_data.cli", "build-dataset", "--pipeline", "sim",
                           "--set", "topics.image=null", "--set", "contacts.layers=[geo_trav]",
                           "--out", str(out), "--work", str(work), "-q", "--workers", "1",
                           *_envs(bags[:k])]))
        m["bags"] = k
        runs.append(m)
        print(f"build-dataset {k} bags: wall {m['wall_s']} s, peak RSS {m['peak_rss_mb']} MB",
              flush=True)
        _save("dataset", {"runs": runs, "partial": True})
    by = sorted(runs, key=lambda r: r["bags"])
    out = {"bag_s": 30, "camera": [160, 90], "runs": runs,
           "peak_rss_ratio_most_to_fewest": round(by[-1]["peak_rss_mb"] / by[0]["peak_rss_mb"],
                                                  3)}
    _save("dataset", out)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=["continual", "extract", "dataset", "smoother"],
                    required=True)
    ap.add_argument("--rows", type=int, nargs="+", default=[20000, 200000, 1000000])
    ap.add_argument("--seconds", type=float, nargs="+", default=[120, 3600])
    ap.add_argument("--bags", type=int, nargs="+", default=[1, 10, 50])
    ap.add_argument("--states", type=int, nargs="+", default=[1200, 6000, 18000, 36000])
    a = ap.parse_args(argv)
    if a.only == "continual":
        bench_continual(a.rows)
    elif a.only == "extract":
        bench_extract(a.seconds)
    elif a.only == "smoother":
        bench_smoother(a.states)
    else:
        bench_dataset(a.bags)


if __name__ == "__main__":
    main()
