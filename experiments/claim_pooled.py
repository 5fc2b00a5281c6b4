"""What the claim check adds over one run's metrics (issue 26): per-seed FM, the 2 x 2 of recall
sampler x filter, the memory kept (the seen-velocity histogram included) and the paired
statistics pooled over (world, seed) pairs.

The 2 x 2: ngr (sampler ``limits``, no filter), proposed (``limits``, tau), ngr-seen (``seen``,
no filter), proposed-seen (``seen``, tau). Per seed, the sampler effect is the mean of
(ngr-seen - ngr) and (proposed-seen - proposed), the filter effect the mean of
(proposed - ngr) and (proposed-seen - ngr-seen), the interaction
(proposed-seen - ngr-seen) - (proposed - ngr); negative = less forgetting.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ctl_data.train import stats
from ctl_data.train.checkpoints import read_meta, stage_dir
from ctl_data.train.metrics import PAIRED_REFERENCE, fm_mean_last

#: (sampler, filter) -> method.
CELLS = {("limits", "none"): "ngr", ("limits", "tau"): "proposed",
         ("seen", "none"): "ngr-seen", ("seen", "tau"): "proposed-seen"}
QUANTITIES = ("fm_d1_after_last", "fm_mean_after_last")

PerSeed = dict[str, dict[str, dict[str, float | None]]]


def per_seed(metrics: dict[str, Any], prefix: str = "") -> PerSeed:
    """method -> quantity -> ``prefix + seed`` -> value (FM on d1 after the last stage, mean FM
    over d1..d_{last-1} after it)."""
    last = len(metrics["envs"]) - 1
    out: PerSeed = {}
    for m, entry in metrics["methods"].items():
        seeds = entry["seeds"]
        out[m] = {"fm_d1_after_last": {prefix + s: e["fm"][0][last] for s, e in seeds.items()},
                  "fm_mean_after_last": {prefix + s: fm_mean_last(e["fm"])
                                         for s, e in seeds.items()}}
    return out


def merge(parts: list[PerSeed]) -> PerSeed:
    out: PerSeed = {}
    for part in parts:
        for m, qs in part.items():
            for q, vals in qs.items():
                out.setdefault(m, {}).setdefault(q, {}).update(vals)
    return out


def _combine(values: PerSeed, terms: list[tuple[float, str]], q: str) -> dict[str, float]:
    """Per seed, sum of weight x value over ``terms`` (seeds every term defines)."""
    if any(m not in values for _, m in terms):
        return {}
    keys = set.intersection(*(set(k for k, v in values[m][q].items() if v is not None)
                              for _, m in terms))
    out = {}
    for k in keys:
        total = 0.0
        for w, m in terms:
            v = values[m][q][k]
            assert v is not None
            total += w * float(v)
        out[k] = total
    return out


def _stat(diffs: dict[str, float]) -> stats.Stat:
    vals = [diffs[k] for k in sorted(diffs)]
    return {**stats.describe(vals), "wilcoxon_p": stats.wilcoxon_p(vals), "pairs": len(vals)}


def sampler_filter(values: PerSeed) -> dict[str, Any]:
    """The 2 x 2's effects and simple contrasts per quantity (paired over the keys), or {}
    when a cell's method did not run."""
    if any(m not in values for m in CELLS.values()):
        return {}
    contrasts = {
        "sampler_effect": [(0.5, "ngr-seen"), (-0.5, "ngr"), (0.5, "proposed-seen"),
                           (-0.5, "proposed")],
        "filter_effect": [(0.5, "proposed"), (-0.5, "ngr"), (0.5, "proposed-seen"),
                          (-0.5, "ngr-seen")],
        "interaction": [(1.0, "proposed-seen"), (-1.0, "ngr-seen"), (-1.0, "proposed"),
                        (1.0, "ngr")],
        "proposed-seen - proposed": [(1.0, "proposed-seen"), (-1.0, "proposed")],
        "ngr-seen - ngr": [(1.0, "ngr-seen"), (-1.0, "ngr")],
        "proposed-seen - ngr-seen": [(1.0, "proposed-seen"), (-1.0, "ngr-seen")],
        "proposed - ngr": [(1.0, "proposed"), (-1.0, "ngr")],
    }
    out: dict[str, Any] = {"cells": {f"{s}/{f}": m for (s, f), m in CELLS.items()}}
    for q in QUANTITIES:
        means = {m: stats.describe(list(values[m][q].values()))["mean"] for m in CELLS.values()}
        out[q] = {"means": means,
                  **{name: _stat(_combine(values, terms, q)) for name, terms in contrasts.items()}}
    return out


def paired_to_reference(values: PerSeed, reference: str = PAIRED_REFERENCE) -> dict[str, Any]:
    """``reference - other`` per quantity, paired over the keys both define."""
    if reference not in values:
        return {}
    return {f"{reference}-{m}": {q: _stat(_combine(values, [(1.0, reference), (-1.0, m)], q))
                                 for q in QUANTITIES}
            for m in values if m != reference}


def memory(run_dir: Path, cfg: dict[str, Any]) -> dict[str, dict[str, int]]:
    """Bytes each method carries out of its last stage (seed ``cfg["seeds"][0]``): models,
    data, the seen-velocity histogram (0 where the method does not use it) and the total."""
    last = cfg["start_index"] + len(cfg["seq"]) - 1
    out = {}
    for m in cfg["methods"]:
        folder = stage_dir(run_dir, m, cfg["seeds"][0], last, cfg["seq"][-1])
        if (folder / "meta.json").exists():
            mb = read_meta(folder)["memory_bytes"]
            out[m] = {"models": mb["models"], "data": mb["data"],
                      "histogram": mb.get("histogram", 0), "total": mb["total"]}
    return out
