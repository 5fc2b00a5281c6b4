"""Visual features: backbone speed, encoder reconstruction, and the terrain-class probe.

    python -m bench.bench_visual                      # everything, 120 s bags
    python -m bench.bench_visual --only speed         # just frames/s
    python -m bench.bench_visual --seconds 60 --method pca
    python -m bench.bench_visual --only probe --method ae --method pca

Speed: ``Backbone.patch_tokens`` (resize + ImageNet normalisation + ViT) of random-vit (ViT-S/14
with 4 registers, the FLOPs of dinov2_vits14_reg) at 224x308 on 640x360 RGB frames, with
``torch.set_num_threads(2)``, for batch sizes 1, 4 (the default visual.batch_size) and 8; best
of 3 passes, wall time and process CPU time (both threads). The machine's load average is
recorded beside it: other jobs on the same cores slow the wall time down.

Encoder: ``ctl-train encoder`` (library call) on the ``mixed`` simulated bag, random-vit
backbone; held-out normalised MSE and fraction of variance explained.

Probe (cell level): each of the five environments' bags goes through ``ctl-data extract``
(stages elevation, visual, snapshots; visual.encoder = the mixed encoder) ->
``gridmaps.parquet``; cells with a latent, deduplicated over snapshots, get the simulator's true
class at the cell centre (``<bag>.truth.npz``); a logistic regression on (feat_0..2) is trained
on 70 % of 2 m x 2 m spatial blocks and scored on the rest; each number is the mean over
``--splits`` random block splits (seeds 0, 1, ...: a split holds out few blocks, so one split
alone moves by up to 0.3 in an environment). Reported per environment and pooled over the five
(one probe over every class of every environment), for each ``--method`` (ae, pca).

Writes ``bench/results/visual.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.probe import cells_from_gridmaps, run_probe, spatial_split, truth_class_at
from ctl_data import logs
from ctl_data.config import VisualConfig
from ctl_data.pipeline_file import load_pipeline
from ctl_data.tables import read_table
from ctl_data.visual.backbone import Backbone

ROOT = Path(__file__).resolve().parent.parent

DATA = ROOT / "bench" / "_data"
RESULTS = ROOT / "bench" / "results"
ENVS = ("park", "gravel", "sand", "bikepath", "forest")


def _textures(n: int, seed: int = 0) -> list[np.ndarray]:
    """640x360 frames of blocky random texture (the backbone's cost does not depend on them)."""
    import cv2

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        small = rng.integers(0, 256, (45, 80, 3), dtype=np.uint8)
        img = cv2.resize(small, (640, 360), interpolation=cv2.INTER_LINEAR)
        out.append(np.clip(img + rng.normal(0, 12, img.shape), 0, 255).astype(np.uint8))
    return out


def bench_speed(frames: int, threads: int) -> dict[str, Any]:
    imgs = _textures(frames)
    res: dict[str, Any] = {"image_size": [224, 308], "input": "640x360 RGB", "threads": threads,
                           "backbone": "random-vit (ViT-S/14, 4 registers)", "frames": frames,
                           "load_avg_before": list(os.getloadavg())}
    for bs in (1, 4, 8):
        bb = Backbone.from_config(VisualConfig(backbone="random-vit", num_threads=threads,
                                               batch_size=bs))
        bb.patch_tokens(imgs[:bs])  # warm-up
        best, cpu = float("inf"), float("inf")
        for _ in range(3):
            t0, c0 = time.perf_counter(), time.process_time()
            bb.patch_tokens(imgs)
            best = min(best, time.perf_counter() - t0)
            cpu = min(cpu, time.process_time() - c0)
        res[f"frames_per_s_batch{bs}"] = round(frames / best, 3)
        res[f"cpu_s_per_frame_batch{bs}"] = round(cpu / frames, 4)
        print(f"speed: batch {bs}: {frames / best:.2f} frames/s (wall), {cpu / frames:.3f} CPU "
              f"s/frame", flush=True)
    res["load_avg_after"] = list(os.getloadavg())
    return res


def sim_bag(env: str, seconds: float, seed: int) -> Path:
    """A simulated bag (with camera) of ``env``, written once and reused."""
    path = DATA / f"visual_{env}_{int(seconds)}s_seed{seed}.mcap"
    if not path.exists():
        DATA.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "ctl_data.cli", "simulate", "--env", env, "--duration",
               str(seconds), "--seed", str(seed), "--out", str(path), "--workers", "1"]
        subprocess.run(cmd, cwd=ROOT, check=True)
    return path


def truth_of(bag: Path) -> dict[str, Any]:
    path = bag.with_suffix(".truth.npz")
    if not path.exists():
        path = bag.parent / (bag.name + ".truth.npz")
    with np.load(path, allow_pickle=False) as z:
        return dict(z)


def bench_encoder(bag: Path, method: str, overrides: list[str]) -> tuple[Path, dict[str, Any]]:
    from ctl_data.visual.training import train_encoder

    cfg = load_pipeline("sim", overrides)
    out = DATA / "encoders" / f"mixed_{method}_{bag.stem}"
    t0 = time.perf_counter()
    rep = train_encoder(cfg, [bag], out, method, overwrite=True)  # type: ignore[arg-type]
    r = rep.result
    print(f"encoder: {method}: normalised MSE {r.mse:.4f}, variance explained "
          f"{r.variance_explained:.3f} ({rep.n_tokens} tokens)", flush=True)
    return out, {"method": method, "bag": bag.name, "n_tokens": rep.n_tokens,
                 "images_used": sum(b.images_used for b in rep.bags),
                 "mse_normalised": round(r.mse, 4),
                 "variance_explained": round(r.variance_explained, 4),
                 "loss_first_last": [round(r.loss_curve[0], 4), round(r.loss_curve[-1], 4)]
                 if r.loss_curve else None,
                 "weights_sha256": rep.metadata["weights_sha256"],
                 "wall_s": round(time.perf_counter() - t0, 1),
                 "timing_s": rep.metadata["timing_s"]}


