"""Seeds as a batch dimension: 10 seeds of a method in one vectorised model vs 10 runs of one seed.

Both sides run ``run_continual`` on the same synthetic dataset (3 environments, ``--n`` samples
each), the same method and the same epochs (early stopping off: patience above the checks, so
every seed runs every epoch on both sides), one torch thread, in this one process, side by
side: ``--seed-mode vectorised`` (one job per method, the seeds x members in the batched weights)
and ``--seed-mode per-seed`` (one job per seed, as 10 separate runs, without their process start
and imports, so the per-seed side is if anything faster than 10 real runs). The two sides
alternate ``--rounds`` times, so load from other processes hits both alike; the load average is
recorded before and after each timing. Also checked: the two sides' checkpoints are bit-identical.
Cases (``--cases``, ``method:recall_loss``): proposed with the plain ELBO (the ``benchmark``
preset's loss), proposed with the InfoVAE loss (this project's variant: its MMD kernels are
O(B^2) per seed and step, work that batching seeds does not remove) and wvn (T only).
Writes ``bench/results/seeds.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.train.config import build_train_config
from ctl_data.train.continual import RunRequest, run_continual

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results" / "seeds.json"


def _load() -> list[float]:
    return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]


def _same_tensors(a: Path, b: Path) -> bool:
    files = sorted(a.rglob("*.safetensors"))
    for f in files:
        ta, tb = load_file(str(f)), load_file(str(b / f.relative_to(a)))
        if ta.keys() != tb.keys() or any(not torch.equal(ta[k], tb[k]) for k in ta):
            return False
    return bool(files)


def bench_case(data: Path, tmp: Path, method: str, loss: str, seeds: list[int], epochs: int,
               rounds: int) -> dict[str, Any]:
    e = epochs
    overrides = [f"train.t_budget.max_epochs={e}", f"train.t_budget.check_every={e}",
                 f"train.t_budget.patience={e}", f"train.r_budget.max_epochs={e}",
                 f"train.r_budget.check_every={e}", f"train.r_budget.patience={e}",
                 "train.recall.samples_saved=64", f"train.recall.loss={loss}"]
    cfg = build_train_config("quick", overrides)
    times: dict[str, list[float]] = {"vectorised": [], "per-seed": []}
    loads: dict[str, list[list[float]]] = {"vectorised": [], "per-seed": []}
    identical = []
    for r in range(rounds):
        runs = {}
        for mode in ("vectorised", "per-seed"):
            before = _load()
            t0 = time.perf_counter()
            runs[mode] = run_continual(RunRequest(
                data, ["d1", "d2", "d3"], [method], seeds, cfg, out=tmp / "runs",
                run_id=f"{method}-{loss}-{mode}-{r}", seed_mode=mode))
            times[mode].append(time.perf_counter() - t0)
            loads[mode].append(before + _load())
            print(f"{method} {loss} round {r} {mode}: {times[mode][-1]:.1f} s, load "
                  f"{loads[mode][-1]}", flush=True)
        identical.append(_same_tensors(runs["vectorised"], runs["per-seed"]))
    ratios = [p / v for p, v in zip(times["per-seed"], times["vectorised"], strict=True)]
    return {"method": method, "recall_loss": loss if method in ("proposed", "ngr") else None,
            "vectorised_s": [round(t, 1) for t in times["vectorised"]],
            "per_seed_s": [round(t, 1) for t in times["per-seed"]],
            "loadavg_before_after": loads,
            "ratio_per_round": [round(x, 2) for x in ratios],
            "ratio_median": round(statistics.median(ratios), 2),
            "checkpoints_bit_identical": all(identical)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000, help="Samples per synthetic environment.")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--epochs", type=int, default=10, help="Epochs of T and of R per stage.")
    ap.add_argument("--cases", default="proposed:elbo,proposed:infovae,wvn:elbo")
    ap.add_argument("--rounds", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(1)
    seeds = list(range(args.seeds))
    cases = []
    with tempfile.TemporaryDirectory() as tmp:
        data = make_synthetic_dataset(Path(tmp) / "data", envs=3, n=args.n, seed=0)
        for case in args.cases.split(","):
            method, loss = case.split(":")
            cases.append(bench_case(data, Path(tmp), method, loss, seeds, args.epochs,
                                    args.rounds))
    out: dict[str, Any] = {
        "command": "python -m bench.bench_seeds " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "cpus": os.cpu_count(), "threads": 1, "torch": torch.__version__,
        "envs": 3, "samples_per_env": args.n, "seeds": args.seeds, "epochs_t": args.epochs,
        "epochs_r": args.epochs, "members": 5, "batch_size": 128, "target_ratio": 4.0,
        "cases": cases,
    }
    print(json.dumps(out), flush=True)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
