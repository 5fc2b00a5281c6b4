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


def _fmt(stat: dict[str, Any] | None, digits: int = 3) -> str:
    if not stat or stat.get("mean") is None:
        return "–"
    ci = stat.get("ci95")
    p = stat.get("wilcoxon_p")
    text = f"{stat['mean']:+.{digits}f}"
    if ci:
        text += f" [{ci[0]:+.{digits}f}, {ci[1]:+.{digits}f}]"
    if p is not None:
        text += f", p = {p:.3g}"
    return text


def markdown(result: dict[str, Any], name: str = "paper") -> list[str]:
    """The claim check's result as markdown tables: per world Table II, FM, first stage,
    recall quality and memory; pooled the paired statistics and the 2 x 2."""
    md: list[str] = []
    for world, entry in result["worlds"].items():
        r = entry["inputs"][name]
        envs = r["envs"]
        md += [f"**World {world}** (`{entry['data']}`, split {entry.get('split')}):", "",
               "| method | " + " | ".join(f"n {e}" for e in envs) + " | FM d1 after "
               f"{envs[-1]} | mean FM | memory kB (histogram) |",
               "|---" * (len(envs) + 4) + "|"]
        mem = r.get("memory_bytes_last_stage", {})
        for m in r["order_fm_d1"]:
            row = [f"{v['mean']:.3f}" if v and v.get("mean") is not None else "–"
                   for v in r["table_ii"][m]]
            fm1, fmm = r["fm_d1_after_last"][m], r["fm_mean_after_last"][m]
            b = mem.get(m, {})
            md.append(f"| {m} | " + " | ".join(row) + f" | {fm1['mean']:.3f} ± {fm1['std']:.3f}"
                      f" | {fmm['mean']:.3f} ± {fmm['std']:.3f} | "
                      f"{b.get('total', 0) / 1000:.1f} ({b.get('histogram', 0) / 1000:.2f}) |")
        first = next(iter(r["first_stage"].values()))
        md += ["", "T^1 on d1 (mean over seeds; NLL / coverage95): " + ", ".join(
            f"{split} {first[split]['nll']['mean']:.3f} / {first[split]['coverage95']['mean']:.3f}"
            for split in ("train", "val", "test")), ""]
        for m, q in r.get("recall", {}).items():
            md.append(f"R of {m}: kept " + ", ".join(
                "–" if v is None or v.get("mean") is None else f"{v['mean']:.2f}"
                for v in q["kept_fraction"]) + "; reconstruction / mean " + ", ".join(
                "–" if a is None or b is None or not b.get("mean") else
                f"{a['mean'] / b['mean']:.2f}" for a, b in zip(
                    q["recall_reconstruction"], q["recall_mean_reference"], strict=False))
                + "; spread " + ", ".join(
                "–" if v is None or v.get("mean") is None else f"{v['mean']:.2f}"
                for v in q["recall_spread"]))
        md.append("")
    pooled = result["pooled"][name]
    md += [f"**Pooled over {' x '.join(pooled['worlds'])} x seeds** (paired per world/seed):", "",
           "| contrast | FM d1 after last: mean [95%], Wilcoxon p | mean FM |", "|---|---|---|"]
    for pair, q in pooled["paired"].items():
        md.append(f"| {pair} | {_fmt(q['fm_d1_after_last'])} | {_fmt(q['fm_mean_after_last'])} |")
    sf = pooled.get("sampler_filter") or {}
    for key in ("sampler_effect", "filter_effect", "interaction", "proposed-seen - proposed",
                "ngr-seen - ngr", "proposed-seen - ngr-seen", "proposed - ngr"):
        if key in sf.get("fm_d1_after_last", {}):
            md.append(f"| {key} | {_fmt(sf['fm_d1_after_last'][key])} | "
                      f"{_fmt(sf['fm_mean_after_last'][key])} |")
    return md


def main() -> None:
    import argparse
    import json

    ap = argparse.ArgumentParser(description="A claim check result as markdown tables.")
    ap.add_argument("result", type=Path)
    ap.add_argument("--inputs", default="paper")
    args = ap.parse_args()
    print("\n".join(markdown(json.loads(args.result.read_text()), args.inputs)))


if __name__ == "__main__":
    main()
