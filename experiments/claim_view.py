"""The claim check's numbers from the stages that finished: metrics over the first K stages of one
or more runs of the same config -> VIEW/metrics.json, VIEW/digest.json and, with ``--result``, a
results file.

A full claim check (``experiments/claim_check.py``) writes its digest only when every method has
finished d1..d5. When a run is stopped earlier, or its methods were split over several runs
(same data, budget, seeds and overrides; only ``methods`` and ``run_id`` may differ), this
builds a view folder whose lineages are links to the finished ``stage-1..K`` folders of every
method that has stage K for every seed, writes its ``config.json`` with the sequence cut at K,
and runs the trainer's own ``write_metrics`` on it (every checkpoint evaluated again on the test
splits) and ``claim_check.digest``.

    .venv/bin/python -m experiments.claim_view $TMPDIR/claimview/k3 3 RUN_A RUN_B \\
        --result experiments/results/claim_check_paper_k3.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from ctl_data.train.metrics import write_metrics
from experiments.claim_check import digest

IGNORED = {"run_id", "methods"}


def build_view(view: Path, k: int, runs: list[Path]) -> list[str]:
    """Link the finished stages 1..k of every complete method of ``runs`` into ``view``."""
    cfgs = [json.loads((r / "config.json").read_text()) for r in runs]
    base = {key: v for key, v in cfgs[0].items() if key not in IGNORED}
    for r, c in zip(runs[1:], cfgs[1:], strict=True):
        if {key: v for key, v in c.items() if key not in IGNORED} != base:
            raise SystemExit(f"error: {r}/config.json differs from {runs[0]}/config.json "
                             "beyond methods and run_id")
    if not 1 <= k <= len(base["seq"]):
        raise SystemExit(f"error: K={k} outside 1..{len(base['seq'])}")
    seq, seeds = base["seq"][:k], base["seeds"]
    methods: list[str] = []
    for r, c in zip(runs, cfgs, strict=True):
        for m in c["methods"]:
            last = [r / m / f"seed-{s}" / f"stage-{k}-{seq[-1]}" / "meta.json" for s in seeds]
            if m in methods or not all(p.exists() for p in last):
                continue
            methods.append(m)
            for s in seeds:
                dst = view / m / f"seed-{s}"
                dst.mkdir(parents=True, exist_ok=True)
                for i, env in enumerate(seq, start=1):
                    link = dst / f"stage-{i}-{env}"
                    if not link.exists():
                        link.symlink_to((r / m / f"seed-{s}" / f"stage-{i}-{env}").resolve())
    if not methods:
        raise SystemExit(f"error: no method has stage {k} ({seq[-1]}) for every seed")
    cfg = {**cfgs[0], "seq": seq, "methods": methods, "run_id": view.name}
    (view / "config.json").write_text(json.dumps(cfg, indent=1) + "\n")
    return methods


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("view", type=Path, help="Folder to create (must not exist).")
    ap.add_argument("k", type=int, help="Number of stages (environments) to include.")
    ap.add_argument("runs", type=Path, nargs="+", help="Run folders (same config).")
    ap.add_argument("--result", type=Path, help="Also write the digest here (with the command).")
    args = ap.parse_args()
    if args.view.exists():
        raise SystemExit(f"error: {args.view} exists: give a new folder")
    args.view.mkdir(parents=True)
    load0, t0 = os.getloadavg(), time.perf_counter()
    methods = build_view(args.view, args.k, [r.resolve() for r in args.runs])
    d = digest(write_metrics(args.view))
    (args.view / "digest.json").write_text(json.dumps(d, indent=1) + "\n")
    for m in d["order_fm_d1"]:
        fm = d["fm_d1_after_last"][m]
        print(f"{m:10s} FM {d['envs'][0]} after {d['envs'][-1]}: {fm['mean']:.3f} "
              f"± {fm['std']:.3f} [{fm['ci95'][0]:.3f}, {fm['ci95'][1]:.3f}]")
    for name, p in d["paired"].items():
        q = p["fm_d1_after_last"]
        if q:
            print(f"{name}: {q['mean']:+.3f} [{q['ci95'][0]:+.3f}, {q['ci95'][1]:+.3f}] "
                  f"Wilcoxon p {q['wilcoxon_p']:.3g}")
    if args.result:
        out = {"command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
               "runs": [str(r) for r in args.runs], "k": args.k, "methods": methods,
               "eval_wall_s": round(time.perf_counter() - t0, 1),
               "loadavg_start": [round(x, 2) for x in load0], **d}
        args.result.parent.mkdir(parents=True, exist_ok=True)
        args.result.write_text(json.dumps(out, indent=1) + "\n")
        print(args.result)


if __name__ == "__main__":
    main()
