"""proposed-epi against proposed on the claim-check dataset
-> experiments/results/memfree_check.json.

Trains ``--method proposed,proposed-epi`` over d1..d5 with ``--seeds`` seeds vectorised, the
``benchmark`` budget and the paper's inputs [vx, wz] (or reads a finished run with ``--run``),
and writes the run's claim digest (``experiments/claim_check.py``'s ``digest``) plus the
variant's own comparison: forgetting on d1 after d5 per seed for both methods, the paired
per-seed difference proposed-epi - proposed (mean, std, 95% bootstrap interval, Wilcoxon p), the
relative change of the mean, the same for the mean forgetting over d1..d4 after d5 and for
adaptation (mean n_jj), and the share of T^{i-1}'s recall weight per stage (kept fraction).
Issue 12's bar: the relative change <= -20% and p < 0.05 over 10 seeds.

    .venv/bin/python -m experiments.memfree_check --data $TMPDIR/claim/dataset --seeds 10 \
        --workers 2
    # proposed's finished stages taken from another run of the same data, seeds and config
    # (the claim check's), so only the variant trains
    .venv/bin/python -m experiments.memfree_check --data $TMPDIR/claim/dataset --seeds 10 \
        --workers 1 --reference-run $TMPDIR/claim/claim-paper-benchmark-10s-paper
    # a finished run: recompute the comparison only
    .venv/bin/python -m experiments.memfree_check --run RUN_DIR
    # another variant against the per-seed reference numbers of an earlier result on the same
    # data: only the variant and the check methods train; every number the check methods and the
    # variant's first stage produce must equal the earlier result's, else nothing is compared
    .venv/bin/python -m experiments.memfree_check --data demo/datasets/demo \
        --variant proposed-seen --reference-results experiments/results/memfree_check.json \
        --check-methods wvn --tag=-seen
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from ctl_data.train import stats
from ctl_data.train.config import build_train_config
from ctl_data.train.continual import RunRequest, parse_seq, run_continual
from ctl_data.train.data import env_fingerprint
from ctl_data.train.metrics import fm_mean_last
from experiments.claim_check import INPUTS, digest
from experiments.paths import shown

RESULTS = Path(__file__).resolve().parent / "results" / "memfree_check.json"
#: (the variant trains first: with one worker it trains while the reference lineages, the same
#: config and code, may be copied in from another run; a stage found finished is kept, as
#: ``--resume`` does, so proposed then trains only what is missing)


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
            reference: str = "proposed",
            reference_per_seed: dict[str, dict[str, float | None]] | None = None
            ) -> dict[str, Any]:
    """The variant against the reference, seed by seed (variant - reference: negative = the
    variant forgets less / adapts better); the reference's per-seed numbers from the run's
    metrics, or ``reference_per_seed`` (an earlier result's, see :func:`verify_reference`)."""
    a = _per_seed(metrics, variant)
    b = reference_per_seed if reference_per_seed is not None else _per_seed(metrics, reference)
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


def _same(a: Any, b: Any, where: str, rel: float = 1e-12) -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b))
                for d in (_same(a.get(k), b.get(k), f"{where}.{k}", rel))]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True))
                for d in _same(x, y, f"{where}[{i}]", rel)]
    if isinstance(a, float) and isinstance(b, float):
        return [] if abs(a - b) <= rel * max(abs(a), abs(b), 1.0) else [f"{where}: {a} vs {b}"]
    return [] if a == b else [f"{where}: {a!r} vs {b!r}"]


