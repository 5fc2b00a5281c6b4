"""Continual-learning metrics (method.md section 7): the NLL matrix n_{k,j} and forgetting f_{k,j}.

``nll[k][j]`` = n_{k,j}: ensemble NLL (s2 = s2_ale + s2_epi, mean over samples and both outputs)
on the test split of d^k after stage j, in the z-scored target space fixed at stage 1; null for
k > j (not seen yet). ``fm[k][j]`` = f_{k,j} = max(0, n_{k,j} - min_{i<j} n_{k,i}) with i ranging
over the stages k <= i < j where n_{k,i} exists; defined for j > k, null otherwise.

:func:`calibration` adds what explains an NLL: the coverage of the ensemble's 95% interval
(mu +- 1.96 s, s2 = s2_ale + s2_epi) and the median aleatoric and epistemic variances, in the same
z-scored units.

:func:`write_metrics` assembles a run's ``metrics.json`` from its finished stages.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ctl_data.datasets import open_dataset
from ctl_data.errors import DatasetError
from ctl_data.train import continued, stats
from ctl_data.train.checkpoints import (
    lineage_stages,
    load_stage,
    read_run_json,
    stage_dir,
    write_run_json,
)
from ctl_data.train.data import load_training_split
from ctl_data.train.ensemble import Normaliser, VectorEnsemble, ensemble_nll, predict
from ctl_data.versions import current_version

Matrix = list[list[float | None]]


def test_nll(model: VectorEnsemble, norm: Normaliser, x: np.ndarray, y: np.ndarray) -> float:
    """n on raw arrays ``x`` (N, D), ``y`` (N, O), normalised with the stage-1 constants."""
    model.eval()
    with torch.no_grad():
        return float(ensemble_nll(predict(model, norm.x(x)), norm.y(y)))


#: Two-sided 95% quantile of the standard normal: the ensemble's 95% interval is mu +- Z95 s.
Z95 = 1.959963984540054


def calibration(model: VectorEnsemble, norm: Normaliser, x: np.ndarray, y: np.ndarray
                ) -> dict[str, float]:
    """On raw ``x`` (N, D), ``y`` (N, O), normalised with the stage-1 constants: ensemble NLL (as
    :func:`test_nll`), ``coverage95`` = fraction of (sample, output) pairs with
    |y - mu| <= 1.96 sqrt(s2), and the medians over (sample, output) of s2_epi and s2_ale."""
    model.eval()
    with torch.no_grad():
        mom = predict(model, norm.x(x))
        yt = norm.y(y)
        z = (yt - mom.mu).abs() / mom.s2.sqrt()
        return {"nll": float(ensemble_nll(mom, yt)),
                "coverage95": float((z <= Z95).double().mean()),
                "s2_epi_median": float(mom.s2_epi.median()),
                "s2_ale_median": float(mom.s2_ale.median())}


def forgetting(nll: Matrix) -> Matrix:
    """f_{k,j} from an n matrix (rows k, columns j); None where undefined."""
    size = len(nll)
    fm: Matrix = [[None] * size for _ in range(size)]
    for k in range(size):
        for j in range(k + 1, size):
            cur = nll[k][j]
            past = [v for v in (nll[k][i] for i in range(k, j)) if v is not None]
            if cur is None or not past:
                continue
            fm[k][j] = max(0.0, cur - min(past))
    return fm


def nll_matrix(envs: list[str], stages: list[dict[str, Any]]) -> Matrix:
    """n matrix from the per-stage metas of one lineage (stage j has ``test_nll`` by env)."""
    size = len(envs)
    out: Matrix = [[None] * size for _ in range(size)]
    for j, meta in enumerate(stages):
        for k, env in enumerate(envs[: j + 1]):
            val = meta.get("test_nll", {}).get(env)
            out[k][j] = None if val is None or not math.isfinite(val) else float(val)
    return out


def mean_std(values: list[float | None]) -> tuple[float | None, float | None, int]:
    vals = [v for v in values if v is not None]
    if not vals:
        return None, None, 0
    m = sum(vals) / len(vals)
    sd = math.sqrt(sum((v - m) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else 0.0
    return m, sd, len(vals)


# ---------------------------------------------------------------- a run's metrics.json

#: What ``diagnose_lineage`` measures on every test split after every stage (calibration keys).
DIAGNOSTICS = ("coverage95", "s2_epi_median", "s2_ale_median")

#: Per-stage numbers of R read from the stage metas (``recall`` section): metrics key -> path.
RECALL_KEYS = {
    "kept_fraction": ("recall_kept_fraction",),
    "recall_reconstruction": ("heldout", "reconstruction"),
    "recall_mean_reference": ("heldout", "mean_reference"),
    "recall_spread": ("heldout", "spread"),
    "recall_spread_sampler": ("spread_sampler",),
    # R's two-sample test on the current environment's val phi (ctl_data/train/twosample.py)
    "recall_mmd2": ("heldout", "mmd2"),
    "recall_mmd2_threshold": ("heldout", "mmd2_threshold"),
    "recall_mmd_p": ("heldout", "mmd_p"),
    # the same on every seen environment's val rows, pooled alike (recall.seen_quality)
    "recall_seen_reconstruction": ("heldout_seen", "reconstruction"),
    "recall_seen_mean_reference": ("heldout_seen", "mean_reference"),
    "recall_seen_spread": ("heldout_seen", "spread"),
    "recall_seen_mmd2": ("heldout_seen", "mmd2"),
    "recall_seen_mmd2_threshold": ("heldout_seen", "mmd2_threshold"),
    "recall_seen_mmd_p": ("heldout_seen", "mmd_p"),
}


def lineage_folders(folder: Path) -> list[Path]:
    """The stage folders of this stage and its ancestors (oldest first), following ``parent``
    while the parent folders still exist; a chain that loops is refused."""
    return [f for f, _ in lineage_stages(folder)]


def _dig(d: Any, path: tuple[str, ...]) -> float | None:
    for key in path:
        if not isinstance(d, dict) or key not in d:
            return None
        d = d[key]
    return float(d) if isinstance(d, int | float) and math.isfinite(d) else None


SplitLoader = Callable[[str, str, list[str], str], tuple[np.ndarray, np.ndarray]]


def diagnose_lineage(envs: list[str], folders: list[Path | None], load: SplitLoader,
                     scored: Callable[[int, str], bool] | None = None) -> dict[str, Any]:
    """Per-seed numbers of one lineage (stage folders oldest first, one per env of ``envs``;
    None for a stage whose folder is not there): the n and f matrices, :data:`DIAGNOSTICS` per
    (test env k, stage j) as matrices, R's numbers per stage (:data:`RECALL_KEYS`) and
    :func:`calibration` of the first stage on its own environment's train, val and test
    splits. ``load(env, split, v_columns, label_timing)`` gives raw (x, y) of a split as the
    checkpoint was trained on it; ``scored(j, env)``, whether stage j is scored on ``env``'s
    splits here (default: every environment its meta has a test NLL of)."""
    size = len(envs)
    metas: list[dict[str, Any]] = []
    diag: dict[str, Matrix] = {k: [[None] * size for _ in range(size)] for k in DIAGNOSTICS}
    first: dict[str, Any] = {}

    def here(j: int, env: str, meta: dict[str, Any]) -> bool:
        return meta.get("test_nll", {}).get(env) is not None and (scored is None
                                                                   or scored(j, env))

    for j, folder in enumerate(folders):
        if folder is None:
            metas.append({})
            continue
        ck = load_stage(folder)
        metas.append(ck.meta)
        v_cols, timing = list(ck.columns["v_columns"]), ck.config.label_timing
        for k, env in enumerate(envs[: j + 1]):
            if not here(j, env, ck.meta):
                continue  # not in the dataset (a --from run's earlier environment)
            cal = calibration(ck.ensemble, ck.norm, *load(env, "test", v_cols, timing))
            for key in DIAGNOSTICS:
                diag[key][k][j] = cal[key]
        if j == 0 and here(0, ck.meta["env"], ck.meta):
            # (a --from run's first stage may lie on an environment this dataset lacks)
            first = {"env": ck.meta["env"],
                     **{split: calibration(ck.ensemble, ck.norm,
                                           *load(ck.meta["env"], split, v_cols, timing))
                        for split in ("train", "val", "test")}}
    nll = nll_matrix(envs, metas)
    out: dict[str, Any] = {"nll": nll, "fm": forgetting(nll), **diag}
    for key, path in RECALL_KEYS.items():
        out[key] = [_dig(m.get("recall"), path) for m in metas]
    out["first_stage"] = first
    return out


def fm_mean_last(fm: Matrix) -> float | None:
    """Mean over the earlier environments k of f_{k,last} (None if none is defined)."""
    last = len(fm) - 1
    vals = [v for v in (fm[k][last] for k in range(last)) if v is not None]
    return sum(vals) / len(vals) if vals else None


def summarise_method(seeds: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Statistics over seeds of one method's per-seed entries (:mod:`ctl_data.train.stats`)."""
    entries = list(seeds.values())
    out: dict[str, Any] = {key: stats.matrix([e[key] for e in entries])
                           for key in ("nll", "fm", *DIAGNOSTICS)}
    out["fm_mean_last"] = stats.describe([fm_mean_last(e["fm"]) for e in entries])
    for key in RECALL_KEYS:
        out[key] = stats.series([e[key] for e in entries])
    firsts = [e["first_stage"] for e in entries if e.get("first_stage")]
    out["first_stage"] = {} if not firsts else {
        "env": firsts[0]["env"],
        **{split: {key: stats.describe([f[split][key] for f in firsts])
                   for key in ("nll", *DIAGNOSTICS)} for split in ("train", "val", "test")}}
    return out


