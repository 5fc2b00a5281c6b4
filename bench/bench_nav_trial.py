"""What one navigation trial costs, this code against an older revision: the same trials driven
by both, alternately, their CPU seconds, and whether they drove the same (``nav.json`` equal
with its ``timing`` left out).

    python -m bench.bench_nav_trial --against REV --checkpoint runs/ID/proposed/seed-0/stage-5-d5 \
        [--checkpoint ...] [--trials 1] [--rounds 2] [--parts]

Each round runs ``ctl-train navigate CHECKPOINTS --no-references --trials N --seed 0
--world-seed 0`` once with the code at git revision REV (its ``ctl_data`` exported to a
temporary folder) and once with this code, in a child process each, the order swapped every
round, so both meet the same load (the machine may be shared: the load average is kept with
each run). Per run: the trials' CPU seconds (``nav.json`` timing, the trial loop only), the
child's CPU seconds (start-up, world, models and backbone included) and wall seconds.
``--parts`` adds one trial of the first checkpoint in each tree with the CPU time of its parts
(camera, backbone and encoder, cloud fusion, map and model update, MPPI, physics).

Writes ``bench/results/nav_trial.json``; exits 1 if a pair of runs did not drive the same.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results" / "nav_trial.json"

#: Run in a child in either tree: one trial with the CPU time of its parts.
PARTS = r"""
import functools, json, sys, time
from ctl_data.nav import jobs, loop, models, mppi
from ctl_data.nav.config import NavConfig
from ctl_data.maps import mapper
from ctl_data.sim import camera
from ctl_data.bags import decode
T = {}
def wrap(owner, name, key):
    f = getattr(owner, name, None)
    if f is None:
        return
    @functools.wraps(f)
    def g(*a, **k):
        c = time.process_time()
        try:
            return f(*a, **k)
        finally:
            T[key] = T.get(key, 0.0) + time.process_time() - c
    setattr(owner, name, g)
wrap(camera.Renderer, "render", "camera (image and cloud)")
wrap(camera.Renderer, "cloud", "camera (cloud only)")
wrap(mapper.GridMapper, "_latents", "backbone + encoder")
wrap(mapper.GridMapper, "add_cloud", "elevation fusion")
wrap(mapper.GridMapper, "local_map", "local map")
wrap(decode, "pointcloud2", "cloud decode")
wrap(models.EnsembleTraction, "set_map", "model map update")
wrap(mppi.Mppi, "step", "mppi step")
wrap(loop.RobotPhysics, "step", "physics")
cfg = NavConfig()
job = jobs.TrialJob("m", 0, "park", 0, 0, 1, "sim", cfg.to_dict(), checkpoint=sys.argv[1])
jobs._method(job, jobs.setting(job))
c0 = time.process_time()
o = jobs.drive(job)
total = time.process_time() - c0
T["local map"] = T.get("local map", 0.0) - T.get("backbone + encoder", 0.0)
T["rest (messages, odometry, loop)"] = total - sum(T.values())
print(json.dumps({"cpu_s": round(total, 2), "sim_s": o.timing["sim_s"],
                  "parts_cpu_s": {k: round(v, 2) for k, v in sorted(T.items(),
                                                                    key=lambda kv: -kv[1])}}))
"""


def export(rev: str, dest: Path) -> Path:
    """The tree of ``rev`` (its ctl_data, pipelines and schemas) under ``dest``."""
    dest.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "archive", rev, "ctl_data", "pipelines", "schemas"],
                             cwd=ROOT, check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return dest


def child_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def navigate(tree: Path, checkpoints: list[str], trials: int, out: Path) -> dict[str, Any]:
    cmd = [sys.executable, "-c", "from ctl_data.cli import train_app; train_app()", "navigate",
           *checkpoints, "--no-references", "--trials", str(trials), "--seed", "0",
           "--world-seed", "0", "--out", str(out), "--overwrite", "-q"]
    env = {**os.environ, "PYTHONPATH": str(tree)}
    load0, c0, t0 = os.getloadavg()[0], child_cpu(), time.perf_counter()
    subprocess.run(cmd, check=True, cwd=tree, env=env, stderr=subprocess.DEVNULL)
    wall, cpu = time.perf_counter() - t0, child_cpu() - c0
    doc = json.loads((out / "nav.json").read_text())
    tm = {k: v for k, v in doc["timing"].items() if k not in ("load_avg", "executor")}
    n = trials * len(tm)
    return {"wall_s": round(wall, 1), "process_cpu_s": round(cpu, 1),
            "trial_cpu_s": round(sum(v["cpu_s"] for v in tm.values()) / n, 2),
            "trial_sim_s": round(sum(v["sim_s"] for v in tm.values()) / n, 2),
            "load_before": round(load0, 2), "load_after": round(os.getloadavg()[0], 2)}


def driven(path: Path) -> Any:
    """nav.json without its timing (what the trials did)."""
    doc = json.loads(path.read_text())
    doc.pop("timing", None)
    return doc


def parts(tree: Path, checkpoint: str) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    res = subprocess.run([sys.executable, "-c", PARTS, checkpoint], cwd=tree, env=env,
                         check=True, capture_output=True, text=True)
    out: dict[str, Any] = json.loads(res.stdout.strip().splitlines()[-1])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--against", required=True, help="the older git revision")
    ap.add_argument("--checkpoint", action="append", required=True)
    ap.add_argument("--trials", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--parts", action="store_true")
    a = ap.parse_args(argv)
    rows: list[dict[str, Any]] = []
    same: list[bool] = []
    extra: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"old": export(a.against, Path(tmp) / "old"), "new": ROOT}
        for r in range(a.rounds):
            order = ("old", "new") if r % 2 == 0 else ("new", "old")
            outs = {}
            for tag in order:
                outs[tag] = Path(tmp) / f"{tag}-{r}"
                row = {"round": r, "code": tag,
                       **navigate(trees[tag], a.checkpoint, a.trials, outs[tag])}
                rows.append(row)
                print(row, flush=True)
            same.append(driven(outs["old"] / "nav.json") == driven(outs["new"] / "nav.json"))
            print(f"round {r}: nav.json without timing identical: {same[-1]}", flush=True)
        if a.parts:
            for tag in ("old", "new"):
                extra[f"parts_{tag}"] = parts(trees[tag], a.checkpoint[0])
                print(tag, extra[f"parts_{tag}"], flush=True)
    cpu = {tag: [x["trial_cpu_s"] for x in rows if x["code"] == tag] for tag in ("old", "new")}
    ratios = [o / n for o, n in zip(cpu["old"], cpu["new"], strict=True)]
    doc = {"bench": "nav_trial", "machine": platform.processor() or platform.machine(),
           "cpus": os.cpu_count(), "against": a.against,
           "checkpoints": len(a.checkpoint), "trials": a.trials, "runs": rows,
           "trial_cpu_s_median": {k: statistics.median(v) for k, v in cpu.items()},
           "old_over_new_per_round": [round(x, 3) for x in ratios],
           "nav_json_identical_per_round": same, **extra,
           "note": "CPU s per model trial from nav.json timing (the trial loop); the machine "
                   "may be shared: read load_before/after"}
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps({k: doc[k] for k in ("trial_cpu_s_median", "old_over_new_per_round",
                                            "nav_json_identical_per_round")}))
    return 0 if all(same) else 1


if __name__ == "__main__":
    sys.exit(main())
