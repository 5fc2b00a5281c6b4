"""Statistics over seeds for ``metrics.json`` and ``report.md``: pure functions over lists.

- :func:`describe`: mean, sample std and a 95% percentile-bootstrap interval of the mean of one
  quantity over seeds (``None`` entries, e.g. cells not defined for a seed, are left out);
- :func:`paired`: per-seed differences ``a - b`` of two methods run with the same seeds (seed s
  of one method against seed s of the other: same stage-1 model, same data order), their mean,
  std, bootstrap interval and the two-sided Wilcoxon signed-rank p-value;
- :func:`matrix`: either of them applied cell by cell to per-seed matrices (n_kj, f_kj, ...).

The bootstrap is seeded (``BOOTSTRAP``), so the same values give the same interval every run.
With one value the interval is that value and the std 0; with none every number is ``None``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

#: Settings of every bootstrap interval: confidence level, resamples, generator seed.
BOOTSTRAP: dict[str, float | int] = {"level": 0.95, "resamples": 4000, "seed": 0}

Stat = dict[str, Any]


def _clean(values: Sequence[float | None]) -> np.ndarray:
    return np.asarray([float(v) for v in values if v is not None and math.isfinite(v)],
                      dtype=float)


def bootstrap_interval(values: Sequence[float | None], level: float = 0.95,
                       resamples: int = 4000, seed: int = 0) -> tuple[float, float] | None:
    """Percentile bootstrap interval of the mean (``None`` without values)."""
    x = _clean(values)
    if len(x) == 0:
        return None
    if len(x) == 1 or np.all(x == x[0]):
        return float(x[0]), float(x[0])
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), size=(resamples, len(x)))].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def describe(values: Sequence[float | None]) -> Stat:
    """``{"n", "mean", "std", "ci95": [lo, hi]}`` of the finite values (sample std, ddof 1)."""
    x = _clean(values)
    if len(x) == 0:
        return {"n": 0, "mean": None, "std": None, "ci95": None}
    ci = bootstrap_interval(x.tolist(), float(BOOTSTRAP["level"]), int(BOOTSTRAP["resamples"]),
                            int(BOOTSTRAP["seed"]))
    return {"n": int(len(x)), "mean": float(x.mean()),
            "std": float(x.std(ddof=1)) if len(x) > 1 else 0.0,
            "ci95": None if ci is None else [ci[0], ci[1]]}


def wilcoxon_p(diffs: Sequence[float]) -> float | None:
    """Two-sided Wilcoxon signed-rank p-value of ``diffs`` (zero differences dropped);
    1.0 when every difference is zero, ``None`` without values."""
    d = _clean(diffs)
    if len(d) == 0:
        return None
    if np.all(d == 0):
        return 1.0
    from scipy.stats import wilcoxon

    with warnings.catch_warnings():
        # scipy warns that exact p-values are not available with ties/zeros: it then uses the
        # normal approximation, which is what we want for those cases
        warnings.simplefilter("ignore")
        return float(wilcoxon(d, zero_method="wilcox", alternative="two-sided").pvalue)


def paired(a: dict[str, float | None], b: dict[str, float | None]) -> Stat:
    """Per-seed differences ``a[s] - b[s]`` over the seeds both define: :func:`describe` of
    them plus ``wilcoxon_p`` and the seeds used."""
    seeds = sorted((s for s in a if s in b and a[s] is not None and b[s] is not None
                    and math.isfinite(float(a[s])) and math.isfinite(float(b[s]))),  # type: ignore[arg-type]
                   key=_seed_key)
    diffs = [float(a[s]) - float(b[s]) for s in seeds]  # type: ignore[arg-type]
    return {**describe(diffs), "wilcoxon_p": wilcoxon_p(diffs), "seeds": seeds}


def _seed_key(s: str) -> tuple[int, str]:
    return (int(s), s) if s.lstrip("-").isdigit() else (0, s)


Matrix = list[list[float | None]]


def matrix(per_seed: Sequence[Matrix], fn: Callable[[list[float | None]], Stat] = describe
           ) -> list[list[Stat | None]]:
    """``fn`` of each cell over seeds; ``None`` where no seed defines the cell."""
    if not per_seed:
        return []
    rows, cols = len(per_seed[0]), len(per_seed[0][0]) if per_seed[0] else 0
    out: list[list[Stat | None]] = []
    for k in range(rows):
        row: list[Stat | None] = []
        for j in range(cols):
            cell = [m[k][j] for m in per_seed]
            row.append(fn(cell) if any(v is not None for v in cell) else None)
        out.append(row)
    return out


def paired_matrix(a: dict[str, Matrix], b: dict[str, Matrix]) -> list[list[Stat | None]]:
    """:func:`paired` cell by cell of two methods' per-seed matrices (seed -> matrix)."""
    seeds = [s for s in a if s in b]
    if not seeds:
        return []
    first = a[seeds[0]]
    out: list[list[Stat | None]] = []
    for k in range(len(first)):
        row: list[Stat | None] = []
        for j in range(len(first[k])):
            ca = {s: a[s][k][j] for s in seeds}
            cb = {s: b[s][k][j] for s in seeds}
            defined = any(ca[s] is not None and cb[s] is not None for s in seeds)
            row.append(paired(ca, cb) if defined else None)
        out.append(row)
    return out


def series(per_seed: Sequence[Sequence[float | None]]) -> list[Stat | None]:
    """:func:`describe` per position of per-seed lists (e.g. one value per stage)."""
    if not per_seed:
        return []
    size = max(len(s) for s in per_seed)
    out: list[Stat | None] = []
    for i in range(size):
        cell = [s[i] if i < len(s) else None for s in per_seed]
        out.append(describe(cell) if any(v is not None for v in cell) else None)
    return out


def fmt(stat: Stat | None, digits: int = 2, interval: bool = True) -> str:
    """``mean ± std [lo, hi]`` (one seed: the value), ``–`` when undefined."""
    if not stat or stat.get("mean") is None:
        return "–"
    m, sd, n = stat["mean"], stat["std"], stat["n"]
    if n <= 1:
        return f"{m:.{digits}f}"
    text = f"{m:.{digits}f} ± {sd:.{digits}f}"
    if interval and stat.get("ci95"):
        lo, hi = stat["ci95"]
        text += f" [{lo:.{digits}f}, {hi:.{digits}f}]"
    return text


def fmt_p(p: float | None) -> str:
    if p is None:
        return "–"
    return f"{p:.3f}" if p >= 0.001 else f"{p:.1e}"
