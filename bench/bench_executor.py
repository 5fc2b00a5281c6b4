"""The executors: `--executor ray` against the local pool, and a two-node loopback cluster.

    .venv/bin/python -m bench.bench_executor [--bags 8] [--duration 60]

Simulates BAGS bags of DURATION s (cached in bench/_data/executor/bags), then times `ctl-data
build-dataset` (geometry only: topics.image=null, contacts.layers=[geo_trav]) as a user runs
it, each time into a fresh extraction folder, in one run and interleaved: the local pool with
--workers 1 and 2, and Ray (a local Ray started on 127.0.0.1 by the command, 2 CPUs) with at
most 1 and 2 tasks in flight. From these:

- scaling 1 -> 2 CPUs on each engine (target >= 1.7x each);
- Ray's overhead per bag task against the local pool at 2 workers: (wall ray - wall local) /
  bags, and the same less the start and stop of the local Ray (timed apart with no-op tasks),
  target <= 1 s per task;
- the run on a two-node loopback cluster (`ray start --head` + a second node, 1 CPU each,
  tests/ray_node.py) with --ray-address: its wall time, the nodes that ran tasks (from every
  bag's manifest, timing_s.worker.node) and whether any bag was read twice (a retried task:
  Ray's "worker died" lines, and one manifest per bag).

The machine is shared: each run records the 1-minute load average before it. Writes
bench/results/executor.json.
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
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.procs import run_two_at_a_time
from ctl_data.datasets import open_dataset
from ctl_data.executor import ExecutorSpec, run_jobs

ROOT = Path(__file__).resolve().parent.parent

# this checkout's command line (`python -m ctl_data.cli` from ROOT), not whatever `ctl-data` the
# environment's script points at
CTL = [sys.executable, "-m", "ctl_data.cli"]
DATA = ROOT / "bench" / "_data" / "executor"
ENVS = ["park", "gravel", "sand", "bikepath", "forest"]
GEOMETRY = ["--set", "topics.image=null", "--set", "contacts.layers=[geo_trav]"]


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _ctl(args: list[str], env: dict[str, str] | None = None) -> tuple[float, float, str]:
    """Wall time, CPU time (user + sys of the command and its children) and stderr."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run([*CTL, *args], cwd=ROOT, env=env, text=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, check=False)
    wall = time.perf_counter() - t0
    if p.returncode:
        raise SystemExit(f"ctl-data {' '.join(args[:3])} ... failed:\n{p.stderr[-3000:]}")
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime), p.stderr


def simulate(n: int, duration: float) -> list[Path]:
    bags = [DATA / "bags" / f"{ENVS[i % len(ENVS)]}_{i:02d}_{duration:g}s.mcap"
            for i in range(n)]
    todo = [(i, b) for i, b in enumerate(bags) if not b.exists()]
    run_two_at_a_time([[*CTL, "simulate", "--env", ENVS[i % len(ENVS)], "--duration",
                        f"{duration:g}", "--seed", str(i), "--out", str(b), "--workers", "1",
                        "-q"] for i, b in todo], ROOT)  # one render process per core
    return bags


def _noop(x: int) -> int:
    return x


def ray_start_stop_s() -> float:
    """Start a local Ray, run 2 no-op tasks, stop it: the fixed cost of --executor ray."""
    t0 = time.perf_counter()
    out = run_jobs(_noop, [0, 1], ["a", "b"], ExecutorSpec("ray"))
    assert all(o.ok for o in out)
    return time.perf_counter() - t0


def _manifest_nodes(work: Path) -> dict[str, str]:
    return {m.parent.name: json.loads(m.read_text())["timing_s"]["worker"]["node"]
            for m in sorted(work.glob("*/manifest.json"))}


