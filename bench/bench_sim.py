"""Simulator speed: real-time factor of `ctl-data simulate` at default settings.

    .venv/bin/python -m bench.bench_sim [--env park] [--duration 120] [--workers 0]

Writes bench/results/sim.json: per environment the wall time, the real-time factor
(simulated seconds / wall seconds; the target is >= 2 on the 2-core dev machine), the CPU seconds
of the main process and of the render workers (the dev machine is shared: the load average is
recorded, and the CPU-bound factor on 2 free cores is derived from the CPU times), the bag size,
and the renderer alone (ms per frame, one process).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ctl_data.sim import (
    ENVIRONMENTS,
    CameraSpec,
    Renderer,
    RobotModel,
    SimOptions,
    build_world,
    record,
    simulate_motion,
)
from ctl_data.sim.camera import pose_matrix

ROOT = Path(__file__).resolve().parent.parent


def render_ms(env: str, frames: int = 30) -> float:
    world = build_world(env, 0)
    traj = simulate_motion(world, RobotModel(), frames * 0.1, 0)
    spec = CameraSpec()
    r = Renderer(world, spec)
    t0 = time.perf_counter()
    for k in range(0, len(traj.t) - 1, 5):
        m = pose_matrix(traj.x[k], traj.y[k], traj.z[k], traj.roll[k], traj.pitch[k],
                        traj.yaw[k])
        r.render(m @ spec.base_T_camera, np.random.default_rng(k))
    return (time.perf_counter() - t0) / frames * 1000


def _cpu() -> tuple[float, float]:
    me = resource.getrusage(resource.RUSAGE_SELF)
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, ch.ru_utime + ch.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", action="append", help="environment(s); default: park")
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "sim.json"))
    args = ap.parse_args()
    envs = args.env or ["park"]
    for e in envs:
        if e not in ENVIRONMENTS:
            ap.error(f"unknown environment {e!r}")
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for env in envs:
            out = Path(tmp) / f"{env}.mcap"
            load0 = os.getloadavg()[0]
            c0 = _cpu()
            t0 = time.perf_counter()
            record(env, out, args.duration, seed=0, options=SimOptions(workers=args.workers))
            wall = time.perf_counter() - t0
            c1 = _cpu()
            main_cpu, worker_cpu = c1[0] - c0[0], c1[1] - c0[1]
            row = {
                "env": env,
                "sim_seconds": args.duration,
                "wall_seconds": round(wall, 2),
                "real_time_factor": round(args.duration / wall, 2),
                "main_process_cpu_s": round(main_cpu, 2),
                "render_workers_cpu_s": round(worker_cpu, 2),
                # what 2 free cores would give: the busier of main process / half the total
                "real_time_factor_2_free_cores": round(
                    args.duration / max(main_cpu, (main_cpu + worker_cpu) / 2), 2),
                "load_average_at_start": round(load0, 2),
                "bag_mb": round(out.stat().st_size / 1e6, 1),
                "render_ms_per_frame_1proc": round(render_ms(env), 1),
            }
            print(json.dumps(row))
            results.append(row)
    doc = {
        "bench": "sim",
        "command": "python -m bench.bench_sim " + " ".join(sys.argv[1:]),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "python": platform.python_version(),
        "target_real_time_factor": 2.0,
        "results": results,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