#: The reference method of the paired comparisons: every other method is compared with it.
PAIRED_REFERENCE = "proposed"


def paired_comparisons(methods: dict[str, dict[str, Any]],
                       reference: str = PAIRED_REFERENCE) -> dict[str, Any]:
    """``"<reference>-<other>"``: per-seed differences reference - other of n, f and the mean
    forgetting after the last stage (:func:`ctl_data.train.stats.paired`)."""
    if reference not in methods:
        return {}
    ref = methods[reference]["seeds"]
    out = {}
    for name, entry in methods.items():
        if name == reference:
            continue
        other = entry["seeds"]
        out[f"{reference}-{name}"] = {
            "nll": stats.paired_matrix({s: e["nll"] for s, e in ref.items()},
                                       {s: e["nll"] for s, e in other.items()}),
            "fm": stats.paired_matrix({s: e["fm"] for s, e in ref.items()},
                                      {s: e["fm"] for s, e in other.items()}),
            "fm_mean_last": stats.paired({s: fm_mean_last(e["fm"]) for s, e in ref.items()},
                                         {s: fm_mean_last(e["fm"]) for s, e in other.items()}),
        }
    return out


# ---------------------------------------------------------------- metrics.json of a run

def _last_stages(run_dir: Path, cfg: dict[str, Any]) -> dict[str, dict[str, Path]]:
    out: dict[str, dict[str, Path]] = {}
    last = cfg["start_index"] + len(cfg["seq"]) - 1
    for m in cfg["methods"]:
        for s in cfg["seeds"]:
            folder = stage_dir(run_dir, m, s, last, cfg["seq"][-1])
            if (folder / "meta.json").exists():
                out.setdefault(m, {})[str(s)] = folder
    return out


