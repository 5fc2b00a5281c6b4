"""Cost that grows linearly: extract, build-dataset and the trainer against the size of the input.

    python -m bench.bench_scaling                       # bags, then every part
    python -m bench.bench_scaling --only extract --seconds 30 120 480
    python -m bench.bench_scaling --only dataset --bags 1 2 4 8
    python -m bench.bench_scaling --only train --samples 5000 20000 80000
    python -m bench.bench_scaling --plot                # only redraw the plots from the JSON

Every point is its own child process, measured with ``os.wait4``: wall time, CPU time (user +
system, the child and its threads) and peak RSS; the load average before and after is recorded
with it. The machine is shared, so CPU time per unit is the figure that load moves least; wall
time is given too.

- ``extract``: ``ctl-data extract`` of simulated ``park`` bags of ``--seconds`` (seed 0, camera
  ``--camera`` WxH, default 320x180 to keep the simulation short: the backbone still sees
  224x308), geometry (``traction,elevation,snapshots``) and with the visual stage
  (``+visual``, random-vit, a pca encoder fitted on the 30 s bag, ``visual.rate_hz``
  ``--visual-rate``, ``visual.precision`` ``--precision``). Per bag-second: the process's wall
  and CPU time and the stages' own time (manifest ``timing_s``, without the interpreter start and
  imports, a fixed cost). Target: time per bag-second constant within 15 % and peak RSS within
  1.2x from the shortest to the longest bag.
- ``dataset``: ``ctl-data build-dataset`` over 1, 2, 4, 8 simulated 30 s bags (geometry and
  contacts on ``geo_trav``, one env per bag, one worker), the whole command: each bag extracted
  into an empty ``--work`` cache, then the dataset written; per bag. (Over folders extracted
  beforehand the build alone is start-up dominated: about 1.1 s wall for 1 to 8 bags.)
- ``train``: ``run_continual`` (``proposed``, 1 seed, d1..d2, budget quick with a fixed number of
  epochs: ``--epochs`` for T and R, no early stop, so the work per sample is fixed) on synthetic
  datasets of 5k, 20k, 80k samples per environment; per sample.

Writes ``bench/results/scaling.json`` and ``bench/scaling_{extract,dataset,train}.png``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "bench" / "_data" / "scaling"
RESULTS = ROOT / "bench" / "results"
PY = sys.executable


def measure(cmd: list[str], env: dict[str, str] | None = None, cwd: Path = ROOT
            ) -> dict[str, Any]:
    """Run ``cmd`` as a child; its wall, CPU (user + sys) seconds and peak RSS (MB)."""
    la = os.getloadavg()
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=cwd, env={**os.environ, **(env or {})},
                            stdout=subprocess.DEVNULL)
    _, status, ru = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    rc = os.waitstatus_to_exitcode(status)
    if rc != 0:
        raise SystemExit(f"bench_scaling: {' '.join(cmd)}: exit {rc}")
    return {"wall_s": round(wall, 2), "cpu_s": round(ru.ru_utime + ru.ru_stime, 2),
            "peak_rss_mb": round(ru.ru_maxrss / 1024, 1),
            "load_avg_before": [round(x, 2) for x in la],
            "load_avg_after": [round(x, 2) for x in os.getloadavg()]}


def save_part(name: str, value: dict[str, Any]) -> None:
    """Write one part into scaling.json now (re-read first: other runs may write other parts),
    so that an interrupted run keeps the points it measured."""
    path = RESULTS / "scaling.json"
    RESULTS.mkdir(parents=True, exist_ok=True)
    now = json.loads(path.read_text()) if path.exists() else {}
    cmd = "python -m bench.bench_scaling " + " ".join(sys.argv[1:])
    old = now.get(name, {})
    if isinstance(old.get("runs"), dict) and isinstance(value.get("runs"), dict):
        # extract: geometry and visual may come from separate runs (own settings each)
        value = {**value, "runs": {**old["runs"], **value["runs"]},
                 "settings": {**old.get("settings", {}),
                              **{k: {kk: value.get(kk) for kk in ("camera", "visual_rate_hz",
                                                                  "precision")} | {
                                     "bench_command": cmd} for k in value["runs"]}}}
    now[name] = {**value, "bench_command": cmd}
    path.write_text(json.dumps(now, indent=2) + "\n")


def sim_bag(seconds: float, seed: int, camera: tuple[int, int]) -> Path:
    path = DATA / "bags" / f"park_{int(seconds)}s_seed{seed}_{camera[0]}x{camera[1]}.mcap"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        code = ("import sys; from ctl_data.sim import record, SimOptions; "
                "from ctl_data.sim.camera import CameraSpec; "
                f"record('park', sys.argv[1], {seconds}, {seed}, True, "
                f"SimOptions(camera=CameraSpec(width={camera[0]}, height={camera[1]}), "
                "workers=1))")
        subprocess.run([PY, "-c", code, str(path)], cwd=ROOT, check=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    return path


def encoder_for(bag: Path, overrides: list[str]) -> Path:
    out = DATA / "encoder_pca"
    if not (out / "encoder.json").exists():
        subprocess.run([PY, "-c", "from cli import train_app; train_app(prog_name='ctl-train')",
                        "encoder", "--out", str(out), "--method", "pca", "--overwrite",
                        *[a for o in overrides for a in ("--set", o)], str(bag)],
                       cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    return out


def _stage_seconds(out: Path) -> float:
    timing = json.loads((out / "manifest.json").read_text())["timing_s"]
    return float(sum(v for v in timing.values() if isinstance(v, (int, float))))


def bench_extract(seconds: list[float], camera: tuple[int, int], rate: float, precision: str,
                  kinds: list[str], visual_key: str = "visual") -> dict[str, Any]:
    bags = {s: sim_bag(s, 0, camera) for s in seconds}
    vis = [f"visual.rate_hz={rate}", f"visual.precision={precision}"]
    kinds = [visual_key if k == "visual" else k for k in kinds]
    runs: dict[str, list[dict[str, Any]]] = {k: [] for k in kinds}
    todo: list[tuple[str, str, list[str]]] = []
    if "geometry" in kinds:
        todo.append(("geometry", "traction,elevation,snapshots", []))
    if visual_key in kinds:
        enc = encoder_for(bags[min(seconds)], vis)
        todo.append((visual_key, "traction,elevation,visual,snapshots",
                     [*vis, f"visual.encoder={enc}"]))
    for kind, stages, sets in todo:
        for s in seconds:
            out = DATA / "extract" / f"{kind}_{int(s)}"
            shutil.rmtree(out, ignore_errors=True)
            cmd = [PY, "-m", "ctl_data.cli", "extract", str(bags[s]), "--out", str(out), "--stages",
                   stages, "--quiet", *[a for o in sets for a in ("--set", o)]]
            m = measure(cmd)
            st = _stage_seconds(out)
            m.update({"bag_s": s, "stages_s": round(st, 2),
                      "wall_per_bag_s": round(m["wall_s"] / s, 4),
                      "cpu_per_bag_s": round(m["cpu_s"] / s, 4),
                      "stages_per_bag_s": round(st / s, 4)})
            runs[kind].append(m)
            save_part("extract", {"camera": list(camera), "visual_rate_hz": rate,
                                  "precision": precision, "runs": runs, "partial": True})
            print(f"extract {kind} {s:g} s: wall {m['wall_s']} s, cpu {m['cpu_s']} s, stages "
                  f"{st:.1f} s, peak RSS {m['peak_rss_mb']} MB", flush=True)
    return {"camera": list(camera), "visual_rate_hz": rate, "precision": precision,
            "command": "python -m ctl_data.cli extract BAG --out OUT --stages S --quiet "
                       "[--set ...]",
            "runs": runs, "checks": {k: _checks(v, "bag_s") for k, v in runs.items()}}


def bench_dataset(counts: list[int], camera: tuple[int, int], repeat: int = 1
                  ) -> dict[str, Any]:
    """build-dataset over k simulated 30 s bags, the whole command: every bag's (geometry)
    extraction into an empty ``--work`` cache, then the dataset, one worker; a dataset of
    already extracted folders is start-up dominated (about 1 s whatever k: measured), which
    says nothing about growth. ``repeat`` rounds over every k in turn (so a slow minute of the
    machine hits every size alike); each size's figures are the medians over its rounds, with
    every round kept under ``repeats``."""
    bags = [sim_bag(30, i, camera) for i in range(max(counts))]
    reps: dict[int, list[dict[str, Any]]] = {k: [] for k in counts}
    runs: list[dict[str, Any]] = []
    for rnd in range(repeat):
        for k in counts:
            out = DATA / "datasets" / f"n{k}"
            work = DATA / "datasets" / f"work_n{k}"
            shutil.rmtree(out, ignore_errors=True)
            shutil.rmtree(work, ignore_errors=True)
            cmd = [PY, "-m", "ctl_data.cli", "build-dataset", "--pipeline", "sim", "--set",
                   "topics.image=null", "--set", "contacts.layers=[geo_trav]", "--out",
                   str(out), "--work", str(work), "-q", "--workers", "1",
                   *[f"d{i + 1}={bags[i]}" for i in range(k)]]
            m = measure(cmd)
            reps[k].append(m)
            print(f"build-dataset {k} bags (round {rnd + 1}/{repeat}): wall {m['wall_s']} s, "
                  f"cpu {m['cpu_s']} s, peak RSS {m['peak_rss_mb']} MB", flush=True)
        runs = []
        for k in counts:
            done = reps[k]
            med = {key: float(np.median([r[key] for r in done]))
                   for key in ("wall_s", "cpu_s", "peak_rss_mb")}
            runs.append({**done[-1], **med, "bags": k,
                         "wall_per_bag": round(med["wall_s"] / k, 3),
                         "cpu_per_bag": round(med["cpu_s"] / k, 3),
                         "repeats": [{key: r[key] for key in ("wall_s", "cpu_s", "peak_rss_mb")}
                                     for r in done]})
        save_part("dataset", {"bag_s": 30, "camera": list(camera), "runs": runs,
                              "rounds_done": rnd + 1, "partial": True})
    return {"bag_s": 30, "camera": list(camera), "runs": runs, "checks": _checks(runs, "bags"),
            "rounds": repeat, "statistic": "median over rounds",
            "command": "python -m ctl_data.cli build-dataset --pipeline sim --set "
                       "topics.image=null --set contacts.layers=[geo_trav] --out OUT --work EMPTY "
                       "-q --workers 1 d1=BAG1.mcap ..."}


TRAIN_CHILD = """
import sys, tempfile
from pathlib import Path
from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.train.config import build_train_config
from ctl_data.train.continual import RunRequest, run_continual
n, epochs, tmp = int(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3])
data = make_synthetic_dataset(tmp / "data", envs=2, n=n, seed=0)
cfg = build_train_config("quick", [f"train.{b}.{k}={v}" for b in ("t_budget", "r_budget")
    for k, v in (("max_epochs", epochs), ("check_every", epochs), ("patience", 1000),
                 ("restore_best", "false"))])
