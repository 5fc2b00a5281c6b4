"""Statistics of Table IV: rates with 95 % intervals over training seeds and trials, and paired
tests of one method against another on the same start/goal pairs.

A method of the table is driven by several trained models (its training seeds), each through the
same ``P`` start/goal pairs, so its outcomes are an ``(S seeds, P pairs)`` matrix. Two sources of
variation: which model the recipe gave (seed) and which pair it met. Two intervals:

- **two-stage bootstrap**: resample the seeds with replacement and,
  independently, the pairs with replacement (one pair draw shared by every resampled seed, since
  the pairs are shared); the rate of each resampled matrix; the 2.5 and 97.5 percentiles. It
  keeps the trials of one model together, so a recipe that gives one good and one bad model is
  not credited with ``S x P`` independent trials.
- **Wilson** score interval of ``k`` successes in ``n = S x P`` trials: right for independent
  trials, too narrow when seeds differ; but never a point, where the bootstrap of a rate of 0
  or 1 is. ``nav.md`` ranks by the hull of the two (:func:`ctl_data.nav.table.hull`).

Paired comparisons pair, for methods A and B, A's ``s``-th seed with B's ``s``-th seed on pair
``p`` (a reference, which has no seeds, meets every seed with its own outcome on ``p``):

- binary outcomes (goal reached, OoD avoided): the **exact McNemar test**, a two-sided binomial
  test on the discordant pairs (A only vs B only), p = 1 when none differ;
- the fraction of the path on OoD terrain: an **exact sign-flip permutation test** of the mean
  paired difference (all ``2^n`` flips for ``n <= 16`` non-zero differences, else ``reps``
  seeded random flips, and the p-value counts the observed statistic).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Z95 = 1.959963984540054
#: Resamples of the bootstrap and of a Monte-Carlo permutation test.
REPS = 10_000
EXACT_FLIPS = 16


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of ``k`` successes in ``n`` trials."""
    if n <= 0:
        return (0.0, 1.0)
    p = k / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, mid - half), min(1.0, mid + half))


def bootstrap_rate(outcomes: np.ndarray, seed: int = 0, reps: int = REPS
                   ) -> tuple[float, float]:
    """95 % two-stage bootstrap interval of the mean of ``outcomes`` (S seeds, P pairs)."""
    o = np.asarray(outcomes, np.float64)
    if o.ndim != 2 or o.size == 0:
        raise ValueError("outcomes must be a non-empty (seeds, pairs) matrix")
    s, p = o.shape
    rng = np.random.default_rng([seed, 29])
    si = rng.integers(0, s, size=(reps, s))
    pi = rng.integers(0, p, size=(reps, p))
    means = o[si[:, :, None], pi[:, None, :]].mean((1, 2))
    lo, hi = np.percentile(means, [2.5, 97.5])
    return (float(lo), float(hi))


def mcnemar_exact(a: np.ndarray, b: np.ndarray) -> tuple[int, int, float]:
    """Discordant counts (a only, b only) and the two-sided exact McNemar p-value."""
    a, b = np.asarray(a, bool).ravel(), np.asarray(b, bool).ravel()
    if a.shape != b.shape:
        raise ValueError("paired outcomes must have the same shape")
    n10, n01 = int((a & ~b).sum()), int((~a & b).sum())
    n = n10 + n01
    if n == 0:
        return n10, n01, 1.0
    tail = sum(math.comb(n, i) for i in range(min(n10, n01) + 1)) / 2.0**n
    return n10, n01, min(1.0, 2.0 * tail)


def sign_flip(d: np.ndarray, seed: int = 0, reps: int = REPS) -> float:
    """Two-sided p-value of a zero mean paired difference ``d`` (sign-flip permutation)."""
    d = np.asarray(d, np.float64).ravel()
    d = d[d != 0]
    n = len(d)
    if n == 0:
        return 1.0
    obs = abs(d.sum())
    tol = 1e-12 * max(1.0, obs)
    if n <= EXACT_FLIPS:
        signs = ((np.arange(2**n)[:, None] >> np.arange(n)) & 1) * 2 - 1
        stats = np.abs(signs @ d)
        return float((stats >= obs - tol).mean())
    rng = np.random.default_rng([seed, 31])
    signs = rng.integers(0, 2, size=(reps, n)) * 2 - 1
    stats = np.abs(signs @ d)
    return float(((stats >= obs - tol).sum() + 1) / (reps + 1))


@dataclass(frozen=True)
class Rate:
    """A rate over a (seeds, pairs) matrix of 0/1 outcomes with both intervals."""

    k: int
    n: int
    rate: float
    bootstrap: tuple[float, float]
    wilson: tuple[float, float]


def rate(outcomes: np.ndarray, seed: int = 0) -> Rate:
    o = np.asarray(outcomes, np.float64)
    k, n = int(o.sum()), int(o.size)
    return Rate(k, n, k / n, bootstrap_rate(o, seed), wilson(k, n))


def paired(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outcomes (S_a, P) and (S_b, P) as paired rows: a reference (one row) meets every seed
    of the other; otherwise the first ``min(S_a, S_b)`` seeds are paired in order."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape[1] != b.shape[1]:
        raise ValueError("paired methods must drive the same pairs")
    if len(a) == 1 and len(b) > 1:
        a = np.repeat(a, len(b), 0)
    elif len(b) == 1 and len(a) > 1:
        b = np.repeat(b, len(a), 0)
    s = min(len(a), len(b))
    return a[:s], b[:s]


def overlapping(lo_hi: list[tuple[float, float]]) -> list[list[int]]:
    """Groups of consecutive items (already in rank order) whose intervals chain-overlap."""
    groups: list[list[int]] = []
    for i, (lo, hi) in enumerate(lo_hi):
        if groups and any(lo <= lo_hi[j][1] and hi >= lo_hi[j][0] for j in groups[-1]):
            groups[-1].append(i)
        else:
            groups.append([i])
    return groups