def extract_cells(bag: Path, encoder: Path, overrides: list[str]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run extract on ``bag`` and return cell centres, latents and true classes."""
    out = DATA / "extract_visual" / bag.stem
    cmd = [sys.executable, "-m", "ctl_data.cli", "extract", str(bag), "--out", str(out), "--stages",
           "elevation,visual,snapshots", "--quiet", "--set", f"visual.encoder={encoder}"]
    for o in overrides:
        cmd += ["--set", o]
    subprocess.run(cmd, cwd=ROOT, check=True)
    table = read_table(out / "gridmaps.parquet", "gridmaps")
    p = load_pipeline("sim", overrides).visual.latent_dim
    xy, lat = cells_from_gridmaps(table, p)
    cls = truth_class_at(truth_of(bag), xy[:, 0], xy[:, 1])
    return xy, lat, cls


def _probe_entry(r: Any, names: list[str]) -> dict[str, Any]:
    return {"accuracy": round(r.accuracy, 4), "train_accuracy": round(r.train_accuracy, 4),
            "majority_baseline": round(r.majority_baseline, 4), "n_train": r.n_train,
            "n_test": r.n_test,
            "recall": {names[c]: round(v, 3) for c, v in r.per_class_recall.items()}}


def bench_probe(bags: dict[str, Path], encoder: Path, overrides: list[str], block: float,
                seeds: list[int]) -> dict[str, Any]:
    """Per environment and pooled; every number is the mean over the split ``seeds``."""
    names = [str(n) for n in truth_of(next(iter(bags.values())))["class_names"]]
    per_env: dict[str, Any] = {}
    pooled: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for env, bag in bags.items():
        xy, lat, cls = extract_cells(bag, encoder, overrides)
        runs = [run_probe(lat, cls, spatial_split(xy, block, 0.3, s), s) for s in seeds]
        accs = [r.accuracy for r in runs]
        per_env[env] = {"accuracy": round(float(np.mean(accs)), 4),
                        "accuracy_per_split": [round(a, 4) for a in accs],
                        "n_cells": len(cls), "split_0": _probe_entry(runs[0], names)}
        print(f"probe: {env}: {np.mean(accs):.3f} held-out (splits {np.round(accs, 3)}; "
              f"{len(cls)} cells; majority {runs[0].majority_baseline:.3f})", flush=True)
        # pooled probe: blocks are per environment (the worlds are separate)
        pooled.append((xy + 1e5 * len(pooled), lat, cls))
    xy = np.concatenate([p[0] for p in pooled])
    lat = np.concatenate([p[1] for p in pooled])
    cls = np.concatenate([p[2] for p in pooled])
    runs = [run_probe(lat, cls, spatial_split(xy, block, 0.3, s), s) for s in seeds]
    accs = [r.accuracy for r in runs]
    print(f"probe: pooled over the five: {np.mean(accs):.3f} (splits {np.round(accs, 3)}; "
          f"{len(runs[0].classes)} classes)", flush=True)
    env_accs = [v["accuracy"] for v in per_env.values()]
    return {"level": "cell (gridmaps.parquet via ctl-data extract)", "block_m": block,
            "test_fraction": 0.3, "split_seeds": seeds, "per_env": per_env,
            "mean_per_env_accuracy": round(float(np.mean(env_accs)), 4),
            "min_per_env_accuracy": round(float(min(env_accs)), 4),
            "pooled": {"accuracy": round(float(np.mean(accs)), 4),
                       "accuracy_per_split": [round(a, 4) for a in accs],
                       "n_classes": len(runs[0].classes), "split_0": _probe_entry(runs[0], names)},
            "target": ">= 0.85 held-out accuracy"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.
                                 RawDescriptionHelpFormatter)
    ap.add_argument("--only", choices=["speed", "encoder", "probe"], action="append")
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--method", choices=["ae", "pca"], action="append",
                    help="Encoder method(s) to train and probe (repeatable; default both).")
    ap.add_argument("--splits", type=int, default=3, help="Probe split seeds to average.")
    ap.add_argument("--block", type=float, default=2.0, help="Probe split block side, m.")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    logs.configure(logs.Verbosity())  # the library's progress lines (tokens sampled, ...)
    todo = set(args.only or ["speed", "encoder", "probe"])
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / "visual.json"
    results: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    if "speed" in todo:
        results["speed"] = bench_speed(args.frames, args.threads)
    methods = args.method or ["ae", "pca"]
    for key in ("encoder", "probe"):  # results of the one-method layout before per-method keys
        if key in results and not set(results[key]) <= {"ae", "pca"}:
            del results[key]
    if "encoder" in todo or "probe" in todo:
        mixed = sim_bag("mixed", args.seconds, args.seed)
        bags = {env: sim_bag(env, args.seconds, args.seed) for env in ENVS}
        for method in methods:
            encoder, results.setdefault("encoder", {})[method] = bench_encoder(
                mixed, method, args.overrides)
            if "probe" in todo:
                results.setdefault("probe", {})[method] = bench_probe(
                    bags, encoder, args.overrides, args.block, list(range(args.splits)))
    results["command"] = "python -m bench.bench_visual " + " ".join(sys.argv[1:])
    path.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
