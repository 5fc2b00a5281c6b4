"""Each change to the training step, side by side in one run: stage 2 of a method (``--method``,
default proposed; 10 seeds, the
``benchmark`` budget cut to a few epochs, one torch thread) trained by several revisions of the
code, alternating, from the same stage-1 checkpoints; their wall times and whether their
checkpoints are bit-identical to the first revision's (else the largest difference of a weight
and of a logged number, and the test NLL of both).

    .venv/bin/python -m bench.bench_step --revs BASE,REV1,REV2[,...] [--variants bf16]

A revision is a git commit (its ``ctl_data`` is exported with ``git archive`` and put first on
the child's path) or ``worktree`` (the files as they are). ``--variants bf16`` adds the last
revision run under ``torch.autocast("cpu", torch.bfloat16)`` (the batched products in bf16).
Each run is a process of its own (:mod:`bench.stage2` ``--child``); the machine may be shared:
the load average is recorded with each time, and rounds alternate the revisions so load hits
all of them alike. Writes ``bench/results/step.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from bench.stage2 import DEMO_D2_SAMPLES, prepare

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results" / "step.json"


def export(rev: str, dest: Path) -> Path:
    """The ``ctl_data`` of ``rev`` under ``dest`` (``worktree``: this checkout's)."""
    if rev == "worktree":
        return ROOT
    out = dest / rev
    if not (out / "ctl_data").exists():
        out.mkdir(parents=True)
        tar = out / "src.tar"
        with tar.open("wb") as f:
            subprocess.run(["git", "archive", rev, "ctl_data", "schemas", "pipelines"],
                           cwd=ROOT, check=True, stdout=f)
        with tarfile.open(tar) as t:
            t.extractall(out, filter="data")
    return out


def run_child(src: Path, stage1: Path, out: Path, args: argparse.Namespace,
              autocast: bool) -> dict[str, Any]:
    code = ("import sys, runpy, torch\n"
            f"sys.path.insert(0, {str(src)!r})\n"
            f"sys.argv = ['stage2', '--child', '--stage1', {str(stage1)!r}, '--out', "
            f"{str(out)!r}, '--seeds', '{args.seeds}', '--method', '{args.method}', "
            f"'--epochs-t', '{args.epochs_t}', "
            f"'--epochs-r', '{args.epochs_r}']\n"
            + ("with torch.autocast('cpu', dtype=torch.bfloat16):\n    " if autocast else "")
            + "runpy.run_module('bench.stage2', run_name='__main__')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(dict.fromkeys([str(src), str(ROOT)]))}
    load0 = os.getloadavg()
    proc = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, check=True,
                          capture_output=True, text=True)
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    res["loadavg_before_after"] = [round(x, 2) for x in (*load0, *os.getloadavg())]
    return res


def compare(a: Path, b: Path) -> dict[str, Any]:
    """Bit-identity of two stage-2 run trees, else the largest differences."""
    worst_w, identical = 0.0, True
    files = sorted(a.rglob("*.safetensors"))
    for f in files:
        ta, tb = load_file(str(f)), load_file(str(b / f.relative_to(a)))
        for k in ta:
            if not torch.equal(ta[k], tb[k]):
                identical = False
                worst_w = max(worst_w, float((ta[k].float() - tb[k].float()).abs().max()))
    nll_a, nll_b, worst_loss = [], [], 0.0
    for m in sorted(a.rglob("meta.json")):
        ma = json.loads(m.read_text())
        mb = json.loads((b / m.relative_to(a)).read_text())
        nll_a.append(ma["test_nll"]["d2"])
        nll_b.append(mb["test_nll"]["d2"])
        for part in ("traversability", "recall")[:2 if ma["recall"] else 1]:
            for x, y in zip(ma[part]["train_losses"], mb[part]["train_losses"], strict=True):
                worst_loss = max(worst_loss, abs(x - y))
    return {"bit_identical": identical and bool(files), "max_abs_weight_diff": worst_w,
            "max_abs_train_loss_diff": worst_loss,
            "test_nll_d2_mean": [statistics.mean(nll_a), statistics.mean(nll_b)],
            "test_nll_d2_max_abs_diff": max(abs(x - y) for x, y in zip(nll_a, nll_b,
                                                                       strict=True))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--revs", required=True, help="Comma list: commits or 'worktree'.")
    ap.add_argument("--variants", default="", help="bf16: the last revision under autocast.")
    ap.add_argument("--n", type=int, default=DEMO_D2_SAMPLES)
    ap.add_argument("--method", default="proposed")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--epochs-t", type=int, default=2)
    ap.add_argument("--epochs-r", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--work", type=Path, default=None, help="Keep the data here (reused).")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    revs = args.revs.split(",")
    runs = [(r, False) for r in revs] + [(revs[-1], True) for v in args.variants.split(",")
                                          if v == "bf16"]
    names = [f"{r}{'+bf16' if ac else ''}" for r, ac in runs]
    times: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    with tempfile.TemporaryDirectory() as tmp:
        root = args.work or Path(tmp)
        stage1 = prepare(root, args.n, args.method, args.seeds)
        srcs = {r: export(r, Path(tmp) / "src") for r in revs}
        for k in range(args.rounds):
            order = list(zip(names, runs, strict=True))
            if k % 2:
                order.reverse()
            for name, (rev, ac) in order:
                out = Path(tmp) / "out" / f"{name}-{k}"
                res = run_child(srcs[rev], stage1, out, args, ac)
                times[name].append(res)
                print(f"round {k} {name}: {res['wall_s']:.1f} s (T {res['t_fit_s']:.1f}, "
                      f"R {res['r_fit_s']:.1f}; CPU {res['t_fit_cpu_s']:.1f} + "
                      f"{res['r_fit_cpu_s']:.1f}), load {res['loadavg_before_after']}",
                      flush=True)
        base = Path(tmp) / "out" / f"{names[0]}-0"
        same = {n: compare(base, Path(tmp) / "out" / f"{n}-0") for n in names[1:]}
    b0 = statistics.median(r["t_fit_s"] + r["r_fit_s"] for r in times[names[0]])
    c0 = statistics.median(r["t_fit_cpu_s"] + r["r_fit_cpu_s"] for r in times[names[0]])
    cases = []
    for n in names:
        fit = [r["t_fit_s"] + r["r_fit_s"] for r in times[n]]
        cpu = [r["t_fit_cpu_s"] + r["r_fit_cpu_s"] for r in times[n]]
        cases.append({"rev": n, "stage_s": [round(r["wall_s"], 2) for r in times[n]],
                      "t_fit_s": [round(r["t_fit_s"], 2) for r in times[n]],
                      "r_fit_s": [round(r["r_fit_s"], 2) for r in times[n]],
                      "loadavg_before_after": [r["loadavg_before_after"] for r in times[n]],
                      "fit_cpu_s": [round(x, 2) for x in cpu],
                      "fit_speedup_vs_first_median": round(b0 / statistics.median(fit), 3),
                      "fit_cpu_speedup_vs_first_median": round(c0 / statistics.median(cpu), 3),
                      "against_first": same.get(n)})
    out = {"command": "python -m bench.bench_step " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()
        if k not in ("work", "out") and v not in (None, "")),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "cpus": os.cpu_count(), "threads": 1, "torch": torch.__version__, "machine_shared": True,
        "method": args.method, "stage": 2, "seeds": args.seeds, "samples_per_env": args.n,
        "epochs_t": args.epochs_t, "epochs_r": args.epochs_r, "cases": cases}
    print(json.dumps(out, indent=1), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
