"""``runs/ID/report.md`` with PNG figures, from ``metrics.json`` and the stage metas.

Tables in the layout of the paper: Table II (adaptation n_{j,j}) and Table III (forgetting
f_{k,j} per test environment k and stage j), mean +- std [95% bootstrap interval] over seeds; the
paired per-seed differences of proposed against each other method (bootstrap interval, Wilcoxon
signed-rank p); the filter's kept fraction and R's held-out quality per stage; calibration (95%
interval coverage, median epistemic and aleatoric variance per test split and stage, and the first
stage's train/val/test NLL); memory kept per method;
a heat map of n_{k,j} per method; the PCA of real vs recalled phi per stage (paper Fig. 5) for
the methods that train a recall model (proposed vs ngr). The summary paragraph is computed from
the numbers; what it says of a method (keeps no data, upper bound) comes from the registry.
matplotlib is imported only when a figure is drawn.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ctl_data.atomic import atomic_write_text
from ctl_data.datasets import open_dataset
from ctl_data.datasets.read import split_note
from ctl_data.errors import CtlError, DatasetError
from ctl_data.train import caveats, continued, stats
from ctl_data.train.checkpoints import (
    SAMPLES_FILE,
    load_tensors,
    read_meta,
    read_run_json,
    stage_dir,
)
from ctl_data.train.data import load_training_split
from ctl_data.train.evaluate import read_metrics
from ctl_data.train.metrics import DIAGNOSTICS, mean_std
from ctl_data.train.registry import Method, lookup, registered
from ctl_data.yamlio import one_line

if TYPE_CHECKING:
    from types import ModuleType

log = logging.getLogger(__name__)

#: What a table shows instead of a number that is no measurement (the warnings say why).
DEGENERATE = "degenerate (see warnings)"

#: The paired comparisons the summary states (issue 12: against ngr and wvn; the table has all).
SUMMARY_PAIRS = ("ngr", "wvn")


def _is(name: str, test: Callable[[Method], bool]) -> bool:
    """Whether the registered method ``name`` passes ``test`` (False for unregistered ones)."""
    found = lookup(name)
    return found is not None and test(found)


def _recall_methods() -> list[Method]:
    return [x for x in registered() if x.uses_recall]


def _neither(names: list[str]) -> str:
    if len(names) == 2:
        return f"neither {names[0]} nor {names[1]} was run"
    return f"none of {', '.join(names)} was run" if len(names) > 1 else f"{names[0]} was not run"


def _cell(metrics: dict[str, Any], method: str, key: str, k: int, j: int) -> list[float | None]:
    return [s[key][k][j] for s in metrics["methods"][method]["seeds"].values()]


def _mean(metrics: dict[str, Any], method: str, key: str, k: int, j: int) -> float | None:
    return mean_std(_cell(metrics, method, key, k, j))[0]


def _stat(metrics: dict[str, Any], method: str, key: str, k: int, j: int
          ) -> stats.Stat | None:
    cells = metrics["methods"][method]["summary"][key]
    return cells[k][j] if k < len(cells) and j < len(cells[k]) else None


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
            *("| " + " | ".join(r) + " |" for r in rows)]


def summary(metrics: dict[str, Any]) -> list[str]:
    """Plain-language findings computed from the numbers."""
    envs, methods = metrics["envs"], list(metrics["methods"])
    last = len(envs) - 1
    if last < 1 or not methods:
        return ["Only one stage was run, so there is no forgetting to measure; the table below "
                "gives the fit on the first environment."]
    fm_d1 = {m: _mean(metrics, m, "fm", 0, last) for m in methods}
    known = {m: v for m, v in fm_d1.items() if v is not None}
    lines = []
    if known:
        order = sorted(known, key=lambda m: known[m])
        lines.append(f"Forgetting on {envs[0]} after the last stage ({envs[last]}), lowest first: "
                     + ", ".join(f"{m} {known[m]:.2f}" for m in order) + ".")
        free = [m for m in order if _is(m, lambda x: x.memory_free)]
        if free:
            lines.append(f"Among the methods that keep no data ({', '.join(free)}), {free[0]} "
                         f"forgets least on {envs[0]} and {free[-1]} most.")
        for ub in (x for x in registered() if x.upper_bound and x.name in known):
            best = order[0] == ub.name
            lines.append(f"{ub.label} ({ub.name}) " + ("has" if best else "does not have")
                         + " the lowest forgetting, as expected of the upper bound"
                         + ("." if best else f" (lowest: {order[0]})."))
    for name, pair in (metrics.get("paired") or {}).items():
        if name.split("-", 1)[1] not in SUMMARY_PAIRS:
            continue  # the paired table has every method
        cell = pair["fm"][0][last] if pair["fm"] else None
        if cell and cell["mean"] is not None and cell["n"] > 1:
            ref, other = name.split("-", 1)
            lo, hi = cell["ci95"]
            lines.append(f"Paired over {cell['n']} seeds, {ref} - {other} forgetting on "
                         f"{envs[0]} is {cell['mean']:+.2f} (95% interval {lo:+.2f} to "
                         f"{hi:+.2f}, Wilcoxon p = {stats.fmt_p(cell['wilcoxon_p'])}).")
    mean_fm = {}
    for m in methods:
        vals = [v for v in (_mean(metrics, m, "fm", k, last) for k in range(last))
                if v is not None]
        if vals:
            mean_fm[m] = sum(vals) / len(vals)
    if mean_fm:
        best = min(mean_fm, key=lambda m: mean_fm[m])
        lines.append(f"Averaged over every earlier environment after the last stage, {best} "
                     f"forgets least ({mean_fm[best]:.2f}).")
    adapt = {m: [_mean(metrics, m, "nll", j, j) for j in range(len(envs))] for m in methods}
    adapt_mean = {m: np.mean([v for v in a if v is not None]) for m, a in adapt.items()
                  if any(v is not None for v in a)}
    if adapt_mean:
        best = min(adapt_mean, key=lambda m: adapt_mean[m])
        worst = max(adapt_mean, key=lambda m: adapt_mean[m])
        lines.append(f"Adaptation (mean n_jj over stages): best {best} {adapt_mean[best]:.2f}, "
                     f"worst {worst} {adapt_mean[worst]:.2f}; lower NLL is better, and a method "
                     "can trade adaptation for memory.")
    return [" ".join(lines)]


def write_report(run_dir: str | Path) -> Path:
    """Write a finished run's ``report.md`` (tables over seeds, the paired comparisons, R's and
    the calibration numbers, memory kept) with ``nll_heatmap.png`` and ``recall_pca.png``.

    Args:
        run_dir: a run folder with its ``config.json`` and ``metrics.json``.

    Returns:
        The path of ``report.md``.

    Raises:
        DatasetError: ``metrics.json`` is missing, unreadable or of another format version
            (:func:`ctl_data.train.evaluate.read_metrics`), or a split for the PCA cannot be
            read.
    """
    run_dir = Path(run_dir)
    cfg = read_run_json(run_dir / "config.json", "the run's config", DatasetError)
    metrics = read_metrics(run_dir / "metrics.json")
    envs, methods = metrics["envs"], list(metrics["methods"])
    seeds = sorted({s for m in methods for s in metrics["methods"][m]["seeds"]}, key=int)
    found, small = _caveats(run_dir, cfg, metrics, seeds)

    def col(j: int, text: str) -> str:  # a column of stage j: marked if not new, or tiny
        env = envs[j]
        return continued.stage_label(metrics, j, text) + \
            (f" ({small[env]} test rows)" if env in small else "")
    md = [f"# Continual traversability run `{one_line(run_dir.name)}`", "",
          f"Data `{one_line(cfg['data'])}`, sequence {', '.join(envs)}, methods "
          f"{', '.join(methods)}, "
          f"{len(seeds)} seed(s), budget `{cfg['train']['budget']}`"
          + (f", continued from `{cfg['from']}`" if cfg.get("from") else "") + ".", "",
          "NLL is the ensemble Gaussian NLL (s2 = aleatoric + epistemic) on each environment's "
          "test split, in the target units z-scored with the first stage's constants; lower is "
          "better. Forgetting f_kj = max(0, n_kj - min_{i<j} n_ki).", "",
          *split_note(cfg["data"]), "",  # held out or in-sample (ctl_data.datasets.read)
          *_warnings_section(found),
          *continued.report_lines(metrics),
          "## What this shows", "",
          *(["Read with the warnings above: they say which of these numbers mean little.",
             ""] if found else []),
          *summary(metrics), ""]
    md += ["## Table II: adaptation n_jj (mean ± std [95% bootstrap interval] over seeds)", ""]
    md += _table(["method", *(col(j, e) for j, e in enumerate(envs))],
                 [[m, *(stats.fmt(_stat(metrics, m, "nll", j, j)) for j in range(len(envs)))]
                  for m in methods])
    md += ["", "## Table III: forgetting f_kj on test environment k after stage j", ""]
    for k in range(len(envs) - 1):
        md += [f"Test environment {envs[k]}"
               + (f" ({small[envs[k]]} test rows)" if envs[k] in small else "") + ":", ""]
        md += _table(["method", *(continued.stage_label(metrics, j, f"after {envs[j]}")
                                  for j in range(k + 1, len(envs)))],
                     [[m, *(stats.fmt(_stat(metrics, m, "fm", k, j))
                            for j in range(k + 1, len(envs)))] for m in methods])
        md.append("")
    md += _paired_section(metrics)
    md += _recall_section(metrics)
    md += _calibration_section(metrics)
    md += ["## Memory kept between stages (KiB, seed " + (seeds[0] if seeds else "-") + ")", "",
           "Model parameters plus data/buffers the method carries into the next stage, and the "
           "seen-velocity histogram of a method that samples v^r from it.", ""]
    mem_rows = []
    for m in methods:
        metas = _metas(run_dir, cfg, m, int(seeds[0])) if seeds else []
        mem_rows.append([m, *(f"{x['memory_bytes']['total'] / 1024:.1f}"
                              f" (data {x['memory_bytes']['data'] / 1024:.1f}"
                              + (f", histogram {x['memory_bytes']['histogram'] / 1024:.1f}"
                                 if x["memory_bytes"].get("histogram") else "") + ")"
                              for x in metas)])
    md += _table(["method", *cfg["seq"]], mem_rows)
    md += ["", "## Figures", "", "![NLL heat maps](nll_heatmap.png)", ""]
    _heatmaps(run_dir / "nll_heatmap.png", metrics)
    pca_note = _pca_figure(run_dir / "recall_pca.png", run_dir, cfg, seeds)
    md += [pca_note, ""]
    out = run_dir / "report.md"
    atomic_write_text(out, "\n".join(md) + "\n")
    return out


def _caveats(run_dir: Path, cfg: dict[str, Any], metrics: dict[str, Any],
             seeds: list[str]) -> tuple[list[caveats.Caveat], dict[str, int]]:
    """The run's caveats (:mod:`ctl_data.train.caveats`), each also logged as a warning, and
    the environments of too small a test split, by their rows."""
    try:
        card = open_dataset(cfg["data"])
    except CtlError:
        card = None  # the dataset moved: its split checks are left out
    metas = {m: _metas(run_dir, cfg, m, int(seeds[0])) for m in metrics["methods"]} \
        if seeds else {}
    found = caveats.run_caveats(card, metrics["envs"], metrics, metas)
    for c in found:
        log.warning(f"report {run_dir.name}: {c.line()}")
    rows = {e: caveats.rows_in_test(card, e) for e in metrics["envs"]}
    return found, {e: n for e, n in rows.items() if n is not None and n < caveats.MIN_SPLIT_ROWS}


def _warnings_section(found: list[caveats.Caveat]) -> list[str]:
    if not found:
        return []
    return ["## Warnings: read these first", "",
            *(f"- **{c.what}** {c.todo}" for c in found), ""]


def _paired_section(metrics: dict[str, Any]) -> list[str]:
    """Per-seed differences reference - other: FM on the first env and mean FM after the last
    stage, and n_jj averaged over nothing (each stage's adaptation is in Table II)."""
    pairs, envs = metrics.get("paired") or {}, metrics["envs"]
    last = len(envs) - 1
    if not pairs or last < 1:
        return []
    ref = metrics["statistics"]["reference"]
    md = [f"## Paired differences over seeds ({ref} - other)", "",
          f"Seed s of {ref} against seed s of the other method (the same stage-1 model and data "
          "order): mean ± std [95% bootstrap interval] of the differences and the two-sided "
          "Wilcoxon signed-rank p-value. Negative = "
          f"{ref} forgets less.", ""]
    rows = []
    for name, pair in pairs.items():
        other = name.split("-", 1)[1]
        d1 = pair["fm"][0][last] if pair["fm"] else None
        mean = pair["fm_mean_last"]
        rows.append([other, stats.fmt(d1), stats.fmt_p(d1["wilcoxon_p"] if d1 else None),
                     str(d1["n"] if d1 else 0), stats.fmt(mean), stats.fmt_p(mean["wilcoxon_p"])])
    md += _table(["other", f"Δ FM {envs[0]} after {envs[last]}", "p", "seeds",
                  f"Δ mean FM after {envs[last]}", "p"], rows)
    return [*md, ""]


def _recall_section(metrics: dict[str, Any]) -> list[str]:
    """The filter's kept fraction and R's held-out quality per stage (mean ± std over seeds)."""
    which = [m for m in metrics["methods"] if _is(m, lambda x: x.uses_recall)]
    if not which:
        return []
    envs = metrics["envs"]
    notes = "; ".join(f"{x.name}: {x.recall_kept}" for x in _recall_methods()
                      if x.in_all or x.name in which)
    md = ["## The recall model R and the filter per stage (mean ± std over seeds)", "",
          f"Kept fraction: recalled samples used to train R^i ({notes}). Held-out "
          "reconstruction: squared error of R's reconstruction of the current environment's "
          "val phi, summed over the features (z-scored), against predicting the mean "
          "(the sum of the features' variances; R knows nothing at 100%). Spread: std of "
          "recalled phi / std of real phi, mean over features (1 = as varied as the data).", ""]
    rows = []
    for m in which:
        s = metrics["methods"][m]["summary"]
        for label, key in (("kept fraction", "kept_fraction"),
                           ("reconstruction", "recall_reconstruction"),
                           ("predict-the-mean", "recall_mean_reference"),
                           ("spread", "recall_spread")):
            cells = [DEGENERATE if key == "recall_spread" and v
                     and caveats.degenerate_spread(v.get("mean"))
                     else stats.fmt(v, interval=False) for v in s[key]]
            rows.append([m, label, *cells, *["–"] * (len(envs) - len(cells))])
        ratio = [DEGENERATE if b and caveats.degenerate_ratio(b.get("mean")) else _ratio(a, b)
                 for a, b in zip(s["recall_reconstruction"], s["recall_mean_reference"],
                                 strict=False)]
        rows.append([m, "reconstruction / mean", *ratio, *["–"] * (len(envs) - len(ratio))])
        rows += _two_sample_rows(m, s, len(envs))
        seen = [stats.fmt(v, interval=False) for v in s.get("recall_seen_spread") or []]
        if any(c != "–" for c in seen):  # runs from before heldout_seen have none
            rows.append([m, "spread, seen envs", *seen, *["–"] * (len(envs) - len(seen))])
            rows += _two_sample_rows(m, s, len(envs), "recall_seen_", ", seen envs")
    md += _table(["method", "quantity", *envs], rows)
    md += [TWO_SAMPLE_NOTE, ""]
    return [*md, ""]


#: What the two-sample rows of the recall table mean (issue 26).
TWO_SAMPLE_NOTE = (
    "Two-sample test (ctl_data/train/twosample.py): recalled phi decoded at the real v of the "
    "current environment's val rows against those rows' real phi; unbiased MMD² with a "
    "Gaussian kernel (median-heuristic bandwidth), threshold the 95% quantile of 200 label "
    "permutations (at most 300 rows per sample). MMD² above its threshold (p < 0.05): the "
    "recalls can be told from the data. Criteria: spread within [0.7, 1.5] and MMD² <= "
    "threshold. \"seen envs\": the same on the val rows of every environment seen so far, "
    "the same count from each: what R^i was trained to recall (d^i's rows alone are only "
    "part of it, so from stage 2 on the current-environment rows over-count a recall that "
    "remembers). With a held-out drive as val even real training rows can fail the MMD "
    "criterion (experiments/recall_seen.py compares with them).")


def _two_sample_rows(m: str, s: dict[str, Any], n_envs: int, prefix: str = "recall_",
                     label: str = "") -> list[list[str]]:
    """Rows of the recall table for R's two-sample test per stage: MMD² and its threshold,
    and the p value (means over seeds); ``prefix`` ``recall_seen_``: on the seen environments'
    pooled val rows, rows named with ``label``."""
    mmd, thr, p = (s.get(prefix + k) or [] for k in ("mmd2", "mmd2_threshold", "mmd_p"))

    def mean(v: stats.Stat | None) -> float | None:
        return None if not v else v.get("mean")

    cells = []
    for a, b in zip(mmd, thr, strict=False):
        ma, mb = mean(a), mean(b)
        cells.append("–" if ma is None or mb is None else f"{ma:.3f} / {mb:.3f}")
    p_cells = [stats.fmt(v, interval=False) for v in p]
    pad = ["–"] * n_envs
    return [[m, f"MMD² / threshold{label}", *cells, *pad[len(cells):]],
            [m, f"two-sample p{label}", *p_cells, *pad[len(p_cells):]]]


def _ratio(a: stats.Stat | None, b: stats.Stat | None) -> str:
    if not a or not b or a.get("mean") is None or not b.get("mean"):
        return "–"
    return f"{100 * a['mean'] / b['mean']:.0f}%"


def _calibration_section(metrics: dict[str, Any]) -> list[str]:
    """First stage train/val/test NLL and coverage; per method the coverage and the median
    variances on every test split after every stage."""
    envs, methods = metrics["envs"], list(metrics["methods"])
    md = ["## Calibration (mean over seeds)", "",
          "Coverage: fraction of test (sample, output) pairs inside the ensemble's 95% interval "
          "mu ± 1.96 s, s2 = s2_ale + s2_epi (0.95 = calibrated; lower = over-confident). "
          "s2_epi / s2_ale: medians of the epistemic and aleatoric variance (z-scored units) on "
          "the test split, which is what the tau filter thresholds (their sum).", ""]
    rows = []
    for m in methods:
        first = metrics["methods"][m]["summary"].get("first_stage") or {}
        if not first:
            continue
        rows.append([m, first["env"], *(f"{stats.fmt(first[sp]['nll'], interval=False)} "
                                         f"({stats.fmt(first[sp]['coverage95'], interval=False)})"
                                         for sp in ("train", "val", "test"))])
    if rows:
        md += ["First stage on its own environment: NLL (coverage of the 95% interval):", ""]
        md += _table(["method", "env", "train", "val", "test"], rows)
        md.append("")
    for m in methods:
        s = metrics["methods"][m]["summary"]
        md += [f"{m}: coverage / median s2_epi / median s2_ale on test env k (rows) after stage "
               "j (columns):", ""]
        body = []
        for k, env in enumerate(envs):
            cells = []
            for j in range(len(envs)):
                means = [(s[key][k][j] or {}).get("mean") if k < len(s[key]) else None
                         for key in DIAGNOSTICS]
                cells.append("–" if any(v is None for v in means) else
                             f"{means[0]:.2f} / {means[1]:.3f} / {means[2]:.3f}")
            body.append([env, *cells])
        md += _table(["test env", *(continued.stage_label(metrics, j, f"after {e}")
                                    for j, e in enumerate(envs))], body)
        md.append("")
    return md


def _metas(run_dir: Path, cfg: dict[str, Any], method: str, seed: int) -> list[dict[str, Any]]:
    out = []
    for off, env in enumerate(cfg["seq"]):
        folder = stage_dir(run_dir, method, seed, cfg["start_index"] + off, env)
        if (folder / "meta.json").exists():
            out.append(read_meta(folder))
    return out


def _pyplot() -> ModuleType:
    """matplotlib's pyplot on the Agg backend, imported only when a figure is drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _heatmaps(path: Path, metrics: dict[str, Any]) -> None:
    plt = _pyplot()
    envs, methods = metrics["envs"], list(metrics["methods"])
    n = len(envs)
    fig, axes = plt.subplots(1, max(len(methods), 1), figsize=(3.2 * max(len(methods), 1), 3.2),
                             squeeze=False)
    mats = {m: np.array([[_mean(metrics, m, "nll", k, j) if k <= j else np.nan
                          for j in range(n)] for k in range(n)], dtype=float) for m in methods}
    finite = [v for a in mats.values() for v in a[np.isfinite(a)]]
    # clip the colour scale at the 90th percentile: one exploding cell would flatten the rest
    vmin, vmax = (min(finite), float(np.percentile(finite, 90))) if finite else (0, 1)
    for ax, m in zip(axes[0], methods, strict=False):
        im = ax.imshow(mats[m], vmin=vmin, vmax=vmax, cmap="viridis")
        ax.set_title(m)
        ax.set_xticks(range(n), envs)
        ax.set_yticks(range(n), envs)
        ax.set_xlabel("after stage j")
        if ax is axes[0][0]:
            ax.set_ylabel("test env k")
        for k in range(n):
            for j in range(k, n):
                if np.isfinite(mats[m][k, j]):
                    ax.text(j, k, f"{mats[m][k, j]:.1f}", ha="center", va="center", fontsize=7,
                            color="w")
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="n_kj (mean over seeds; colour "
                 "clipped at the 90th percentile)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _pca_figure(path: Path, run_dir: Path, cfg: dict[str, Any], seeds: list[str]) -> str:
    which = [x.name for x in _recall_methods() if x.name in cfg["methods"]]
    if not which or not seeds:
        return f"(No recall PCA: {_neither([x.name for x in _recall_methods()])}.)"
    try:
        card = open_dataset(cfg["data"])
        real = {e: load_training_split(cfg["data"], e, "test", card).phi for e in cfg["seq"]
                if e in card.envs}
    except CtlError as err:
        return f"(No recall PCA: cannot read the data again: {err})"
    allreal = np.concatenate(list(real.values()))
    mean = allreal.mean(0)
    _, _, vt = np.linalg.svd(allreal - mean, full_matrices=False)
    proj = vt[:2].T
    seq = cfg["seq"]
    plt = _pyplot()
    fig, axes = plt.subplots(len(which), len(seq), figsize=(2.6 * len(seq), 2.6 * len(which)),
                             squeeze=False)
    seed = int(seeds[0])
    spread: dict[str, list[str]] = {m: [] for m in which}
    for r, m in enumerate(which):
        for c, env in enumerate(seq):
            ax = axes[r][c]
            for e in seq[: c + 1]:
                if e in real:
                    pts = (real[e][:300] - mean) @ proj
                    ax.scatter(pts[:, 0], pts[:, 1], s=3, alpha=0.4, label=f"real {e}")
            f = stage_dir(run_dir, m, seed, cfg["start_index"] + c, env) / SAMPLES_FILE
            if f.exists():
                sha = read_meta(f.parent)["files"].get(SAMPLES_FILE)  # its recorded sha256
                phi_r = load_tensors(f, sha)["phi"].numpy()
                seen = np.concatenate([real[e] for e in seq[: c + 1] if e in real])
                real_trace = float(np.trace(np.cov(seen.T)))
                spread[m].append(DEGENERATE if real_trace < caveats.MIN_MEAN_REFERENCE else
                                 f"{np.trace(np.cov(phi_r.T)) / real_trace:.2f}")
                rec = (phi_r - mean) @ proj
                ax.scatter(rec[:, 0], rec[:, 1], s=3, c="k", marker="x", label="recalled")
            else:
                spread[m].append("–")
            ax.set_title(f"{m}: R after {env}", fontsize=8)
            ax.tick_params(labelsize=6)
            if r == 0 and c == len(seq) - 1:
                ax.legend(fontsize=5, markerscale=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return ("![PCA of real vs recalled phi](recall_pca.png)\n\nPCA (fitted on the real test "
            f"phi of all environments) of the real phi seen so far and of phi recalled by R^j "
            f"after each stage, seed {seed}: recalls that sit on the real clouds of the earlier "
            "environments are what the rehearsal needs; recalls off them are noise.\n\n"
            "Spread of the recalled phi relative to the real phi seen so far (trace of the "
            "covariance, recalled / real; near 0 = collapsed recall, near 1 = same spread):\n\n"
            + "\n".join(_table(["method", *seq], [[m, *spread[m]] for m in which])))
