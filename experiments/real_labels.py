"""Traction labels of the real Neato drives before and after the drive model (issue 27).

On a flat indoor floor the true traction is about 1 everywhere, so the labels of steady driving
should be close to 1 whatever the controller did. For each bag of ``../shared/realdata/neato``
and ``neato2022`` this extracts traction, gridmaps and samples three ways:

- ``before``: ``pipelines/neato.yaml`` as the issue measured it: no dead time, no reachable set,
  stale commands zeroed, reverse speed clipped (``clip_reverse``);
- ``neato``: ``pipelines/neato.yaml`` as shipped (the drive measured on the five 2024 drives);
- ``init``: the pipeline ``init-pipeline`` writes for that bag alone (what ``ctl-data extract
  BAG`` with no ``--pipeline`` uses).

and writes, per bag and way, the median xi_x of straight forward driving (``v_cmd`` beyond the
dead-band, ``|w_cmd| < 0.05``), of reversing, the shares of observed states and of samples with
``xi_x < 0.5`` and ``xi_z < 0``, and the flags' shares -> ``experiments/results/real_labels.json``.

    python -m experiments.real_labels
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from ctl_data.config import PipelineConfig
from ctl_data.errors import CtlError
from ctl_data.extract import extract_bag
from ctl_data.init_pipeline import draft_text
from ctl_data.pipeline_file import load_pipeline, pipeline_from_dict
from experiments.paths import REPO, shown

REAL = REPO.parent / "shared" / "realdata"
BAGS = [f"neato/{b}" for b in ("drive_square", "finite-state-controller", "obstacle-avoider",
                               "person_follower", "test-bag")] + \
    [f"neato2022/{b}" for b in ("drive_square_demo", "person_follower_demo", "test_drive")]
BEFORE = {"traction.actuator_delay_v": 0.0, "traction.actuator_delay_w": 0.0,
          "traction.actuator_tau_v": 0.0, "traction.actuator_tau_w": 0.0,
          "traction.reachable_v": None, "traction.reachable_w": None,
          "traction.stale_cmd_hold": False, "traction.clip_reverse": True}


def _median(x: np.ndarray) -> float | None:
    return round(float(np.median(x)), 3) if len(x) else None


def _share(m: np.ndarray) -> float | None:
    return round(float(m.mean()), 3) if len(m) else None


def label_stats(out: Path, deadband: float) -> dict[str, Any]:
    s = pq.read_table(out / "states.parquet").to_pandas()
    straight = s.observable_x & (s.v_cmd >= deadband) & (s.w_cmd.abs() < 0.05)
    reverse = s.observable_x & (s.v_cmd <= -deadband)
    row: dict[str, Any] = {
        "states": len(s),
        "straight_states": int(straight.sum()),
        "straight_xi_x_median": _median(s.xi_x[straight].to_numpy()),
        "reverse_states": int(reverse.sum()),
        "reverse_xi_x_median": _median(s.xi_x[reverse].to_numpy()),
        "observed_xi_x_median": _median(s.xi_x[s.observable_x].to_numpy()),
        "observed_xi_z_median": _median(s.xi_z[s.observable_z].to_numpy()),
        "observed_xi_x_below_0.5": _share((s.xi_x[s.observable_x] < 0.5).to_numpy()),
        "observed_xi_z_below_0": _share((s.xi_z[s.observable_z] < 0).to_numpy()),
    }
    samples = out / "samples.parquet"
    if samples.exists():
        t = pq.read_table(samples, columns=["xi_x", "xi_z"]).to_pandas()
        row.update(samples=len(t), samples_xi_x_below_0_5=_share((t.xi_x < 0.5).to_numpy()),
                   samples_xi_z_below_0=_share((t.xi_z < 0).to_numpy()),
                   samples_xi_x_mean=round(float(t.xi_x.mean()), 3) if len(t) else None)
    manifest = json.loads((out / "manifest.json").read_text())
    stats = manifest["products"]["traction"]["stats"]
    if "flags" in stats:
        row["flags"] = {"share_of_moving": stats["flags"]["share_of_moving"],
                        "flagged_share": stats["flags"]["flagged_share"]}
        row["warnings"] = stats["warnings"]
    return row


def _traction(cfg: PipelineConfig) -> dict[str, Any]:
    t = cfg.traction
    return {k: getattr(t, k) for k in ("actuator_delay_v", "actuator_tau_v", "actuator_delay_w",
                                       "actuator_tau_w", "reachable_v", "reachable_w",
                                       "reachable_shape", "stale_cmd_hold", "clip_reverse")}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="experiments/results/real_labels.json")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    result: dict[str, Any] = {"claim": "on a flat floor the labels of steady driving are close "
                              "to 1 whatever the controller did", "bags": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name in BAGS:
            bag = REAL / name
            if not bag.exists():
                result["bags"][name] = {"skipped": f"{shown(bag)} not found"}
                continue
            _, text = draft_text(bag, "init", "init-pipeline")
            import yaml

            ways = {"before": load_pipeline("neato", BEFORE), "neato": load_pipeline("neato"),
                    "init": pipeline_from_dict(yaml.safe_load(text))}
            row: dict[str, Any] = {}
            for way, cfg in ways.items():
                out = Path(tmp) / name.replace("/", "_") / way
                try:
                    extract_bag(bag, cfg, out)
                    note = {}
                except CtlError as err:  # e.g. no usable cloud: the labels alone
                    extract_bag(bag, cfg, out, ["traction"])
                    note = {"traction_only": str(err).replace(str(REAL), "realdata")}
                row[way] = {"traction": _traction(cfg), **note,
                            **label_stats(out, cfg.traction.deadband)}
            result["bags"][name] = row
            print(name, {w: (r["straight_xi_x_median"], r.get("samples_xi_x_below_0_5"))
                         for w, r in row.items()})
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
