"""Trainer benchmarks -> bench/results/train.json.

1. Vectorised ensemble (one module, batched weights over M, one Adam) against a Python loop of M
   separate models with M Adam optimisers: same data, same epochs, same per-member batch order,
   one torch thread; per-epoch time and the ratio (target >= 3x).
2. Wall time of ``ctl-train continual --method all --seeds 3 --budget quick`` over d1..d5 of a
   synthetic dataset (5 envs x ``--n`` samples), with ``--workers``.

    .venv/bin/python -m bench.bench_train [--n 4500] [--workers 2] [--skip-run]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.train.config import build_train_config
from ctl_data.train.continual import RunRequest, run_continual
from ctl_data.train.ensemble import (
    VectorEnsemble,
    gaussian_nll,
    member_batches,
)
from ctl_data.train.registry import parse_methods
from tests.train.reference import LoopEnsemble

RESULTS = Path(__file__).resolve().parent / "results" / "train.json"


def _epoch_vectorised(model: VectorEnsemble, opt: torch.optim.Optimizer, x: torch.Tensor,
                      y: torch.Tensor, bs: int) -> None:
    for idx in member_batches(len(x), model.members, bs):
        loss = gaussian_nll(*model(x[idx]), y[idx]).sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()


def _epoch_loop(nets: LoopEnsemble, opts: list[torch.optim.Optimizer], x: torch.Tensor,
                y: torch.Tensor, bs: int) -> None:
    for idx in member_batches(len(x), len(nets.nets), bs):
        for m, (net, opt) in enumerate(zip(nets.nets, opts, strict=True)):
            loss = gaussian_nll(*net(x[idx[m]]), y[idx[m]])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()


def bench_ensemble(n: int = 3600, epochs: int = 5, members: int = 5, bs: int = 128,
                   rounds: int = 5) -> dict[str, float]:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    x, y = torch.randn(n, 20), torch.randn(n, 2)
    vec = VectorEnsemble(20, 2, [16, 32, 32, 16], members)
    loop = LoopEnsemble.from_vectorised(vec)
    opt = torch.optim.Adam(vec.parameters(), lr=1e-3, foreach=True)
    opts = [torch.optim.Adam(net.parameters(), lr=1e-3, foreach=True) for net in loop.nets]
    _epoch_vectorised(vec, opt, x, y, bs)  # warm-up
    _epoch_loop(loop, opts, x, y, bs)
    # interleaved rounds, so that load from other processes hits both sides alike
    t_vec, t_loop = [], []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(epochs):
            _epoch_vectorised(vec, opt, x, y, bs)
        t_vec.append((time.perf_counter() - t0) / epochs)
        t0 = time.perf_counter()
        for _ in range(epochs):
            _epoch_loop(loop, opts, x, y, bs)
        t_loop.append((time.perf_counter() - t0) / epochs)
    ratios = sorted(a / b for a, b in zip(t_loop, t_vec, strict=True))
    return {"samples": n, "members": members, "batch_size": bs, "epochs_per_round": epochs,
            "rounds": rounds, "threads": 1,
            "vectorised_s_per_epoch": round(statistics.median(t_vec), 5),
            "loop_s_per_epoch": round(statistics.median(t_loop), 5),
            "ratio_median": round(statistics.median(ratios), 2),
            "ratio_min": round(ratios[0], 2), "ratio_max": round(ratios[-1], 2)}


def bench_quick_run(n: int, workers: int, seeds: int = 3) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        data = make_synthetic_dataset(Path(tmp) / "data", envs=5, n=n, seed=0)
        cfg = build_train_config("quick")
        t0 = time.perf_counter()
        run_continual(RunRequest(data, [f"d{i}" for i in range(1, 6)], parse_methods("all"),
                                 list(range(seeds)), cfg, out=Path(tmp) / "runs",
                                 run_id="bench", workers=workers))
        wall = time.perf_counter() - t0
    return {"envs": 5, "samples_per_env": n, "methods": 6, "seeds": seeds, "workers": workers,
            "budget": "quick", "wall_s": round(wall, 1), "target_s": 900}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=4500, help="Samples per synthetic environment.")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--skip-run", action="store_true", help="Only the ensemble benchmark.")
    args = ap.parse_args()
    out = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    out["machine"] = {"cpus": os.cpu_count(), "python": platform.python_version(),
                      "torch": torch.__version__}
    out["ensemble_vectorised_vs_loop"] = bench_ensemble()
    print(json.dumps(out["ensemble_vectorised_vs_loop"]), flush=True)
    if not args.skip_run:
        out["continual_all_seeds3_quick"] = bench_quick_run(args.n, args.workers)
        print(json.dumps(out["continual_all_seeds3_quick"]), flush=True)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
