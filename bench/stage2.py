"""One continual stage to measure: stage 2 of a method's seeds on a synthetic d1, d2 of the
demo's size, with the claim check's budget (``benchmark``) cut to a few epochs.

:func:`prepare` writes the dataset and the stage-1 checkpoints once (a short stage 1: stage 2's
step costs do not depend on how well stage 1 trained); :func:`run_stage2` trains stage 2 of
every seed from them with :func:`ctl_data.train.stage.train_stage` and returns its wall time.
``python -m bench.stage2 --child ...`` runs one stage 2 in a process of its own (what
``bench_step`` times for each revision of the code, with that revision's ``ctl_data`` first on
the path) and prints its timings as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import torch

#: The demo's d2 has 14688 samples (random 80/10/10 split: 11750 training rows).
DEMO_D2_SAMPLES = 14688
#: What the claim check runs: ``benchmark`` budget epochs of T and of R per stage.
CLAIM_EPOCHS_T, CLAIM_EPOCHS_R = 300, 200


def stage_overrides(epochs_t: int, epochs_r: int, extra: list[str] | None = None) -> list[str]:
    """``benchmark`` with its epochs cut (validation at the last epoch, as the budget's last
    check) and ``extra`` overrides."""
    return [f"train.t_budget.max_epochs={epochs_t}", f"train.r_budget.max_epochs={epochs_r}",
            *(extra or [])]


def prepare(root: Path, n: int, method: str, seeds: int) -> Path:
    """The dataset and stage-1 checkpoints under ``root`` (kept: a second call reuses them);
    returns the stage-1 run folder."""
    from ctl_data.datasets.synthetic import make_synthetic_dataset
    from ctl_data.train.config import build_train_config
    from ctl_data.train.continual import RunRequest, run_continual

    run_id = "stage1" if method == "proposed" else f"stage1-{method}"
    run = root / "runs" / run_id
    if (run / "metrics.json").exists():
        return run
    data = root / "data"
    if not (data / "_card.json").exists():
        make_synthetic_dataset(data, envs=2, n=n, seed=0)
    cfg = build_train_config("benchmark", stage_overrides(2, 2))
    torch.set_num_threads(1)
    run_continual(RunRequest(data, ["d1"], [method], list(range(seeds)), cfg,
                             out=root / "runs", run_id=run_id))
    return run


def run_stage2(stage1: Path, out: Path, method: str, seeds: int, overrides: list[str],
               wrap: Any = None) -> dict[str, Any]:
    """Stage 2 (d2) of ``seeds`` seeds from ``stage1``'s checkpoints into ``out``; the wall time
    of the whole stage and of T's and R's fit loops (``wrap(name, fn)`` may wrap those)."""
    import ctl_data.train.stage as stage_mod
    from ctl_data.datasets import open_dataset
    from ctl_data.train.checkpoints import load_stage, stage_dir
    from ctl_data.train.config import build_train_config
    from ctl_data.train.registry import method_named
    from ctl_data.train.stage import StageInputs, train_stage

    torch.set_num_threads(1)
    cfg = build_train_config("benchmark", overrides)
    config = json.loads((stage1 / "config.json").read_text())
    data_dir = Path(config["data"])
    card = open_dataset(data_dir)
    spec = method_named(method)
    prevs = {s: load_stage(stage_dir(stage1, method, s, 1, "d1")) for s in range(seeds)}
    folders = {s: stage_dir(out, method, s, 2, "d2") for s in range(seeds)}
    times: dict[str, float] = {}
    originals = {}
    for name in ("train_traversability", "train_recall"):
        fn = getattr(stage_mod, name)
        originals[name] = fn

        def timed(*a: Any, _fn: Any = fn, _name: str = name, **k: Any) -> Any:
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                return _fn(*a, **k)
            finally:
                times[_name] = times.get(_name, 0.0) + time.perf_counter() - t0
                times[_name + "_cpu"] = times.get(_name + "_cpu", 0.0) + \
                    time.process_time() - c0
        setattr(stage_mod, name, wrap(name, timed) if wrap else timed)
    try:
        inputs = StageInputs(2, "d2", ["d1", "d2"], data_dir, card, cfg, spec)
        t0 = time.perf_counter()
        train_stage(inputs, folders, prevs, {}, f"[{method}] stage 2 d2")
        wall = time.perf_counter() - t0
    finally:
        for name, fn in originals.items():
            setattr(stage_mod, name, fn)
    meta = json.loads((folders[0] / "meta.json").read_text())
    rows = meta["dataset"]["samples"]["train"]
    return {"wall_s": wall, "t_fit_s": times.get("train_traversability", 0.0),
            "r_fit_s": times.get("train_recall", 0.0), "train_rows": rows,
            # CPU time of this process (one torch thread): less sensitive to a shared machine
            "t_fit_cpu_s": times.get("train_traversability_cpu", 0.0),
            "r_fit_cpu_s": times.get("train_recall_cpu", 0.0),
            "steps_t": cfg.t_budget.max_epochs * -(-rows // cfg.batch_size),
            "steps_r": cfg.r_budget.max_epochs * -(-rows // cfg.batch_size)
            if spec.uses_recall else 0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", action="store_true", help="Run one stage 2, print JSON.")
    ap.add_argument("--stage1", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--method", default="proposed")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--epochs-t", type=int, default=2)
    ap.add_argument("--epochs-r", type=int, default=2)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    res = run_stage2(args.stage1, args.out, args.method, args.seeds,
                     stage_overrides(args.epochs_t, args.epochs_r, args.overrides))
    print(json.dumps(res), flush=True)


if __name__ == "__main__":
    main()
