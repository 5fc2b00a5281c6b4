"""Does ``torch.compile`` or bf16 pay for the training step on this CPU? The loss of a stage-2
T step of proposed at its shapes (10 seeds x 5 members, a batch of 128 and a recall batch of
384 rows: the member NLL plus lambda x the symmetrised KL to the teacher's labels, forward and
backward), eager against ``torch.compile`` (inductor, default mode, static shapes) and against
eager under ``torch.autocast("cpu", torch.bfloat16)``, one thread, alternating.

    .venv/bin/python -m bench.bench_compile [--steps 200] [--rounds 3]

Records the compile time (first call), the per-step times and the largest difference of the
loss and the gradients from eager fp32. Writes ``bench/results/compile.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from ctl_data.train.ensemble import VectorEnsemble, gaussian_nll, symmetrised_kl

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results" / "compile.json"


def step_loss(model: VectorEnsemble, xb: torch.Tensor, yb: torch.Tensor, xr: torch.Tensor,
              mu_t: torch.Tensor, s2_t: torch.Tensor) -> torch.Tensor:
    mu, s2 = model(xb)
    mu_r, s2_r = model(xr)
    return (gaussian_nll(mu, s2, yb) + 0.3 * symmetrised_kl(mu_r, s2_r, mu_t, s2_t)).sum()


def _grads(fn: Callable[..., torch.Tensor], model: VectorEnsemble, data: tuple[Any, ...]
           ) -> tuple[float, list[torch.Tensor]]:
    model.zero_grad(set_to_none=True)
    loss = fn(model, *data)
    loss.backward()
    return float(loss), [p.grad.detach().clone() for p in model.parameters()
                         if p.grad is not None]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    model = VectorEnsemble(18, 2, [16, 32, 32, 16], 50, generator=g)
    data = (torch.randn(50, 128, 18, generator=g), torch.randn(50, 128, 2, generator=g),
            torch.randn(50, 384, 18, generator=g), torch.randn(50, 384, 2, generator=g),
            torch.rand(50, 384, 2, generator=g) + 0.1)

    def bf16(*a: Any) -> torch.Tensor:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return step_loss(*a)
    t0 = time.perf_counter()
    compiled = torch.compile(step_loss, dynamic=False)
    ref = _grads(step_loss, model, data)
    comp = _grads(compiled, model, data)
    compile_s = time.perf_counter() - t0
    low = _grads(bf16, model, data)
    fns = {"eager_fp32": step_loss, "compiled_fp32": compiled, "eager_bf16_autocast": bf16}
    times: dict[str, list[float]] = {k: [] for k in fns}
    load0 = os.getloadavg()
    for r in range(args.rounds):
        for name, fn in (fns.items() if r % 2 == 0 else reversed(fns.items())):
            t1 = time.perf_counter()
            for _ in range(args.steps):
                _grads(fn, model, data)
            times[name].append((time.perf_counter() - t1) / args.steps * 1e3)
    base = statistics.median(times["eager_fp32"])

    def diff(other: tuple[float, list[torch.Tensor]]) -> dict[str, float]:
        return {"loss_abs": abs(other[0] - ref[0]),
                "grad_max_abs": max(float((a - b).abs().max())
                                    for a, b in zip(ref[1], other[1], strict=True)),
                "grad_max_rel": max(float(((a - b).abs() / b.abs().clamp_min(1e-6)).max())
                                    for a, b in zip(ref[1], other[1], strict=True))}
    out = {"command": "python -m bench.bench_compile " + " ".join(
        f"--{k} {v}" for k, v in vars(args).items()),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "cpus": os.cpu_count(),
        "threads": 1, "torch": torch.__version__, "machine_shared": True,
        "loadavg_start_end": [round(x, 2) for x in (*load0, *os.getloadavg())],
        "compile_first_call_s": round(compile_s, 1),
        "ms_per_step": {k: [round(x, 3) for x in v] for k, v in times.items()},
        "speedup_vs_eager_fp32_median": {k: round(base / statistics.median(v), 3)
                                         for k, v in times.items()},
        "difference_from_eager_fp32": {"compiled_fp32": diff(comp),
                                       "eager_bf16_autocast": diff(low)}}
    print(json.dumps(out, indent=1), flush=True)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
