"""Where a training stage's time goes: stage 2 of proposed, 10 seeds, the claim's budget
(``benchmark``) cut to a few epochs, one torch thread, under ``torch.profiler``.

    .venv/bin/python -m bench.bench_profile [--epochs-t 2] [--epochs-r 2] [--n 14688]

The stage (:mod:`bench.stage2`: a synthetic d1, d2 of the demo's d2 size) runs twice: once
without the profiler (its wall time, T's and R's fit loops, per step) and once under it, with
the regions named below, and every operator's self time is put in one bucket:

- ``matmul``: the batched matrix products of the forward passes (aten bmm/baddbmm/mm/addmm);
- ``autograd``: everything under the backward pass (its matrix products apart:
  ``autograd_matmul``);
- ``optimiser``: everything under ``Optimizer.step`` (Adam, foreach);
- ``recall_draw``: drawing a recall batch (R^{i-1} decodes, T^{i-1} labels; no grad);
- ``data``: reading the splits, the batch permutations and gathers;
- ``validation``, ``evaluate_and_write``: the checks and the stage's end (tests, checkpoints);
- ``other_ops``: the remaining element-wise and reduction operators of the forward passes;
- ``python``: time in the named regions outside any operator (Python between operators).

The FLOPs are counted from the matrix products' recorded shapes (2 B n k m per product,
forward and backward); the achieved rate is set against this CPU's measured peak (one thread,
a 1024^3 fp32 and bf16 GEMM) and against the rate torch reaches on the step's own shapes. The
operator count times the measured cost of an empty operator is the dispatch estimate (a part
of the operators' self time). The profiler slows the run: its fractions are of the profiled
run, the seconds per step are the unprofiled ones. Writes ``bench/results/profile.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.profiler import ProfilerActivity, profile, record_function

from bench.stage2 import (
    CLAIM_EPOCHS_R,
    CLAIM_EPOCHS_T,
    DEMO_D2_SAMPLES,
    prepare,
    run_stage2,
    stage_overrides,
)

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results" / "profile.json"
MATMULS = {"aten::bmm", "aten::baddbmm", "aten::mm", "aten::addmm"}
#: Regions (record_function names) that are buckets of their own.
REGIONS = ("recall_draw", "validation", "evaluate_and_write", "data")


def _flops(name: str, shapes: list[list[int]]) -> int:
    """2 B n k m of one matrix product from its input shapes."""
    a, b = (shapes[1], shapes[2]) if name in ("aten::baddbmm", "aten::addmm") else \
        (shapes[0], shapes[1])
    if len(a) == 3:
        return 2 * a[0] * a[1] * a[2] * b[2]
    return 2 * a[0] * a[1] * b[1]


def _bucket(ev: Any) -> str:
    """The bucket of an operator: the nearest region among its ancestors decides."""
    node, backward, optim = ev, False, False
    region = None
    while node is not None:
        name = node.name
        if name.startswith("Optimizer.step"):
            optim = True
        if name.startswith("autograd::engine") or name.endswith("Backward0") \
                or name.endswith("Backward1"):
            backward = True
        if region is None and name in REGIONS:
            region = name
        node = node.cpu_parent
    if optim:
        return "optimiser"
    if region is not None and not backward:
        return region
    if backward:
        return "autograd_matmul" if ev.name in MATMULS else "autograd"
    if ev.name in ("aten::randperm", "aten::index"):
        return "data"
    return "matmul" if ev.name in MATMULS else "other_ops"


def _wrapped(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    def run(*a: Any, **k: Any) -> Any:
        with record_function(name):
            return fn(*a, **k)
    return run


def _patch_regions() -> list[tuple[Any, str, Any]]:
    """Name the regions in the modules that call them; returns what to put back."""
    import ctl_data.train.fit as fit
    import ctl_data.train.stage as stage
    import ctl_data.train.terms as terms
    saved = []
    for mod, attr, region in ((fit, "recall", "recall_draw"), (terms, "recall", "recall_draw"),
                              (stage, "read_training_split", "data"),
                              (stage, "_finish_stage", "evaluate_and_write"),
                              (stage, "_recall_quality", "evaluate_and_write"),
                              (stage, "_recall_samples", "evaluate_and_write")):
        saved.append((mod, attr, getattr(mod, attr)))
        setattr(mod, attr, _wrapped(region, getattr(mod, attr)))
    orig_fit = fit._early_stopping_fit

    def early(model: Any, seeds: int, budget: Any, epoch_fn: Any, val_fn: Any) -> Any:
        return orig_fit(model, seeds, budget, epoch_fn, _wrapped("validation", val_fn))
    saved.append((fit, "_early_stopping_fit", orig_fit))
    fit._early_stopping_fit = early  # type: ignore[assignment]
    return saved


def _rate(fn: Callable[[], Any], flops: float, seconds: float = 1.0) -> float:
    """FLOP/s of ``fn`` (``flops`` each call), run for about ``seconds``."""
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return flops * n / (time.perf_counter() - t0)


def peaks() -> dict[str, float]:
    """One thread's GFLOP/s: a large GEMM (fp32, bf16) and the step's own shapes."""
    a = torch.randn(1024, 1024)
    ab = a.bfloat16()
    w = torch.randn(50, 32, 32)
    h = torch.randn(50, 128, 32)
    hr = torch.randn(50, 384, 32)
    return {"gemm_1024_fp32": _rate(lambda: a @ a, 2 * 1024**3) / 1e9,
            "gemm_1024_bf16": _rate(lambda: ab @ ab, 2 * 1024**3) / 1e9,
            "bmm_50x128x32x32_fp32": _rate(lambda: torch.bmm(h, w), 2 * 50 * 128 * 32 * 32) / 1e9,
            "bmm_50x384x32x32_fp32": _rate(lambda: torch.bmm(hr, w), 2 * 50 * 384 * 32 * 32)
            / 1e9}


def empty_op_us() -> float:
    """Microseconds of one operator on a 1-element tensor (dispatch and allocation)."""
    x = torch.ones(1)
    for _ in range(1000):
        x + x
    n, t0 = 20000, time.perf_counter()
    for _ in range(n):
        x + x
    return (time.perf_counter() - t0) / n * 1e6


def profiled(stage1: Path, out: Path, method: str, seeds: int, overrides: list[str]
             ) -> dict[str, Any]:
    saved = _patch_regions()
    try:
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof, \
                record_function("stage"):
            res = run_stage2(stage1, out, method, seeds, overrides)
    finally:
        for mod, attr, fn in saved:
            setattr(mod, attr, fn)
    buckets: dict[str, float] = defaultdict(float)
    flops: dict[str, int] = defaultdict(int)
    ops: Counter[str] = Counter()
    names: Counter[tuple[str, str]] = Counter()
    stage_us = 0.0
    for ev in prof.events():
        if ev.name == "stage":
            stage_us = ev.cpu_time_total
        if ev.name == "stage" or ev.name in REGIONS or ev.name.startswith("Optimizer.step") \
                or ev.name.startswith("autograd::engine") or "Backward" in ev.name:
            if ev.name == "stage" or ev.name in REGIONS:
                buckets["python"] += ev.self_cpu_time_total
            else:
                buckets[_bucket(ev)] += ev.self_cpu_time_total
            continue
        b = _bucket(ev)
        buckets[b] += ev.self_cpu_time_total
        if ev.cpu_parent is not None and ev.cpu_parent.name in MATMULS:
            continue  # a product inside a product (matmul -> bmm): counted once
        if ev.name in MATMULS and ev.input_shapes:
            flops[b] += _flops(ev.name, ev.input_shapes)
        if ev.name.startswith("aten::"):
            ops[b] += 1
            names[(b, ev.name)] += 1
    total = sum(buckets.values())
    return {"result": res, "stage_us": stage_us, "buckets_s": {k: v / 1e6 for k, v in
                                                                buckets.items()},
            "fractions": {k: round(v / total, 4) for k, v in
                          sorted(buckets.items(), key=lambda kv: -kv[1])},
            "flops": dict(flops), "leaf_ops": dict(ops),
            "top_ops": {f"{b} {n}": c for (b, n), c in names.most_common(40)}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=DEMO_D2_SAMPLES, help="Samples per environment.")
    ap.add_argument("--method", default="proposed")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--epochs-t", type=int, default=2)
    ap.add_argument("--epochs-r", type=int, default=2)
    ap.add_argument("--work", type=Path, default=None, help="Keep the data here (reused).")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    torch.set_num_threads(1)
    overrides = stage_overrides(args.epochs_t, args.epochs_r)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.work or Path(tmp)
        stage1 = prepare(root, args.n, args.method, args.seeds)
        peak0 = peaks()
        load0 = os.getloadavg()
        plain = run_stage2(stage1, Path(tmp) / "plain", args.method, args.seeds, overrides)
        prof = profiled(stage1, Path(tmp) / "prof", args.method, args.seeds, overrides)
        load1 = os.getloadavg()
        peaks_after = peaks()
    # the machine is shared: the best of a measurement before and one after the runs
    peak = {k: max(v, peaks_after[k]) for k, v in peak0.items()}
    empty = empty_op_us()
    steps_t, steps_r = plain["steps_t"], plain["steps_r"]
    fl = prof["flops"]
    step_flops_t = sum(v for k, v in fl.items() if k != "validation" and k != "data"
                       and k != "evaluate_and_write") / max(steps_t + steps_r, 1)
    matmul_flops = sum(fl.values())
    fit_s = plain["t_fit_s"] + plain["r_fit_s"]
    n_ops = sum(prof["leaf_ops"].values())
    b = prof["buckets_s"]
    total_prof = sum(b.values())
    per_step_t = plain["t_fit_s"] / max(steps_t, 1)
    per_step_r = plain["r_fit_s"] / max(steps_r, 1)
    out = {
        "command": "python -m bench.bench_profile " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()
            if k not in ("work", "out") and v is not None),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "cpus": os.cpu_count(), "threads": 1, "torch": torch.__version__,
        "machine_shared": True, "loadavg_start_end": [round(x, 2) for x in (*load0, *load1)],
        "method": args.method, "seeds": args.seeds, "members": 5, "stage": 2,
        "train_rows": plain["train_rows"], "batch_size": 128,
        "epochs_t": args.epochs_t, "epochs_r": args.epochs_r, "steps_t": steps_t,
        "steps_r": steps_r,
        "unprofiled": {"stage_s": round(plain["wall_s"], 2), "t_fit_s": round(plain["t_fit_s"], 2),
                       "r_fit_s": round(plain["r_fit_s"], 2),
                       "ms_per_t_step": round(per_step_t * 1e3, 3),
                       "ms_per_r_step": round(per_step_r * 1e3, 3)},
        "claim_budget_stage_s_extrapolated": round(
            per_step_t * steps_t / args.epochs_t * CLAIM_EPOCHS_T
            + per_step_r * steps_r / max(args.epochs_r, 1) * CLAIM_EPOCHS_R, 1),
        "profiled_stage_s": round(prof["stage_us"] / 1e6, 2),
        "profiler_slowdown": round(prof["stage_us"] / 1e6 / plain["wall_s"], 2),
        "fractions_of_profiled": prof["fractions"],
        "seconds_profiled": {k: round(v, 3) for k, v in b.items()},
        "matmul_flops": {k: int(v) for k, v in fl.items()},
        "matmul_flops_per_fit_step": int(step_flops_t),
        "achieved_gflops_whole_fit": round(matmul_flops / fit_s / 1e9, 3),
        "achieved_gflops_in_matmul_kernels": round(
            matmul_flops / max(b.get("matmul", 0) + b.get("autograd_matmul", 0), 1e-9) / 1e9, 2),
        "peak_gflops_one_thread": {k: round(v, 1) for k, v in peak.items()},
        "fraction_of_fp32_peak_whole_fit": round(
            matmul_flops / fit_s / 1e9 / peak["gemm_1024_fp32"], 4),
        "aten_ops": prof["leaf_ops"], "aten_ops_total": n_ops,
        "aten_ops_per_fit_step": round(n_ops / max(steps_t + steps_r, 1), 1),
        "top_aten_ops": prof["top_ops"],
        "empty_op_us": round(empty, 2),
        "dispatch_estimate_fraction": round(n_ops * empty / 1e6 / total_prof, 3),
    }
    print(json.dumps(out, indent=1), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
