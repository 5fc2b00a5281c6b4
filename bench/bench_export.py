"""The exported ONNX ensemble in onnxruntime against the torch model: one MPPI batch.

One MPPI step of ``ctl-train navigate`` asks the ensemble for 1024 rollouts x 30 steps = 30720
rows. A checkpoint of the default architecture (5 members, hidden [16, 32, 32, 16], inputs
16 phi + vx, wz) is trained for two epochs on a synthetic dataset and exported with
``ctl-train export``'s code; then, one thread each (``torch.set_num_threads(1)``; onnxruntime
with one intra-op and one inter-op thread, sequential), the same 30720 rows go through

- torch: what ``ctl-train predict`` computes (z-scoring in numpy, the batched forward,
  :func:`ctl_data.train.ensemble.predict`, de-normalising to label units);
- onnxruntime: ``session.run`` of the exported graph (the same steps inside).

The two alternate in ``--rounds`` rounds of ``--calls`` calls each, so load from other
processes hits both alike; medians per round, their ratio, and the largest difference of the
outputs. Writes ``bench/results/export.json``.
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

import numpy as np
import torch

from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.train.checkpoints import StageCheckpoint, load_stage
from ctl_data.train.config import build_train_config
from ctl_data.train.continual import RunRequest, run_continual
from ctl_data.train.ensemble import predict
from ctl_data.train.export import export_checkpoint

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results" / "export.json"
ROLLOUTS, STEPS = 1024, 30


def _load() -> list[float]:
    return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]


def torch_predict(ck: StageCheckpoint, phi: np.ndarray, v: np.ndarray) -> list[np.ndarray]:
    """``ctl-train predict``'s numbers for rows (phi, v), label units."""
    mom = predict(ck.ensemble, ck.norm.x(np.concatenate([phi, v], 1)))
    n = ck.norm
    return [mom.mu.numpy() * n.y_std + n.y_mean, mom.s2_ale.numpy() * n.y_std ** 2,
            mom.s2_epi.numpy() * n.y_std ** 2]


def _time(fn: Any, calls: int) -> list[float]:
    out = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1000)
    return out


def main() -> None:
    import onnxruntime as ort

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--calls", type=int, default=20, help="Timed calls per side and round.")
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        data = make_synthetic_dataset(Path(tmp) / "data", envs=1, n=600, seed=0)
        cfg = build_train_config("quick", ["train.t_budget.max_epochs=2",
                                           "train.t_budget.check_every=1"])
        run = run_continual(RunRequest(data, ["d1"], ["wvn"], [0], cfg, out=Path(tmp) / "runs",
                                       run_id="r"))
        ck = load_stage(run / "wvn" / "seed-0" / "stage-1-d1")
        model = export_checkpoint(ck.folder, Path(tmp) / "model.onnx")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        sess = ort.InferenceSession(str(model), opts, providers=["CPUExecutionProvider"])
        size_kib = model.stat().st_size / 1024
    rng = np.random.default_rng(0)
    rows = ROLLOUTS * STEPS
    n = ck.norm
    x = (n.x_mean + n.x_std * rng.standard_normal((rows, len(n.x_mean)))).astype(np.float32)
    p = len(ck.columns["phi_columns"])
    phi, v = np.ascontiguousarray(x[:, :p]), np.ascontiguousarray(x[:, p:])
    ours = torch_predict(ck, phi, v)
    theirs = sess.run(None, {"phi": phi, "v": v})
    max_diff = max(float(np.abs(a - b).max()) for a, b in zip(ours, theirs, strict=True))
    sides = {"torch": lambda: torch_predict(ck, phi, v),
             "onnxruntime": lambda: sess.run(None, {"phi": phi, "v": v})}
    for fn in sides.values():  # warm-up
        _time(fn, 3)
    medians: dict[str, list[float]] = {k: [] for k in sides}
    loads = []
    for r in range(args.rounds):
        before = _load()
        for name, fn in sides.items():
            medians[name].append(statistics.median(_time(fn, args.calls)))
        loads.append(before + _load())
        print(f"round {r}: torch {medians['torch'][-1]:.2f} ms, onnxruntime "
              f"{medians['onnxruntime'][-1]:.2f} ms, load {loads[-1]}", flush=True)
    ratios = [t / o for t, o in zip(medians["torch"], medians["onnxruntime"], strict=True)]
    out: dict[str, Any] = {
        "command": f"python -m bench.bench_export --rounds {args.rounds} --calls {args.calls}",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "cpus": os.cpu_count(), "threads": 1, "torch": torch.__version__,
        "onnxruntime": ort.__version__, "rows": rows, "rollouts": ROLLOUTS, "steps": STEPS,
        "members": ck.ensemble.members, "hidden": ck.ensemble.hidden,
        "inputs": {"phi": p, "v": len(ck.columns["v_columns"])}, "model_kib": round(size_kib, 1),
        "torch_ms_median_per_round": [round(t, 2) for t in medians["torch"]],
        "onnxruntime_ms_median_per_round": [round(t, 2) for t in medians["onnxruntime"]],
        "torch_ms": round(statistics.median(medians["torch"]), 2),
        "onnxruntime_ms": round(statistics.median(medians["onnxruntime"]), 2),
        "torch_over_onnxruntime": round(statistics.median(ratios), 2),
        "max_abs_difference": max_diff, "loadavg_before_after": loads,
        "note": "shared 2-core machine: medians of alternating rounds",
    }
    print(json.dumps(out), flush=True)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