def build(name: str, env_args: list[str], extra: list[str],
          env: dict[str, str] | None = None) -> dict[str, Any]:
    work = DATA / "work" / name
    out = DATA / "datasets" / name
    shutil.rmtree(work, ignore_errors=True)
    load = _load()
    wall, cpu, err = _ctl(["build-dataset", "--pipeline", "sim", *GEOMETRY, "--out", str(out),
                           "--work", str(work), "--overwrite", "-q", *extra, *env_args], env)
    card = open_dataset(out).card
    print(f"{name}: {wall:.1f} s (load {load})", flush=True)
    return {"wall_s": round(wall, 2), "cpu_s_driver_and_children": round(cpu, 2),
            "load_average_1min_before": load,
            "samples": sum(e["samples_total"] for e in card["envs"].values()),
            "nodes": _manifest_nodes(work), "stderr_worker_died": err.count("worker died")
            + err.count("Worker died") + err.count("A worker died")}


def cluster_run(env_args: list[str]) -> dict[str, Any]:
    from tests.ray_node import cluster_env, start_cluster, stop_cluster

    temp = Path(tempfile.mkdtemp(prefix="ctl-ray-bench-"))
    second = None
    try:
        t0 = time.perf_counter()
        address, second, nodes = start_cluster(temp, head_cpus=1, second_cpus=1)
        start_s = time.perf_counter() - t0
        res = build("cluster_2_nodes", env_args, ["--executor", "ray", "--ray-address",
                                                  address], cluster_env())
    finally:
        stop_cluster(temp, second)
    ran = res["nodes"]
    res.update({
        "cluster_start_s": round(start_s, 2),
        "cluster_nodes": sorted(nodes),
        "nodes_that_ran_tasks": sorted(set(ran.values())),
        "tasks_per_node": {n: sum(v == n for v in ran.values()) for n in sorted(nodes)},
        "both_nodes_ran_tasks": set(ran.values()) == nodes,
        "one_manifest_per_bag": len(ran) == len(env_args),
        "no_bag_read_twice": len(ran) == len(env_args) and res["stderr_worker_died"] == 0,
    })
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bags", type=int, default=8)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "executor.json"))
    args = ap.parse_args()
    t0 = time.perf_counter()
    bags = simulate(args.bags, args.duration)
    sim_s = time.perf_counter() - t0
    env_args = [f"d{i + 1}={b}" for i, b in enumerate(bags)]
    start = {"load_average_1min_before": _load()}
    start["ray_start_2_noop_tasks_stop_s"] = round(ray_start_stop_s(), 2)
    runs: dict[str, Any] = {}
    for name, extra in [("local_workers_1", ["--workers", "1"]),
                        ("ray_1_in_flight", ["--executor", "ray", "--workers", "1"]),
                        ("local_workers_2", ["--workers", "2"]),
                        ("ray_2_in_flight", ["--executor", "ray", "--workers", "2"])]:
        runs[name] = build(name, env_args, extra)
    runs["cluster_2_nodes"] = cluster_run(env_args)
    n = len(bags)
    lw1, lw2 = runs["local_workers_1"]["wall_s"], runs["local_workers_2"]["wall_s"]
    rw1, rw2 = runs["ray_1_in_flight"]["wall_s"], runs["ray_2_in_flight"]["wall_s"]
    ray_fixed = start["ray_start_2_noop_tasks_stop_s"]
    result = {
        "what": f"{n} simulated bags x {args.duration:g} s -> ctl-data build-dataset, geometry "
                "only, fresh extraction folder each run",
        "command": "python -m bench.bench_executor " + " ".join(sys.argv[1:]),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "simulate_s": round(sim_s, 1),
        "ray_fixed_cost": start,
        "runs": runs,
        "speedup_local_1_to_2": round(lw1 / lw2, 2),
        "speedup_ray_1_to_2": round(rw1 / rw2, 2),
        "ray_overhead_per_task_s": round((rw2 - lw2) / n, 2),
        "ray_overhead_per_task_less_start_stop_s": round((rw2 - lw2 - ray_fixed) / n, 2),
        "targets": {"speedup_each": ">= 1.7", "ray_overhead_per_task_s": "<= 1"},
        "note": "the machine is shared with other agents: wall times and ratios depend on "
                "the load averages recorded with each run",
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "runs"}, indent=2))


if __name__ == "__main__":
    main()
