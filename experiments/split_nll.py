"""Which split holds out: stage-1 train / val / test NLL and 95 % coverage on one environment of
several drives, per ``dataset.split`` -> experiments/results/split_nll.json.

    .venv/bin/python -m bench.bench_dedupe          # simulates the bags (3 park drives x 30 s)
    .venv/bin/python -m experiments.split_nll [--splits bag,block,state,random --seeds 3]

Builds d1 from the drives ``<env>-r<k>.mcap`` of ``--bags`` (default bench_dedupe's, geometry
only) once per split (de-duplicated), trains ``ctl-train continual --seq d1 --method wvn`` (a
plain ensemble at stage 1) with ``--seeds`` seeds and the quick budget, and records the first
stage's NLL and coverage per split (mean over seeds) with the rows and what val/test share with
train (the card's ``held_out``). A split whose val/test NLL sits at train's is not holding out.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from experiments.paths import REPO, shown

RESULTS = Path(__file__).resolve().parent / "results" / "split_nll.json"
BAGS = REPO / "bench" / "_data" / "dedupe" / "bags" / "30s"


def _run(argv: list[str]) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    subprocess.run([sys.executable, *argv], check=True, env=env, cwd=REPO,
                   stdout=subprocess.DEVNULL)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bags", type=Path, default=BAGS)
    ap.add_argument("--env", default="park")
    ap.add_argument("--splits", default="bag,block,state,random")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "split_nll")
    args = ap.parse_args()
    drives = sorted(args.bags.glob(f"{args.env}-r*.mcap"))
    geo = ["--set", "topics.image=null", "--set", "contacts.layers=[geo_trav]"]
    argv = [shown(a) if Path(a).is_absolute() else a for a in sys.argv[1:]]
    result: dict[str, object] = {"command": " ".join(["split_nll.py", *argv]),
                                 "drives": [shown(d) for d in drives], "method": "wvn",
                                 "budget": "quick", "seeds": args.seeds, "splits": {}}
    for split in args.splits.split(","):
        ds = args.out / f"ds-{split}"
        _run(["-m", "ctl_data.cli", "build-dataset", "--pipeline", "sim", *geo,
              "--set", f"dataset.split={split}", "--out", str(ds), "--work",
              str(args.out / "work"), "--workers", "2", "--overwrite", "-q",
              "d1=" + ",".join(map(str, drives))])
        _run(["-c", "from ctl_data.cli import train_app; train_app()", "continual", "--data",
              str(ds), "--seq", "d1", "--method", "wvn", "--seeds", str(args.seeds),
              "--budget", "quick", "--out", str(args.out / "runs"), "--run-id", split,
              "--workers", "2", "-q"])
        m = json.loads((args.out / "runs" / split / "metrics.json").read_text())
        first = m["methods"]["wvn"]["summary"]["first_stage"]
        card = json.loads((ds / "_card.json").read_text())["envs"]["d1"]
        result["splits"][split] = {  # type: ignore[index]
            "rows": card["samples"], "held_out": card["held_out"],
            **{s: {k: first[s][k]["mean"] for k in ("nll", "coverage95")}
               for s in ("train", "val", "test")}}
        print(split, json.dumps(result["splits"][split]), flush=True)  # type: ignore[index]
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
