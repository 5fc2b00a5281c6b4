"""The backbone's attention on this CPU: torch's ``scaled_dot_product_attention`` against the
same attention written out (``softmax(q k^T s) v``), per precision and thread count, beside the
block's MLP for scale, at the backbone's shape (ViT-S/14: 384 wide, 6 heads; 224 x 308 images:
16 x 22 patches + the class token + 4 registers = 357 tokens; batches of 4, as
``visual.batch_size``). Also each one's error against float64.

    .venv/bin/python -m bench.bench_attention [--tokens 357] [--batch 4] [--repeats 30]

Why (issue 31): py-spy over ``ctl-data extract`` of a 60 s claim bag (world 0, park-r0: 121
images) puts 10.5 s of its 18.4 s wall time in the backbone thread, and more of it in the
attention's ``scaled_dot_product_attention`` call than in the MLP, which has about four times
its arithmetic. Writes ``bench/results/attention.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path
from typing import Any

import torch
from torch.nn import functional as F

RESULTS = Path(__file__).resolve().parents[1] / "bench" / "results" / "attention.json"


def _time(f: Any, repeats: int) -> float:
    with torch.no_grad():
        for _ in range(3):
            f()
        t = time.perf_counter()
        for _ in range(repeats):
            f()
    return (time.perf_counter() - t) / repeats


def _in_model(q64: torch.Tensor, k64: torch.Tensor, v64: torch.Tensor, ref: torch.Tensor,
              scale: float, threads: int, repeats: int) -> list[dict[str, Any]]:
    """The same two ways on q, k, v laid out as the ViT hands them over: (B, heads, N, d)
    views of the projections' (B, N, heads * d) outputs (not contiguous), under bf16 autocast,
    as ``ctl_data/visual/vit.py`` calls them. Each way timed ``rounds`` times, alternating; the
    median is kept, the spread beside it."""
    b, h, n, d = q64.shape

    def as_model(t: torch.Tensor) -> torch.Tensor:
        return t.transpose(1, 2).reshape(b, n, h * d).to(torch.bfloat16).view(b, n, h, d) \
            .transpose(1, 2)

    q, k, v = as_model(q64), as_model(k64), as_model(v64)
    ways = {
        "sdpa_in_model": lambda: F.scaled_dot_product_attention(q, k, v, scale=scale),
        "written_out_in_model": lambda: torch.softmax((q @ k.transpose(-1, -2)) * scale,
                                                      -1) @ v,
    }
    times: dict[str, list[float]] = {name: [] for name in ways}
    with torch.autocast("cpu", dtype=torch.bfloat16):
        for _ in range(5):
            for name, f in ways.items():
                times[name].append(_time(f, repeats) * 1e3)
        errs = {name: (f().double() - ref).abs() for name, f in ways.items()}
    return [{"threads": threads, "dtype": "bfloat16", "op": name,
             "ms": round(statistics.median(ts), 3), "ms_rounds": [round(t, 2) for t in ts],
             "max_abs_error": float(errs[name].max()),
             "rms_error_rel": float(errs[name].pow(2).mean().sqrt() / ref.pow(2).mean().sqrt())}
            for name, ts in times.items()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tokens", type=int, default=357)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--hidden", type=int, default=384)
    ap.add_argument("--heads", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--out", type=Path, default=RESULTS)
    a = ap.parse_args(argv)
    g = torch.Generator().manual_seed(0)
    d = a.hidden // a.heads
    scale = d ** -0.5
    shape = (a.batch, a.heads, a.tokens, d)
    q64, k64, v64 = (torch.randn(shape, generator=g, dtype=torch.float64) for _ in range(3))
    ref = F.scaled_dot_product_attention(q64, k64, v64, scale=scale)
    rows = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for dt in (torch.bfloat16, torch.float32):
            q, k, v = q64.to(dt), k64.to(dt), v64.to(dt)
            x = torch.randn(a.batch, a.tokens, a.hidden, generator=g).to(dt)
            fc1 = torch.nn.Linear(a.hidden, 4 * a.hidden).to(dt)
            fc2 = torch.nn.Linear(4 * a.hidden, a.hidden).to(dt)
            ways = {
                "sdpa": lambda q=q, k=k, v=v: F.scaled_dot_product_attention(q, k, v,
                                                                              scale=scale),
                "written_out": lambda q=q, k=k, v=v: torch.softmax(
                    (q @ k.transpose(-1, -2)) * scale, -1) @ v,
            }
            for name, f in ways.items():
                with torch.no_grad():
                    err = (f().double() - ref).abs()
                rows.append({"threads": threads, "dtype": str(dt).split(".")[1], "op": name,
                             "ms": round(_time(f, a.repeats) * 1e3, 3),
                             "max_abs_error": float(err.max()),
                             "rms_error_rel": float(err.pow(2).mean().sqrt()
                                                    / ref.pow(2).mean().sqrt())})
            if dt == torch.bfloat16:
                rows.extend(_in_model(q64, k64, v64, ref, scale, threads, a.repeats))
            rows.append({"threads": threads, "dtype": str(dt).split(".")[1], "op": "mlp",
                         "ms": round(_time(lambda x=x, fc1=fc1, fc2=fc2: fc2(F.gelu(fc1(x))),
                                           a.repeats) * 1e3, 3)})
    for r in rows:
        err = (f"  max err {r['max_abs_error']:.4f}, rel rms {r['rms_error_rel']:.4f}"
               if "max_abs_error" in r else "")
        print(f"threads {r['threads']} {r['dtype']:9s} {r['op']:12s} {r['ms']:8.2f} ms{err}")
    out = {"shape": {"batch": a.batch, "heads": a.heads, "tokens": a.tokens, "head_dim": d},
           "torch": torch.__version__, "repeats": a.repeats, "rows": rows,
           "load_avg": [round(x, 2) for x in os.getloadavg()],
           "bench_command": "python -m bench.bench_attention"}
    a.out.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