def verify_reference(metrics: dict[str, Any], ref: dict[str, Any], variant: str,
                     reference: str, check: list[str]) -> list[str]:
    """Differences between this run and the earlier result ``ref`` (a memfree_check json) where
    they must agree if the data, seeds, config and code are the same: every digested number of
    the ``check`` methods, and the variant's first stage against the reference method's (both
    train T^1 alike). Empty = the earlier per-seed reference numbers are this run's."""
    mine, theirs = digest(metrics), ref["digest"]
    problems = []
    for m in check:
        for key in ("table_ii", "table_iii", "fm_d1_after_last", "fm_mean_after_last",
                    "first_stage"):
            if m not in theirs[key]:
                problems.append(f"{key}.{m}: not in the reference result")
                continue
            problems += _same(mine[key][m], theirs[key][m], f"{key}.{m}")
    problems += _same(mine["table_ii"][variant][0], theirs["table_ii"][reference][0],
                      f"table_ii.{variant}[0] vs {reference}[0]")
    problems += _same(mine["first_stage"][variant], theirs["first_stage"][reference],
                      f"first_stage.{variant} vs {reference}")
    return problems


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", type=Path, help="The claim-check dataset (d1..d5).")
    src.add_argument("--run", type=Path, help="A finished run with both methods.")
    ap.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "memfree" / "claim")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--seq", default="d1..d5")
    ap.add_argument("--budget", default="benchmark")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    help="train.key=value override (repeatable).")
    ap.add_argument("--reference-run", type=Path, default=None,
                    help="Another run of the same data, seeds and config whose finished "
                    "proposed stages are copied in first (proposed then trains only the rest).")
    ap.add_argument("--variant", default="proposed-epi", help="The memory-free variant.")
    ap.add_argument("--reference-results", type=Path, default=None,
                    help="An earlier memfree_check json of the same data, seeds and config: its "
                    "per-seed proposed numbers are the reference (proposed is not trained), "
                    "once --check-methods reproduce its numbers exactly.")
    ap.add_argument("--check-methods", default="wvn",
                    help="With --reference-results: methods retrained to prove the data and "
                    "code are the earlier run's (comma list).")
    ap.add_argument("--tag", default="", help="Suffix of the results file.")
    args = ap.parse_args()
    variant = args.variant
    ref = None if args.reference_results is None else \
        json.loads(args.reference_results.read_text())
    check = [c for c in args.check_methods.split(",") if c] if ref is not None else []
    methods = [variant, *check] if ref is not None else [variant, "proposed"]
    result: dict[str, Any] = {"command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
                              "variant_method": variant}
    if args.run is None:
        cfg = build_train_config(args.budget, [*args.overrides, "train.v_columns="
                                               + json.dumps(INPUTS["paper"])])
        run_id = f"claim-paper-{args.budget}-{args.seeds}s_memfree{args.tag}"
        if args.reference_run is not None:
            plan = {"data": str(args.data.resolve()), "seq": parse_seq(args.seq),
                    "seeds": list(range(args.seeds)), "train": cfg.to_dict()}
            copied = copy_reference(args.reference_run, args.out / run_id, plan)
            result["reference_run"] = shown(args.reference_run)
            result["reference_stages_copied"] = len(copied)
        load0, t0, cpu0 = os.getloadavg(), time.perf_counter(), os.times()
        run_dir = run_continual(RunRequest(args.data, parse_seq(args.seq), methods,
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
    result.update({"run_dir": shown(run_dir), "data": shown(cfg_run["data"]),
                   "seeds": cfg_run["seeds"],
                   "budget": cfg_run["train"]["budget"],
                   "v_columns": cfg_run["train"]["v_columns"],
                   "epi_ratio": cfg_run["train"]["method"]["epi_ratio"],
                   "tau": cfg_run["train"]["method"]["tau"],
                   "data_fingerprints": {e: env_fingerprint(cfg_run["data"], e)
                                         for e in metrics["envs"]}})
    per_seed = None
    if ref is not None:
        problems = verify_reference(metrics, ref, variant, "proposed", check)
        result.update({"reference_results": shown(args.reference_results),
                       "reference_command": ref.get("command"), "check_methods": check,
                       "reference_reproduced": not problems})
        if problems:
            raise SystemExit(f"{args.reference_results}: this run does not reproduce it "
                             f"({len(problems)} numbers differ, first: {problems[0]}); "
                             "train proposed beside the variant instead (no --reference-results)")
        per_seed = {key: ref["variant"][key]["proposed"] for key in ref["variant"]}
    result.update({"variant": compare(metrics, variant, reference_per_seed=per_seed),
                   "digest": digest(metrics)})
    dest = RESULTS.with_name(f"memfree_check{args.tag}.json")
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(result, indent=1) + "\n")
    fm = result["variant"]["fm_d1_after_last"]
    d = fm[f"{variant} - proposed"]
    rel = fm["relative_change_of_mean"]
    print(f"FM d1 after last: {variant} - proposed {d['mean']:+.3f} (95% {d['ci95']}, "
          f"Wilcoxon p {d['wilcoxon_p']}), relative change of the mean "
          f"{'n/a' if rel is None else f'{100 * rel:+.1f}%'}")
    print(dest)


if __name__ == "__main__":
    main()
