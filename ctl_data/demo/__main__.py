"""Run the demo: ``python -m ctl_data.demo --out demo [--duration 45 --routes 4 --seeds 3 ...]``.

Each environment is several drives of one simulated world (``ctl-data simulate --all --routes
N``: another start, driver and noise each), and the dataset deals whole drives to train, val and
test (``dataset.split=bag``, 4 drives: 2 / 1 / 1), so every val/test number is on drives the
models never saw.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import subprocess
import sys
import time
from pathlib import Path

from ctl_data import logs
from ctl_data.atomic import atomic_write_text

# a fixed name, not __name__: run with -m, __name__ is "__main__", outside the project loggers
# that -v/-q configure, and the steps' lines would be dropped
log = logging.getLogger("ctl_data.demo")

ENVS = ["park", "gravel", "sand", "bikepath", "forest"]


def _bin(name: str) -> str:
    exe = Path(sys.executable).parent / name
    return str(exe) if exe.exists() else name


class Steps:
    """Runs commands with a visible header; records wall times for the report."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.log: list[dict[str, object]] = []
        self.t_start = time.perf_counter()

    def run(self, title: str, argv: list[str], done: Path | None = None,
            stamp: dict[str, object] | None = None) -> None:
        """Run ``argv``; skip it when ``done`` exists and the last run had the same ``stamp``."""
        shown = " ".join(shlex.quote(a) for a in [Path(argv[0]).name, *argv[1:]])
        n = len(self.log) + 1
        elapsed = time.perf_counter() - self.t_start
        log.info(f"\n[{n}] {title}  (demo time {elapsed / 60:.1f} min)\n$ {shown}")
        marker = self.out / ".demo-state" / f"step-{n}.json"
        if done is not None and stamp is not None and done.exists() and marker.exists() \
                and json.loads(marker.read_text()) == stamp:
            log.info("    (already done with the same settings: skipped)")
            self.log.append({"step": title, "command": shown, "seconds": 0.0, "skipped": True})
            return
        t0 = time.perf_counter()
        rc = subprocess.call(argv)
        dt = time.perf_counter() - t0
        if rc != 0:
            log.error(f"\ndemo: step [{n}] failed (exit {rc}): {shown}")
            raise SystemExit(rc)
        if stamp is not None:
            atomic_write_text(marker, json.dumps(stamp))
        self.log.append({"step": title, "command": shown, "seconds": round(dt, 1),
                         "skipped": False})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ctl_data.demo", description=__doc__)
    ap.add_argument("--pipeline", default="sim",
                    help="pipeline YAML, or a shipped name (sim, jackal)")
    ap.add_argument("--out", type=Path, default=Path("demo"))
    ap.add_argument("--duration", type=float, default=45.0, help="seconds per simulated drive")
    ap.add_argument("--routes", type=int, default=4,
                    help="drives per environment (simulate --routes; split=bag needs 3+)")
    ap.add_argument("--seed", type=int, default=0, help="simulation seed")
    ap.add_argument("--seeds", type=int, default=3, help="training seeds")
    ap.add_argument("--budget", default="quick", help="training budget: quick or paper")
    ap.add_argument("--methods", default="all")
    ap.add_argument("--workers", type=int, default=2)
    # 0 by default: on the shared 2-core machine one model trial (66 s simulated, mapping every
    # step) took 976 s wall at load 25, far over the demo's time (docs/navigation.md)
    ap.add_argument("--split", default="bag", choices=["bag", "block", "state", "random"],
                    help="dataset.split: bag (whole drives held out), block (time blocks), state, "
                    "or random (the paper's row split: IN-SAMPLE, docs/datasets.md)")
    ap.add_argument("--nav-trials", type=int, default=0,
                    help="closed-loop navigation trials of proposed, wvn and the references in "
                    "the park, added to the report (default 0: none; e.g. 2)")
    ap.add_argument("-v", "--verbose", action="count", default=0, help="DEBUG records too")
    ap.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    args = ap.parse_args(argv)
    logs.configure(logs.Verbosity(args.verbose, args.quiet))

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    bags, enc = out / "bags", out / "encoders" / "mixed"
    data, runs = out / "datasets" / "demo", out / "runs"
    work = out / "extracted"
    steps = Steps(out)
    ctl_data, ctl_train = _bin("ctl-data"), _bin("ctl-train")
    # the steps take the demo's -v/-q too (nothing added without them: the report's commands
    # stay as they were)
    loud = ["-q"] if args.quiet else ["-v"] * args.verbose
    pipe = ["--pipeline", args.pipeline, *loud]
    sim_stamp = {"duration": args.duration, "seed": args.seed, "pipeline": args.pipeline,
                 "routes": args.routes}
    from ctl_data.sim.recording import route_name

    def drives(env: str) -> list[Path]:
        return [bags / f"{route_name(env, k, args.routes)}.mcap" for k in range(args.routes)]

    bags.mkdir(parents=True, exist_ok=True)
    steps.run(f"Simulate {args.routes} drive(s) of each of the five worlds and of the mixed one "
              "(ROS 2 MCAP + ground truth)",
              [ctl_data, "simulate", "--all", str(bags), "--duration", f"{args.duration:g}",
               "--seed", str(args.seed), "--routes", str(args.routes), "--overwrite",
               "--workers", str(args.workers), *pipe],
              done=drives("mixed")[-1], stamp=sim_stamp)
    enc.parent.mkdir(parents=True, exist_ok=True)
    steps.run("Train the frozen feature encoder (DINOv2 tokens -> 3 latents) on the mixed drives",
              [ctl_train, "encoder", *map(str, drives("mixed")), "--out", str(enc),
               "--overwrite", *pipe], done=enc / "encoder.json",
              stamp={**sim_stamp, "step": "encoder"})
    env_args = [f"d{i + 1}=" + ",".join(map(str, drives(e))) for i, e in enumerate(ENVS)]
    steps.run(f"Extract the {len(ENVS) * args.routes} drives and build the dataset d1..d5 "
              f"(split {args.split}; cached per bag and stage)",
              [ctl_data, "build-dataset", *env_args, "--out", str(data), "--work", str(work),
               "--workers", str(args.workers), "--overwrite", *pipe,
               "--set", f"visual.encoder={enc}", "--set", f"dataset.split={args.split}"])
    steps.run("Continual training: every method, stage by stage over d1..d5",
              [ctl_train, "continual", "--data", str(data), "--seq", f"d1..d{len(ENVS)}",
               "--method", args.methods, "--seeds", str(args.seeds), "--budget", args.budget,
               "--out", str(runs), "--run-id", "demo", "--workers", str(args.workers), *loud,
               *(["--resume"] if (runs / "demo" / "config.json").exists() else [])])

    nav = out / "nav"
    last = f"stage-{len(ENVS)}-d{len(ENVS)}"
    wanted = ["proposed", "wvn"] if args.methods == "all" else \
        [m for m in ("proposed", "wvn") if m in args.methods.split(",")]
    if args.nav_trials > 0:
        steps.run("Closed-loop navigation in the park: MPPI with T^5 over the online map, and "
                  "the oracle / constant-traction references",
                  [ctl_train, "navigate", *[str(runs / "demo" / m / "seed-0" / last)
                                            for m in wanted],
                   "--env", "park", "--trials", str(args.nav_trials), "--seed", "0",
                   "--world-seed", str(args.seed), "--pipeline", args.pipeline,
                   "--out", str(nav), "--overwrite", *loud])

    from ctl_data.demo.report import write_report

    t0 = time.perf_counter()
    report = write_report(out, ENVS, bags, work, data, runs / "demo", steps.log,
                          nav if args.nav_trials > 0 else None,
                          names=[drives(e)[0].stem for e in ENVS], map_at=args.duration / 2)
    total = time.perf_counter() - steps.t_start
    # the steps' wall times, machine-readable (bench/bench_demo.py reads them)
    atomic_write_text(out / "steps.json", json.dumps(
        {"steps": steps.log, "report_s": round(time.perf_counter() - t0, 1),
         "total_s": round(total, 1)}, indent=2) + "\n")
    log.info(f"\n[{len(steps.log) + 1}] Report written in {time.perf_counter() - t0:.0f} s")
    log.info(f"\nDemo finished in {total / 60:.1f} min.")
    log.info(f"Report: {report}")
    log.info("It shows: "
             + report.read_text().split("<!-- summary -->")[1].strip().splitlines()[0])
    return 0


if __name__ == "__main__":
    sys.exit(main())
