"""Navigation speed: one MPPI step, and the closed loop as simulated seconds per wall second.

    .venv/bin/python -m bench.bench_nav [--checkpoint runs/ID/proposed/seed-0/stage-5-d5]
                                        [--steps 30] [--seconds 20] [--against REV --rounds 3]

MPPI step (the paper's controller at 10 Hz needs <= 100 ms; the target here is <= 50 ms):
``Mppi.step`` with 1024 rollouts x 30 steps, an ensemble of 5 members [16, 32, 32, 16] over
phi = 4 wheels x (geo_trav, feat_0..2) and v = (vx, wz) (random weights: the cost does not depend
on them), the feature lookup in an 8 m local map at 0.25 m, ``torch.set_num_threads(1)``; median
and best of ``--steps`` steps (wall and process CPU time), the oracle and the constant model
beside it, and the same model through the generic rollout (``Mppi.rollout_generic``: one
``predict`` per step, the path the references take). ``--against REV`` also times the ensemble
step of the code at git revision REV (its ``ctl_data`` and ``bench`` exported to a temporary
folder and run in a subprocess), alternating with this code's for ``--rounds`` rounds, so both
meet the same load.

Closed loop: one scenario of the park (seed 0) driven for ``--seconds`` simulated seconds (or to
the goal) by the constant model (controller + physics only), the oracle, and, with
``--checkpoint``, that checkpoint with its own online map (camera rendering, elevation and the
DINOv2 latents through its encoder at visual.rate_hz, 1 thread): simulated seconds per wall
second, and the wall seconds spent mapping and in the controller.

The machine is shared: the load average is recorded before and after each measurement.
Writes ``bench/results/nav.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ctl_data.maps.snapshots import Snapshot
from ctl_data.nav.config import build_nav_config
from ctl_data.nav.loop import OnlineMapper, run_trial
from ctl_data.nav.methods import load_models
from ctl_data.nav.models import (
    ConstantTraction,
    EnsembleTraction,
    LocalMap,
    OracleTraction,
    TractionModel,
)
from ctl_data.nav.mppi import Mppi
from ctl_data.nav.scenarios import make_scenarios
from ctl_data.sim.environments import build_world
from ctl_data.sim.options import SimOptions, Topics
from ctl_data.sim.robot import RobotModel
from ctl_data.train.checkpoints import StageCheckpoint
from ctl_data.train.config import TrainConfig
from ctl_data.train.ensemble import Normaliser, VectorEnsemble

ROOT = Path(__file__).resolve().parent.parent

WHEELS = [(0.15, 0.20), (0.15, -0.20), (-0.15, 0.20), (-0.15, -0.20)]
LAYERS = ["geo_trav", "feat_0", "feat_1", "feat_2"]


def random_checkpoint() -> StageCheckpoint:
    torch.manual_seed(0)
    phi = [f"phi_{w}_{layer}" for w in ("fl", "fr", "rl", "rr") for layer in LAYERS]
    d = len(phi) + 2
    ens = VectorEnsemble(d, 2, [16, 32, 32, 16], 5)
    norm = Normaliser(np.zeros(d, np.float32), np.ones(d, np.float32),
                      np.ones(2, np.float32), np.full(2, 0.05, np.float32))
    meta = {"columns": {"phi_columns": phi, "v_columns": ["vx", "wz"],
                        "label_columns": ["xi_x", "xi_z"]}}
    return StageCheckpoint(Path("random"), meta, TrainConfig(), norm, ens, None, {})


def local_map(x: float, y: float) -> LocalMap:
    rng = np.random.default_rng(0)
    n = 32
    layers = {k: rng.normal(size=(n, n)).astype(np.float32) for k in LAYERS}
    layers["is_valid"] = (rng.uniform(size=(n, n)) > 0.1).astype(np.float32)
    return LocalMap(Snapshot(0, x, y, 0.25, n, n, layers), LAYERS)


def bench_step(model: TractionModel, steps: int, generic: bool = False) -> dict[str, Any]:
    cfg = build_nav_config()
    mppi = Mppi(model, cfg.mppi, cfg.cost, (0.0, 1.0), (-0.5, 0.5), WHEELS, 0)
    if generic:  # the same controller through the generic rollout
        mppi.rollout = mppi.rollout_generic  # type: ignore[method-assign]
    state, goal = (0.0, 0.0, 0.3, 0.5, 0.0), (8.0, 3.0)
    mppi.step(state, goal)  # warm-up
    wall, cpu = [], []
    load0 = os.getloadavg()
    for _ in range(steps):
        t0, c0 = time.perf_counter(), time.process_time()
        mppi.step(state, goal)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"rollouts": cfg.mppi.rollouts, "horizon": cfg.mppi.horizon, "steps": steps,
            "wall_ms_median": round(1e3 * statistics.median(wall), 2),
            "wall_ms_best": round(1e3 * min(wall), 2),
            "cpu_ms_median": round(1e3 * statistics.median(cpu), 2),
            "load_avg_before": [round(v, 2) for v in load0],
            "load_avg_after": [round(v, 2) for v in os.getloadavg()]}


#: Run in a subprocess on an exported older tree: its ensemble step (the API is the same).
OLD_STEP = """
import json, sys, torch
from bench.bench_nav import random_checkpoint, local_map, bench_step
from ctl_data.nav.models import EnsembleTraction
torch.set_num_threads(1)
ens = EnsembleTraction(random_checkpoint(), "random")
ens.set_map(local_map(0.0, 0.0))
print(json.dumps(bench_step(ens, int(sys.argv[1]))))
"""


def bench_against(rev: str, rounds: int, steps: int) -> dict[str, Any]:
    """The ensemble step of revision ``rev`` and of this code, alternating (module docstring)."""
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", rev], check=True,
                         capture_output=True, text=True).stdout.strip()
    ens = EnsembleTraction(random_checkpoint(), "random")
    ens.set_map(local_map(0.0, 0.0))
    old, new = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tar = subprocess.run(["git", "-C", str(ROOT), "archive", sha, "ctl_data", "bench"],
                             check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=tar, check=True)
        for _ in range(rounds):
            r = subprocess.run([sys.executable, "-c", OLD_STEP, str(steps)], check=True,
                               capture_output=True, text=True, cwd=tmp)
            old.append(json.loads(r.stdout.strip().splitlines()[-1]))
            new.append(bench_step(ens, steps))
            print(json.dumps({"old": old[-1], "new": new[-1]}), flush=True)

    def med(runs: list[dict[str, Any]], key: str) -> float:
        return round(statistics.median(r[key] for r in runs), 2)

    return {"rev": sha, "rounds": rounds, "steps_per_round": steps,
            "old_wall_ms_median": med(old, "wall_ms_median"),
            "old_cpu_ms_median": med(old, "cpu_ms_median"),
            "old_wall_ms_best": round(min(r["wall_ms_best"] for r in old), 2),
            "new_wall_ms_median": med(new, "wall_ms_median"),
            "new_cpu_ms_median": med(new, "cpu_ms_median"),
            "new_wall_ms_best": round(min(r["wall_ms_best"] for r in new), 2),
            "old": old, "new": new}


def bench_loop(seconds: float, checkpoint: str | None) -> dict[str, Any]:
    cfg = build_nav_config([f"nav.scenario.time_base={seconds}", "nav.scenario.time_per_m=0"])
    world = build_world("park", 0)
    sc = make_scenarios(world, cfg.scenario, 1, 0)[0]
    robot = RobotModel(wheel_offsets=tuple(WHEELS))  # type: ignore[arg-type]
    opts, topics = SimOptions(robot=robot), Topics()
    drivers: list[tuple[str, TractionModel, Any]] = [
        ("constant", ConstantTraction(), None), ("oracle", OracleTraction(world, 0.3), None)]
    if checkpoint:
        d = load_models([Path(checkpoint)], cfg)[0]

        def factory(d: Any = d) -> OnlineMapper:
            return OnlineMapper(world, opts, topics, d.pipeline, d.features, 0)

        drivers.append((f"checkpoint {d.name}", d.model, factory))
    out = []
    for name, model, factory in drivers:
        load0 = os.getloadavg()
        log = run_trial(world, robot, opts, topics, sc, model, cfg, 0, factory)
        out.append({"model": name, "sim_s": round(log.sim_seconds, 2),
                    "wall_s": round(log.seconds_wall, 2), "cpu_s": round(log.seconds_cpu, 2),
                    "sim_s_per_cpu_s": round(log.sim_seconds / log.seconds_cpu, 3),
                    "sim_s_per_wall_s": round(log.sim_seconds / log.seconds_wall, 3),
                    "mapping_s": round(log.seconds_mapping, 2),
                    "control_s": round(log.seconds_control, 2),
                    "control_ms_per_step": round(1e3 * log.seconds_control / len(log.u), 1),
                    "reached": log.reached_at is not None,
                    "load_avg_before": [round(v, 2) for v in load0],
                    "load_avg_after": [round(v, 2) for v in os.getloadavg()]})
        print(json.dumps(out[-1]), flush=True)
    return {"scenario": sc.to_dict(), "runs": out}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="a stage checkpoint to drive with its map")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--against", default=None, help="a git revision to time beside this code")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--no-loop", action="store_true", help="the MPPI step only")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "nav.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    ens = EnsembleTraction(random_checkpoint(), "random")
    ens.set_map(local_map(0.0, 0.0))
    world = build_world("park", 0)
    step = {"ensemble": bench_step(ens, args.steps),
            "ensemble_generic_rollout": bench_step(ens, args.steps, generic=True),
            "oracle": bench_step(OracleTraction(world, 0.3), args.steps),
            "constant": bench_step(ConstantTraction(), args.steps)}
    print(json.dumps(step), flush=True)
    res = {"command": " ".join(["python", "-m", "bench.bench_nav", *sys.argv[1:]]),
           "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
           "torch_threads": torch.get_num_threads(), "mppi_step": step,
           "target_ms": 50.0}
    if args.against:
        res["against"] = bench_against(args.against, args.rounds, args.steps)
    if not args.no_loop:
        res["closed_loop"] = bench_loop(args.seconds, args.checkpoint)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()
