"""Bad inputs answer at once: how long `ctl-data` takes to refuse them, and what a real gap gives.

    .venv/bin/python -m bench.bench_inputs [--duration 40]

Simulates one park bag (cached in bench/_data/inputs), then writes three copies of it: the 100th
odometry header stamp 10 years ahead, the same 1 day ahead, and every message after 20 s moved
1 h later (a real gap). Times `ctl-data extract` (geometry only: traction, elevation, snapshots,
contacts) on each and on the bag itself, and `ctl-data info` on a 464-byte pipeline of nested
aliases ("billion laughs", loaded through --pipeline). Records exit codes, the error line, the
snapshots and samples of each extraction, and the load average, in bench/results/inputs.json.
Issue 16 measured the old code: 10 years ahead never ended, 1 day took 100 s before the error,
the 1 h gap gave one snapshot every 0.5 s across it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from ctl_data.bags.writer import McapBagWriter

ROOT = Path(__file__).resolve().parent.parent

BIN = Path(sys.executable).parent
DATA = ROOT / "bench" / "_data" / "inputs"
NS = 1_000_000_000
GEOMETRY = ["--stages", "traction,elevation,snapshots,contacts", "--set",
            "contacts.layers=[geo_trav]", "-q"]


def shifted(msg: Any, seconds: int) -> Any:
    header = getattr(msg, "header", None)
    if header is None:
        return msg
    stamp = dataclasses.replace(header.stamp, sec=header.stamp.sec + seconds)
    return dataclasses.replace(msg, header=dataclasses.replace(header, stamp=stamp))


def rewrite(src: Path, out: Path, edit: Callable[[str, int, int, Any], tuple[int, Any]]) -> Path:
    """``src`` with each message through ``edit(topic, index on topic, log_ns, msg)``."""
    from mcap.reader import make_reader

    if out.exists():
        return out
    with open(src, "rb") as fh, McapBagWriter(out, compression="none") as w:
        seen: dict[str, int] = {}
        for schema, channel, m in make_reader(fh).iter_messages(log_time_order=True):
            assert schema is not None
            w.add_topic(channel.topic, schema.name,
                        latched="offered_qos_profiles" in channel.metadata)
            i = seen.get(channel.topic, 0)
            seen[channel.topic] = i + 1
            log_ns, msg = edit(channel.topic, i, int(m.log_time),
                               w.typestore.deserialize_cdr(m.data, schema.name))
            w.write(channel.topic, log_ns, msg)
    return out


def laughs(levels: int = 10, width: int = 9) -> str:
    lines = [f"l0: &l0 [{', '.join(['lol'] * width)}]"]
    lines += [f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * width)}]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


def run(args: list[str]) -> dict[str, Any]:
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    p = subprocess.run([str(BIN / "ctl-data"), *args], cwd=ROOT, capture_output=True, text=True,
                       check=False)
    wall = time.perf_counter() - t0
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    return {"command": "ctl-data " + " ".join(args), "exit_code": p.returncode,
            "wall_s": round(wall, 2), "load_average_at_start": round(load, 2),
            "error": lines[0][:200] if lines else None}


def counts(folder: Path) -> dict[str, int]:
    out = {}
    for name, file in (("snapshots", "gridmaps"), ("samples", "samples"), ("states", "states")):
        path = folder / f"{file}.parquet"
        if path.exists():
            out[name] = pq.read_metadata(path).num_rows
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=40.0)
    a = ap.parse_args()
    DATA.mkdir(parents=True, exist_ok=True)
    bag = DATA / f"park_{a.duration:g}s_seed0.mcap"
    if not bag.exists():
        subprocess.run([str(BIN / "ctl-data"), "simulate", "--env", "park", "--duration",
                        f"{a.duration:g}", "--seed", "0", "--out", str(bag)], cwd=ROOT,
                       check=True)

    def ahead(seconds: int) -> Callable[[str, int, int, Any], tuple[int, Any]]:
        return lambda topic, i, log_ns, msg: (
            log_ns, shifted(msg, seconds) if topic == "/odom" and i == 100 else msg)

    first: list[int] = []

    def gap(topic: str, i: int, log_ns: int, msg: Any) -> tuple[int, Any]:
        if not first:
            first.append(log_ns)
        if topic != "/tf_static" and log_ns - first[0] > 20 * NS:
            return log_ns + 3600 * NS, shifted(msg, 3600)
        return log_ns, msg

    bags = {"plain": bag,
            "odom_stamp_10_years_ahead": rewrite(bag, DATA / "ahead_10y.mcap",
                                                 ahead(10 * 365 * 86400)),
            "odom_stamp_1_day_ahead": rewrite(bag, DATA / "ahead_1d.mcap", ahead(86400)),
            "gap_1_hour_after_20_s": rewrite(bag, DATA / "gap_1h.mcap", gap)}
    results: dict[str, Any] = {}
    for name, path in bags.items():
        out = DATA / "out" / name
        shutil.rmtree(out, ignore_errors=True)
        results[name] = {**run(["extract", str(path), "--out", str(out), *GEOMETRY]),
                         **counts(out)}
    lol = DATA / "laughs.yaml"
    lol.write_text(laughs())
    results["pipeline_billion_laughs"] = {
        **run(["extract", str(bag), "--pipeline", str(lol)]), "bytes": lol.stat().st_size}
    out = {"bench": "inputs", "command": "python -m bench.bench_inputs " + " ".join(sys.argv[1:]),
           "cpu_count": os.cpu_count(), "bag_seconds": a.duration, "results": results}
    path = ROOT / "bench" / "results" / "inputs.json"
    path.write_text(json.dumps(out, indent=1) + "\n")
    for name, r in results.items():
        print(f"{name:28s} exit {r['exit_code']}  {r['wall_s']:7.2f} s  load "
              f"{r['load_average_at_start']:5.2f}  {r.get('snapshots', '-')} snapshots  "
              f"{r.get('samples', '-')} samples  {r['error'] or ''}"[:200])


if __name__ == "__main__":
    main()
