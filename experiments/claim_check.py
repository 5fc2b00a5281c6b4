"""The paper's claim on the simulated d1..d5 of ``make demo``
-> experiments/results/claim_check.json.

For each input set (the paper's [vx, wz] and the released code's [vx, wz, v_cmd, w_cmd]) it runs
``ctl-train continual --seq d1..d5`` with every method (or ``--methods``), ``--seeds`` seeds and
the ``benchmark`` budget, and writes, per input set: Table II (n_jj) and Table III (f_kj) as
mean, std and 95% bootstrap interval over seeds, forgetting on d1 after d5 per method, the paired
per-seed differences proposed - other (bootstrap interval, Wilcoxon p), the first stage's
train/val/test NLL and 95% coverage on d1, the kept fraction and R's held-out quality per stage,
and the wall time with the load average. The runs' own report.md have the full tables.

The dataset: ``--data DIR`` (built once, reused), else it is built from ``--bags`` (a folder of
drives ``<env>-r<k>.mcap``, e.g. ``demo/bags``, or one ``<env>.mcap`` each; ``--encoder`` the
demo's encoder) into ``--out``/dataset with whole drives held out (``--split``, default bag). The
recipe with 6 minutes of driving per environment from 6 drives of one world is
``python -m experiments.claim_data --out claim/world-S --world-seed S`` (then ``--data
claim/world-S/dataset``). Results of the paper's random split (``--split random``, and those of
before 2026-12-24) are in-sample: docs/datasets.md.

    # the full claim check (10 seeds, every method, both input sets)
    .venv/bin/python -m experiments.claim_check --bags demo/bags --encoder demo/encoders/mixed \\
        --out $TMPDIR/claim --seeds 10 --workers 2
    # smaller: fewer seeds / methods / one input set
    .venv/bin/python -m experiments.claim_check --data $TMPDIR/claim/dataset --seeds 3 \\
        --methods proposed,ngr,wvn --inputs paper
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from ctl_data.datasets import open_dataset
from ctl_data.executor import ExecutorSpec
from ctl_data.train.config import build_train_config
from ctl_data.train.continual import RunRequest, parse_seq, run_continual
from ctl_data.train.data import env_fingerprint
from ctl_data.train.registry import parse_methods
from experiments import claim_pooled
from experiments.paths import shown

RESULTS = Path(__file__).resolve().parent / "results" / "claim_check.json"
ENVS = ["park", "gravel", "sand", "bikepath", "forest"]
INPUTS = {"paper": ["vx", "wz"], "code": ["vx", "wz", "v_cmd", "w_cmd"]}


def env_bags(bags: Path, env: str) -> str:
    """The drives of ``env`` in ``bags``: ``<env>-r<k>.mcap`` (``simulate --all --routes``,
    ``experiments.claim_data``) where there are some, else the one ``<env>.mcap``."""
    drives = sorted(bags.glob(f"{env}-r*.mcap"), key=lambda p: int(p.stem.rsplit("-r", 1)[1]))
    return ",".join(map(str, drives)) if drives else str(bags / f"{env}.mcap")


def build(bags: Path, encoder: Path, out: Path, split: str, pipeline: str, work: Path) -> Path:
    """ctl-data build-dataset d1..d5 from a bags folder (extraction cached in ``work``)."""
    data = out / "dataset"
    if (data / "_card.json").exists():
        return data
    argv = [sys.executable, "-m", "ctl_data.cli", "build-dataset",
            *(f"d{i + 1}={env_bags(bags, e)}" for i, e in enumerate(ENVS)), "--out", str(data),
            "--work", str(work), "--workers", "2", "--pipeline", pipeline,
            "--set", f"visual.encoder={encoder}", "--set", f"dataset.split={split}"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    subprocess.run(argv, check=True, env=env)
    return data


def _mean(stat: dict[str, Any] | None) -> float | None:
    return None if not stat else stat.get("mean")


def digest(metrics: dict[str, Any]) -> dict[str, Any]:
    """The claim's numbers from a run's metrics.json (format 2.0)."""
    envs = metrics["envs"]
    last = len(envs) - 1
    out: dict[str, Any] = {"envs": envs, "table_ii": {}, "table_iii": {}, "fm_d1_after_last": {},
                           "fm_mean_after_last": {}, "first_stage": {}, "recall": {}}
    for m, entry in metrics["methods"].items():
        s = entry["summary"]
        out["table_ii"][m] = [s["nll"][j][j] for j in range(len(envs))]
        out["table_iii"][m] = {envs[k]: s["fm"][k][k + 1:] for k in range(last)}
        out["fm_d1_after_last"][m] = s["fm"][0][last]
        out["fm_mean_after_last"][m] = s["fm_mean_last"]
        out["first_stage"][m] = s["first_stage"]
        if any(v is not None for v in s["kept_fraction"] + s["recall_reconstruction"]):
            out["recall"][m] = {k: s[k] for k in ("kept_fraction", "recall_reconstruction",
                                                  "recall_mean_reference", "recall_spread",
                                                  "recall_mmd2", "recall_mmd2_threshold",
                                                  "recall_mmd_p", "recall_seen_spread",
                                                  "recall_seen_mmd2",
                                                  "recall_seen_mmd2_threshold",
                                                  "recall_seen_mmd_p") if k in s}
    out["paired"] = {name: {"fm_d1_after_last": p["fm"][0][last] if p["fm"] else None,
                            "fm_mean_after_last": p["fm_mean_last"]}
                     for name, p in metrics["paired"].items()}
    means = {m: _mean(v) for m, v in out["fm_d1_after_last"].items()}
    known = {m: v for m, v in means.items() if v is not None}
    out["order_fm_d1"] = sorted(known, key=lambda m: known[m])
    return out


def _run_input(data: Path, world: str, name: str, args: argparse.Namespace,
               methods: list[str]) -> tuple[dict[str, Any], claim_pooled.PerSeed]:
    """One world's run of one input set: its digest, 2 x 2, memory and per-seed values."""
    cols = INPUTS[name]
    cfg = build_train_config(args.budget, [*args.overrides,
                                           f"train.v_columns={json.dumps(cols)}"])
    run_id = f"claim-{world}-{name}-{args.budget}-{args.seeds}s{args.tag}"
    load0, t0 = os.getloadavg(), time.perf_counter()
    cpu0 = os.times()
    run_dir = run_continual(RunRequest(Path(data), parse_seq(args.seq), methods,
                                       list(range(args.seeds)), cfg, out=args.out,
                                       run_id=run_id, workers=args.workers,
                                       resume=(args.out / run_id / "config.json").exists(),
                                       seed_block=args.seed_block,
                                       executor=ExecutorSpec(args.executor, args.workers,
                                                             args.ray_address)))
    cpu1 = os.times()
    metrics = json.loads((run_dir / "metrics.json").read_text())
    run_cfg = json.loads((run_dir / "config.json").read_text())
    values = claim_pooled.per_seed(metrics, prefix=f"{world}/")
    return {"v_columns": cols, "run_dir": shown(run_dir),
            "wall_s": round(time.perf_counter() - t0, 1),
            "cpu_s_children": round((cpu1.children_user + cpu1.children_system)
                                    - (cpu0.children_user + cpu0.children_system), 1),
            "cpu_s_self": round((cpu1.user + cpu1.system) - (cpu0.user + cpu0.system), 1),
            "loadavg_start": [round(x, 2) for x in load0],
            "loadavg_end": [round(x, 2) for x in os.getloadavg()],
            **digest(metrics),
            "sampler_filter": claim_pooled.sampler_filter(values),
            "memory_bytes_last_stage": claim_pooled.memory(run_dir, run_cfg)}, values


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", type=Path, help="A built d1..d5 dataset (one world).")
    src.add_argument("--world", action="append", metavar="NAME=DIR",
                     help="A world's built d1..d5 dataset (repeatable: the paired statistics "
                     "are also pooled over world x seed pairs).")
    src.add_argument("--bags", type=Path, help="The demo's bags folder (park.mcap, ...).")
    ap.add_argument("--encoder", type=Path, default=Path("demo/encoders/mixed"))
    ap.add_argument("--pipeline", default="sim", help="Pipeline YAML or a shipped name.")
    ap.add_argument("--work", type=Path, default=Path("demo/extracted"),
                    help="Extraction cache (the demo's: reused where up to date).")
    ap.add_argument("--split", default="bag", help="dataset.split of a dataset built here "
                    "(bag: whole drives held out, needs 3+ drives per environment; random: the "
                    "paper's, in-sample).")
    ap.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "claim")
    ap.add_argument("--seq", default="d1..d5")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--methods", default="all,proposed-seen,ngr-seen",
                    help="Comma list; 'all' = the paper's six (default: also the 2 x 2's "
                    "proposed-seen and ngr-seen).")
    ap.add_argument("--inputs", default="paper,code", help="paper, code or both (comma list).")
    ap.add_argument("--budget", default="benchmark")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--executor", default="local", choices=["local", "ray"],
                    help="Where the jobs run (ray: one task per job, as ctl-train continual).")
    ap.add_argument("--ray-address", default=None, help="Ray cluster to join, HOST:PORT.")
    ap.add_argument("--seed-block", type=int, default=None,
                    help="At most this many seeds per job (default: all of a method's).")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    help="train.key=value override (repeatable).")
    ap.add_argument("--tag", default="", help="Suffix of the results file.")
    args = ap.parse_args()
    if args.world:
        worlds = {w.split("=", 1)[0]: Path(w.split("=", 1)[1]) for w in args.world}
    else:
        worlds = {"w0": args.data or build(args.bags, args.encoder, args.out, args.split,
                                           args.pipeline, args.work)}
    methods = [m for part in args.methods.split(",") for m in parse_methods(part)]
    methods = list(dict.fromkeys(methods))
    command = " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])
    for data in worlds.values():
        command = command.replace(str(data), shown(data))
    result: dict[str, Any] = {
        "command": command.replace(str(args.out), shown(args.out)),
        "budget": args.budget, "seeds": args.seeds, "methods": methods,
        "overrides": args.overrides, "worlds": {}, "pooled": {}}
    pooled: dict[str, list[claim_pooled.PerSeed]] = {}
    for world, data in worlds.items():
        card = open_dataset(data)
        entry: dict[str, Any] = {
            "data": shown(data), "split": card.card.get("split"),
            # sha256 (16 hex) of each environment's Parquet files: which data the numbers are of
            "data_fingerprints": {e: env_fingerprint(data, e) for e in card.envs}, "inputs": {}}
        for name in args.inputs.split(","):
            entry["inputs"][name], values = _run_input(data, world, name, args, methods)
            pooled.setdefault(name, []).append(values)
        result["worlds"][world] = entry
    for name, parts in pooled.items():
        values = claim_pooled.merge(parts)
        result["pooled"][name] = {"pairs": "world/seed", "worlds": list(worlds),
                                  "paired": claim_pooled.paired_to_reference(values),
                                  "sampler_filter": claim_pooled.sampler_filter(values),
                                  "per_seed": values}
    dest = RESULTS.with_name(f"claim_check{args.tag}.json")
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(result, indent=1) + "\n")
    for world, entry in result["worlds"].items():
        for name, r in entry["inputs"].items():
            fm = ", ".join(f"{m} {_mean(r['fm_d1_after_last'][m]) or 0:.2f}"
                           for m in r["order_fm_d1"])
            print(f"{world} {name} inputs: FM {r['envs'][0]} after {r['envs'][-1]} (lowest "
                  f"first): {fm}; {r['wall_s']} s")
    print(dest)


if __name__ == "__main__":
    main()