run_continual(RunRequest(data, ["d1", "d2"], ["proposed"], [0], cfg, out=tmp / "runs",
                         run_id="scaling", workers=1))
"""


def bench_train(samples: list[int], epochs: int) -> dict[str, Any]:
    runs = []
    for n in samples:
        tmp = DATA / "train" / f"n{n}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        m = measure([PY, "-c", TRAIN_CHILD, str(n), str(epochs), str(tmp)],
                    env={"PYTHONPATH": str(ROOT)})
        m.update({"samples_per_env": n, "wall_per_1k": round(m["wall_s"] / n * 1000, 4),
                  "cpu_per_1k": round(m["cpu_s"] / n * 1000, 4)})
        runs.append(m)
        save_part("train", {"envs": 2, "method": "proposed", "seeds": 1, "runs": runs,
                            "epochs_t_and_r": epochs, "partial": True})
        print(f"train {n} samples/env: wall {m['wall_s']} s, cpu {m['cpu_s']} s, peak RSS "
              f"{m['peak_rss_mb']} MB", flush=True)
    return {"envs": 2, "method": "proposed", "seeds": 1, "epochs_t_and_r": epochs,
            "runs": runs, "checks": _checks(runs, "samples_per_env"),
            "command": "run_continual(proposed, seed 0, d1..d2, quick, fixed epochs) on "
                       "make_synthetic_dataset(envs=2, n=N)"}


def _checks(runs: list[dict[str, Any]], size_key: str) -> dict[str, Any]:
    """Spread of per-unit cost (max/min - 1) and peak RSS ratio largest/smallest size."""
    out: dict[str, Any] = {}
    for key in ("wall_per_bag_s", "cpu_per_bag_s", "stages_per_bag_s", "wall_per_bag",
                "cpu_per_bag", "wall_per_1k", "cpu_per_1k"):
        vals = [r[key] for r in runs if key in r]
        if vals and min(vals) > 0:
            out[f"{key}_spread"] = round(max(vals) / min(vals) - 1, 3)
    by = sorted(runs, key=lambda r: r[size_key])
    # cost = fixed (interpreter, imports, first-use setup) + k x size: the marginal cost k
    # between consecutive sizes is what must stay constant for linear growth
    for key in ("cpu_s", "wall_s", "stages_s"):
        if len(by) > 1 and all(key in r for r in by):
            k = [(b[key] - a[key]) / (b[size_key] - a[size_key]) for a, b in itertools.pairwise(by)]
            out[f"marginal_{key}_per_unit"] = [round(v, 5) for v in k]
            if min(k) > 0:
                out[f"marginal_{key}_spread"] = round(max(k) / min(k) - 1, 3)
    out["peak_rss_ratio_largest_to_smallest"] = round(by[-1]["peak_rss_mb"] /
                                                      by[0]["peak_rss_mb"], 3)
    return out


def plot(results: dict[str, Any]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for part in ("dataset", "train"):
        if part in results:
            key = "bags" if part == "dataset" else "samples_per_env"
            results[part]["checks"] = _checks(results[part]["runs"], key)
    if "extract" in results:
        results["extract"]["checks"] = {k: _checks(v, "bag_s")
                                        for k, v in results["extract"]["runs"].items() if v}
    made = []
    panels: list[tuple[str, str, list[tuple[str, list[dict[str, Any]]]], str, list[str]]] = []
    if "extract" in results:
        ex = results["extract"]["runs"]
        panels.append(("extract", "bag length (s)", list(ex.items()), "bag_s",
                       ["stages_s", "cpu_s", "wall_s"]))
    if "dataset" in results:
        panels.append(("dataset", "bags (30 s each)", [("build", results["dataset"]["runs"])],
                       "bags", ["cpu_s", "wall_s"]))
    if "train" in results:
        panels.append(("train", "samples per environment",
                       [("proposed", results["train"]["runs"])], "samples_per_env",
                       ["cpu_s", "wall_s"]))
    for name, xlabel, series, xkey, ykeys in panels:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.4))
        for label, runs in series:
            xs = [r[xkey] for r in runs]
            for yk in ykeys:
                a1.plot(xs, [r[yk] for r in runs], "o-", label=f"{label}: {yk}")
            a2.plot(xs, [r["peak_rss_mb"] for r in runs], "o-", label=label)
        for a in (a1, a2):  # linear axes: linear cost is a straight line (its intercept the
            a.set_xticks(xs, [f"{x:g}" for x in xs])  # fixed start-up cost)
            a.set_xlim(left=0)
            a.set_xlabel(xlabel)
            a.legend(fontsize=7)
            a.set_ylim(bottom=0)
        a1.set_ylabel("seconds (wall under load, CPU)")
        a2.set_ylabel("peak RSS (MB)")
        fig.suptitle(f"{name}: time and peak memory against size")
        fig.tight_layout()
        path = ROOT / "bench" / f"scaling_{name}.png"
        fig.savefig(path, dpi=80)
        plt.close(fig)
        made.append(path)
    return made


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", choices=["bags", "extract", "dataset", "train"], action="append")
    ap.add_argument("--seconds", type=float, nargs="+", default=[30, 120, 480])
    ap.add_argument("--bags", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--samples", type=int, nargs="+", default=[5000, 20000, 80000])
    ap.add_argument("--epochs", type=int, default=5)
    ap.add_argument("--repeat", type=int, default=1,
                    help="Rounds of the dataset case (medians per size).")
    ap.add_argument("--camera", default="320x180")
    ap.add_argument("--visual-rate", type=float, default=2.0)
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "auto"])
    ap.add_argument("--kinds", nargs="+", default=["geometry", "visual"],
                    choices=["geometry", "visual"], help="Extract runs to make.")
    ap.add_argument("--visual-key", default="visual",
                    help="The name of the visual series in scaling.json (another keeps the "
                         "first: e.g. visual_bf16 beside the fp32 one)")
    ap.add_argument("--plot", action="store_true", help="Only redraw the plots.")
    args = ap.parse_args()
    cam = tuple(int(v) for v in args.camera.split("x"))
    assert len(cam) == 2
    camera = (cam[0], cam[1])
    path = RESULTS / "scaling.json"
    results: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    if not args.plot:
        todo = args.only or ["extract", "dataset", "train"]
        if "bags" in todo:
            for s in args.seconds:
                sim_bag(s, 0, camera)
            for i in range(max(args.bags)):
                sim_bag(30, i, camera)
        if "extract" in todo:
            results["extract"] = bench_extract(args.seconds, camera, args.visual_rate,
                                               args.precision, args.kinds, args.visual_key)
        if "dataset" in todo:
            results["dataset"] = bench_dataset(args.bags, camera, args.repeat)
        if "train" in todo:
            results["train"] = bench_train(args.samples, args.epochs)
        for part in todo:
            if isinstance(results.get(part), dict):
                save_part(part, results[part])
        results = json.loads(path.read_text()) if path.exists() else {}
    for p in plot(results):
        print(f"wrote {p}")
    if results:  # the checks recomputed by plot()
        for part in ("extract", "dataset", "train"):
            if part in results:
                cur = json.loads(path.read_text())
                cur[part]["checks"] = results[part]["checks"]
                path.write_text(json.dumps(cur, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
