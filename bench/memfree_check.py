"""proposed-epi against proposed on the claim-check dataset -> bench/results/memfree_check.json.

Trains ``--method proposed,proposed-epi`` over d1..d5 with ``--seeds`` seeds vectorised, the
``benchmark`` budget and the paper's inputs [vx, wz] (or reads a finished run with ``--run``),
and writes the run's claim digest (``bench/claim_check.py``'s ``digest``) plus the variant's own
comparison: forgetting on d1 after d5 per seed for both methods, the paired per-seed difference
proposed-epi - proposed (mean, std, 95% bootstrap interval, Wilcoxon p), the relative change of
the mean, the same for the mean forgetting over d1..d4 after d5 and for adaptation (mean n_jj),
and the share of T^{i-1}'s recall weight per stage (kept fraction). Issue 12's bar: the relative
change <= -20% and p < 0.05 over 10 seeds.

    .venv/bin/python bench/memfree_check.py --data /work/claim/dataset --seeds 10 --workers 2
    # proposed's finished stages taken from another run of the same data, seeds and config
    # (the claim check's), so only the variant trains
    .venv/bin/python bench/memfree_check.py --data /tmp/stats/ds_random --seeds 10 --workers 1 \
        --reference-run /work/claim/runs/claim-paper-benchmark-10s-paper
    # a finished run: recompute the comparison only
    .venv/bin/python bench/memfree_check.py --run RUN_DIR
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.claim_check import INPUTS, digest
from ctl_data.train import stats
from ctl_data.train.config import build_train_config
from ctl_data.train.continual import RunRequest, parse_seq, run_continual
from ctl_data.train.metrics import fm_mean_last

RESULTS = Path(__file__).resolve().parent / "results" / "memfree_check.json"
#: the variant first: with one worker it trains while the reference lineages (proposed, the
#: same config and code) may be copied in from another run of the same config; a stage found
#: finished is kept (``--resume`` semantics), so proposed then trains only what is missing
METHODS = ["proposed-epi", "proposed"]


def _per_seed(metrics: dict[str, Any], method: str) -> dict[str, dict[str, float | None]]:
    seeds = metrics["methods"][method]["seeds"]
    last = len(metrics["envs"]) - 1
    return {
        "fm_d1_after_last": {s: e["fm"][0][last] for s, e in seeds.items()},
        "fm_mean_after_last": {s: fm_mean_last(e["fm"]) for s, e in seeds.items()},
        "adaptation_mean": {s: sum(e["nll"][j][j] for j in range(last + 1)) / (last + 1)
                            for s, e in seeds.items()},
    }


def compare(metrics: dict[str, Any], variant: str = "proposed-epi",
            reference: str = "proposed") -> dict[str, Any]:
    """The variant against the reference, seed by seed (variant - reference: negative = the
    variant forgets less / adapts better)."""
    a, b = _per_seed(metrics, variant), _per_seed(metrics, reference)
    out: dict[str, Any] = {}
    for key in a:
        diff = stats.paired(a[key], b[key])
        ref_mean = stats.describe(list(b[key].values()))["mean"]
        var_mean = stats.describe(list(a[key].values()))["mean"]
        out[key] = {
            variant: a[key], reference: b[key],
            f"{variant} - {reference}": diff,
            "relative_change_of_mean": None if not ref_mean or var_mean is None
            else var_mean / ref_mean - 1.0}
    return out


def _differences(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Keys whose values differ; a key one side lacks (a field newer than the other run's
    software, e.g. ``method.epi_ratio``, which proposed does not read) is not a difference."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) & set(b)) for d in _differences(a[k], b[k],
                                                                         f"{prefix}{k}.")]
    return [] if a == b else [f"{prefix.rstrip('.')}: {a!r} vs {b!r}"]


def copy_reference(src_run: Path, run_dir: Path, plan: dict[str, Any],
                   method: str = "proposed") -> list[str]:
    """Copy ``method``'s finished stage folders (``meta.json`` present) of another run into
    ``run_dir``, each atomically (copied under a temporary name, then renamed), a stage only
    where the seed's previous stage is there; the runs must have the same data, sequence and
    train config, and ``src_run`` every seed of ``plan``. Returns the folders copied."""
    src_cfg = json.loads((src_run / "config.json").read_text())
    problems = _differences({k: src_cfg[k] for k in ("data", "seq", "train")},
                            {k: plan[k] for k in ("data", "seq", "train")})
    missing = sorted(set(plan["seeds"]) - set(src_cfg["seeds"]))
    if problems or missing or method not in src_cfg["methods"]:
        raise SystemExit(f"--reference-run {src_run}: not the same run config: "
                         + "; ".join(problems + [f"seeds lacking {missing}"] * bool(missing)
                                     + [f"no {method}"] * (method not in src_cfg["methods"])))
    copied = []
    for seed in plan["seeds"]:
        for i, env in enumerate(plan["seq"], 1):
            src = src_run / method / f"seed-{seed}" / f"stage-{i}-{env}"
            dst = run_dir / method / f"seed-{seed}" / src.name
            prev = dst.with_name(f"stage-{i - 1}-{plan['seq'][i - 2]}") if i > 1 else None
            if dst.exists() or not (src / "meta.json").exists() or \
                    (prev is not None and not (prev / "meta.json").exists()):
                continue
            tmp = dst.with_name(dst.name + ".copying")
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(src, tmp)
            tmp.rename(dst)
            copied.append(str(dst))
    return copied


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", type=Path, help="The claim-check dataset (d1..d5).")
    src.add_argument("--run", type=Path, help="A finished run with both methods.")
    ap.add_argument("--out", type=Path, default=Path("/tmp/memfree/claim"))
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--seq", default="d1..d5")
    ap.add_argument("--budget", default="benchmark")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    help="train.key=value override (repeatable).")
    ap.add_argument("--reference-run", type=Path, default=None,
                    help="Another run of the same data, seeds and config whose finished "
                    "proposed stages are copied in first (proposed then trains only the rest).")
    args = ap.parse_args()
    result: dict[str, Any] = {"command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])}
    if args.run is None:
        cfg = build_train_config(args.budget, [*args.overrides, "train.v_columns="
                                               + json.dumps(INPUTS["paper"])])
        run_id = f"claim-paper-{args.budget}-{args.seeds}s_memfree"
        if args.reference_run is not None:
            plan = {"data": str(args.data.resolve()), "seq": parse_seq(args.seq),
                    "seeds": list(range(args.seeds)), "train": cfg.to_dict()}
            copied = copy_reference(args.reference_run, args.out / run_id, plan)
            result["reference_run"] = str(args.reference_run)
            result["reference_stages_copied"] = len(copied)
        load0, t0, cpu0 = os.getloadavg(), time.perf_counter(), os.times()
        run_dir = run_continual(RunRequest(args.data, parse_seq(args.seq), METHODS,
                                           list(range(args.seeds)), cfg, out=args.out,
                                           run_id=run_id, workers=args.workers,
                                           resume=(args.out / run_id / "config.json").exists()))
        cpu1 = os.times()
        result.update({
            "wall_s": round(time.perf_counter() - t0, 1),
            "cpu_s_children": round((cpu1.children_user + cpu1.children_system)
                                    - (cpu0.children_user + cpu0.children_system), 1),
            "loadavg_start": [round(x, 2) for x in load0],
            "loadavg_end": [round(x, 2) for x in os.getloadavg()]})
    else:
        run_dir = args.run
    metrics = json.loads((run_dir / "metrics.json").read_text())
    cfg_run = json.loads((run_dir / "config.json").read_text())
    result.update({"run_dir": str(run_dir), "data": cfg_run["data"], "seeds": cfg_run["seeds"],
                   "budget": cfg_run["train"]["budget"],
                   "v_columns": cfg_run["train"]["v_columns"],
                   "epi_ratio": cfg_run["train"]["method"]["epi_ratio"],
                   "tau": cfg_run["train"]["method"]["tau"],
                   "variant": compare(metrics), "digest": digest(metrics)})
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=1) + "\n")
    fm = result["variant"]["fm_d1_after_last"]
    d = fm["proposed-epi - proposed"]
    rel = fm["relative_change_of_mean"]
    print(f"FM d1 after last: proposed-epi - proposed {d['mean']:+.3f} (95% {d['ci95']}, "
          f"Wilcoxon p {d['wilcoxon_p']}), relative change of the mean "
          f"{'n/a' if rel is None else f'{100 * rel:+.1f}%'}")
    print(RESULTS)


if __name__ == "__main__":
    main()
