"""The claim checks' data: d1..d5, each several drives of one simulated world, whole drives held
out (``dataset.split=bag``).

    # 6 drives x 60 s = 6 minutes of driving per environment (train 4 / val 1 / test 1 drives)
    .venv/bin/python -m experiments.claim_data --out claim/world-7 --world-seed 7
    .venv/bin/python -m experiments.claim_check --data claim/world-7/dataset --seeds 10

For a world seed it simulates ``--routes`` drives of each of the five environments and of the
mixed one (``ctl-data simulate --all --routes N --seed S``: one world per environment, each drive
from another start pose with its own driver and noise; cached: a drive already there is kept),
trains the feature encoder on the mixed drives unless ``--encoder`` is given, and builds the
dataset with ``dataset.split=bag`` (de-duplicated, the default): every val and test number is
then on drives no model trained on. Writes ``OUT/bags``, ``OUT/encoder``, ``OUT/extracted`` and
``OUT/dataset``, and prints the dataset's rows per environment and split.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from ctl_data.datasets import open_dataset
from ctl_data.sim.environments import ENVIRONMENTS
from ctl_data.sim.recording import route_name

ROOT = Path(__file__).resolve().parent.parent
ENVS = ["park", "gravel", "sand", "bikepath", "forest"]  # d1..d5, the paper's order


def _run(argv: list[str]) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    subprocess.run([sys.executable, "-c", *argv], check=True, env=env)


def drives(bags: Path, env: str, routes: int) -> list[Path]:
    """The drives of ``env`` in ``bags`` as ``simulate --all --routes`` names them."""
    return [bags / f"{route_name(env, k, routes)}.mcap" for k in range(routes)]


def simulate_drives(bags: Path, world_seed: int, envs: Sequence[str], routes: int = 6,
                    duration: float = 60.0, pipeline: str = "sim", workers: int = 2) -> None:
    """The drives of ``envs`` not in ``bags`` yet (all six at once where none is there)."""
    missing = [(e, k) for e in envs for k, b in enumerate(drives(bags, e, routes))
               if not b.exists()]
    if len(missing) == len(ENVIRONMENTS) * routes:
        _run(["from ctl_data.cli import data_app; data_app()", "simulate", "--all", str(bags),
              "--routes", str(routes), "--duration", f"{duration:g}", "--seed",
              str(world_seed), "--workers", str(workers), "--pipeline", pipeline,
              "--overwrite"])
        return
    for env, k in missing:  # one at a time: the same bytes as --all writes
        _run(["from ctl_data.cli import data_app; data_app()", "simulate", "--env", env,
              "--route", str(k), "--out", str(drives(bags, env, routes)[k]),
              "--duration", f"{duration:g}", "--seed", str(world_seed), "--workers",
              str(workers), "--pipeline", pipeline, "--overwrite", "-q"])


def claim_dataset(out: Path, world_seed: int, routes: int = 6, duration: float = 60.0,
                  encoder: Path | None = None, pipeline: str = "sim", split: str = "bag",
                  workers: int = 2) -> Path:
    """Simulate (cached; with ``encoder`` given, only the five environments: the mixed
    drives only train the encoder), train the encoder (unless given) and build
    ``out/dataset``."""
    bags = out / "bags"
    simulate_drives(bags, world_seed, ENVIRONMENTS if encoder is None else ENVS, routes,
                    duration, pipeline, workers)
    if encoder is None:
        encoder = out / "encoder"
        if not (encoder / "encoder.json").exists():
            _run(["from ctl_data.cli import train_app; train_app()", "encoder",
                  *map(str, drives(bags, "mixed", routes)), "--out", str(encoder),
                  "--overwrite", "--pipeline", pipeline])
    data = out / "dataset"
    if not (data / "_card.json").exists():
        _run(["from ctl_data.cli import data_app; data_app()", "build-dataset",
              *(f"d{i + 1}=" + ",".join(map(str, drives(bags, e, routes)))
                for i, e in enumerate(ENVS)),
              "--out", str(data), "--work", str(out / "extracted"), "--workers", str(workers),
              "--pipeline", pipeline, "--set", f"visual.encoder={encoder}",
              "--set", f"dataset.split={split}", "-q"])
    return data


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="Folder of bags, encoder, dataset.")
    ap.add_argument("--world-seed", type=int, default=0, help="simulate --seed: the worlds.")
    ap.add_argument("--routes", type=int, default=6, help="Drives per environment.")
    ap.add_argument("--duration", type=float, default=60.0, help="Seconds per drive.")
    ap.add_argument("--encoder", type=Path, help="A trained encoder (default: train one on the "
                    "mixed drives).")
    ap.add_argument("--pipeline", default="sim")
    ap.add_argument("--split", default="bag", help="dataset.split (bag: whole drives).")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    data = claim_dataset(args.out, args.world_seed, args.routes, args.duration, args.encoder,
                         args.pipeline, args.split, args.workers)
    card = open_dataset(data).card
    for env, c in card["envs"].items():
        r = c["rows"]
        print(f"{env}: {r['extracted']} rows, {r['distinct']} distinct; train/val/test "
              f"{c['samples']['train']}/{c['samples']['val']}/{c['samples']['test']}; drives "
              + " / ".join(",".join(c.get("split_bags", {}).get(s, [])) for s in
                           ("train", "val", "test")))
    print(data)


if __name__ == "__main__":
    main()
