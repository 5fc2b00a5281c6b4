"""What each recall rule keeps, from finished checkpoints
-> experiments/results/memfree_weights.json.

For every seed of a run's ``--method`` lineages (default proposed) and each finished stage i
(``--stages``), on every environment's *validation* split and on 4000 recalls of R^i (sampler
v, z ~ N(0, I)), under T^i: the fraction tau keeps (max over outputs of s2_ale + s2_epi < tau,
proposed's filter of the next stage), the fraction an epistemic-only cut keeps (s2_epi < tau),
and proposed-epi's weight w = 1 / (1 + (s2_epi / s2_ale) / epi_ratio) (mean, and the fraction
with w > 1/2); mean, min and max over seeds. No test split and no forgetting number is read:
this is the validation evidence for the choice of the variant's rule and knob (docs/train.md).

    .venv/bin/python -m experiments.memfree_weights \
        --run $TMPDIR/memfree/claim/claim-paper-benchmark-10s_memfree
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ctl_data.datasets import open_dataset
from ctl_data.train.checkpoints import load_stage
from ctl_data.train.data import load_training_split as load_split
from ctl_data.train.fit import sampler_for
from ctl_data.train.recall import RecallBatch, RecallStack, recall
from ctl_data.train.terms import below_tau, epistemic_weights

RESULTS = Path(__file__).resolve().parent / "results" / "memfree_weights.json"


def rules(rb: RecallBatch, tau: float, cfg: Any) -> dict[str, float]:
    epi = rb.moments.s2_epi.max(-1).values
    w = epistemic_weights(rb, cfg)
    return {"tau_keeps": float(below_tau(rb, cfg).float().mean()),
            "epi_only_keeps": float((epi < tau).float().mean()),
            "w_mean": float(w.mean()), "w_over_half": float((w > 0.5).float().mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--method", default="proposed")
    ap.add_argument("--stages", default="1,2")
    ap.add_argument("--recalls", type=int, default=4000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    t0, load0 = time.perf_counter(), os.getloadavg()
    cfg_run = json.loads((args.run / "config.json").read_text())
    data = cfg_run["data"]
    card = open_dataset(data)
    v_cols = cfg_run["train"]["v_columns"]
    vals = {e: load_split(data, e, "val", card, v_cols) for e in card.envs}
    per: dict[str, dict[str, list[dict[str, float]]]] = {}
    for stage in (int(s) for s in args.stages.split(",")):
        env = cfg_run["seq"][stage - 1]
        for seed in cfg_run["seeds"]:
            ck = load_stage(args.run / args.method / f"seed-{seed}" / f"stage-{stage}-{env}")
            cfg, ens = ck.config, ck.ensemble.eval()
            tau = cfg.method.tau
            out = per.setdefault(f"T^{stage}", {})
            with torch.no_grad():
                for e, split in vals.items():
                    x = ck.norm.x(split.x)
                    mu, s2 = ens(x)
                    out.setdefault(f"{e} val", []).append(rules(RecallBatch(x[None], mu, s2),
                                                                tau, cfg))
                if ck.recall is not None:
                    p = len(ck.columns["phi_columns"])
                    smp = sampler_for(cfg.recall, ck.meta["velocity_limits"], v_cols,
                                      torch.from_numpy(ck.norm.x_mean[p:]),
                                      torch.from_numpy(ck.norm.x_std[p:]))
                    rb = recall(RecallStack.from_models([ck.recall]).eval(), ens, smp,
                                args.recalls, None, [torch.Generator().manual_seed(seed)])
                    out.setdefault("recalls", []).append(rules(rb, tau, cfg))
    summary = {t: {where: {k: {"mean": float(np.mean([r[k] for r in rows])),
                               "min": float(np.min([r[k] for r in rows])),
                               "max": float(np.max([r[k] for r in rows]))}
                           for k in rows[0]} for where, rows in by.items()}
               for t, by in per.items()}
    result = {"command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
              "run": str(args.run), "method": args.method, "seeds": cfg_run["seeds"],
              "tau": cfg_run["train"]["method"]["tau"],
              "epi_ratio": cfg_run["train"]["method"].get("epi_ratio"),
              "wall_s": round(time.perf_counter() - t0, 1),
              "loadavg_start": [round(x, 2) for x in load0], "summary": summary}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=1) + "\n")
    for t, by in summary.items():
        for where, s in by.items():
            print(f"{t} {where}: " + ", ".join(f"{k} {v['mean']:.2f}" for k, v in s.items()))
    print(RESULTS)


if __name__ == "__main__":
    main()