def write_metrics(run_dir: Path) -> dict[str, Any]:
    """Assemble ``metrics.json`` (format :data:`ctl_data.versions.FORMATS` ``metrics``) from the
    finished stages of every lineage: per seed the n and f matrices, calibration and R's numbers
    per stage (:func:`diagnose_lineage`, which evaluates every stage's checkpoint on the test
    splits again), per method their statistics over seeds, and the paired per-seed differences
    of proposed against every other method.

    Args:
        run_dir: a run folder with its ``config.json`` and stage checkpoints.

    Returns:
        What was written to ``run_dir / "metrics.json"``.

    Raises:
        DatasetError: the run's dataset or one of its splits cannot be read.
        CheckpointError: a finished stage's checkpoint cannot be read.
    """
    cfg = read_run_json(run_dir / "config.json", "the run's config", DatasetError)
    envs = list(cfg["prior_envs"]) + list(cfg["seq"])
    card = open_dataset(cfg["data"])
    splits: dict[tuple[str, str, tuple[str, ...], str], tuple[Any, Any]] = {}

    def load(env: str, split: str, v_cols: list[str], timing: str) -> tuple[Any, Any]:
        key = (env, split, tuple(v_cols), timing)
        if key not in splits:
            s = load_training_split(cfg["data"], env, split, card, v_cols, timing)
            splits[key] = (s.x, s.y)
        return splits[key]

    prior = len(cfg["prior_envs"])  # a --from run's earlier stages: from the run it continues
    earlier, source = continued.earlier_metrics(cfg) if prior else (None, "")

    def scored(j: int, env: str) -> bool:
        return j >= prior and env in card.envs

    methods: dict[str, Any] = {}
    for m, seeds in _last_stages(run_dir, cfg).items():
        per_seed = {}
        for s, folder in seeds.items():
            chain: list[Path | None] = list(lineage_folders(folder)[-len(envs):])
            entry = diagnose_lineage(envs, [None] * (len(envs) - len(chain)) + chain, load,
                                     scored)
            if prior:
                continued.merge_earlier(entry, continued.earlier_seed(earlier, m, s), prior,
                                        tuple(RECALL_KEYS))
                entry["fm"] = forgetting(entry["nll"])
            per_seed[s] = entry
        methods[m] = {"seeds": per_seed, "summary": summarise_method(per_seed)}
    out: dict[str, Any] = {
        "format_version": current_version("metrics"), "envs": envs,
        "statistics": {"bootstrap": dict(stats.BOOTSTRAP), "interval": "percentile bootstrap "
                       "of the mean over seeds", "paired_test": "two-sided Wilcoxon signed-rank "
                       "on the per-seed differences (zero differences dropped)",
                       "reference": PAIRED_REFERENCE},
        "methods": methods, "paired": paired_comparisons(methods),
    }
    if prior:
        out["continued"] = continued.continued_info(cfg, envs, set(card.envs), source)
    write_run_json(run_dir / "metrics.json", out)
    return out
