"""Two-sample test of recalled against real phi: MMD with a permutation threshold.

R's recall is good where the phi it decodes at a real velocity cannot be told from the real phi
driven at that velocity. The test statistic is the unbiased squared maximum mean discrepancy
(Gretton et al. 2012) between the two samples under a Gaussian kernel exp(-|a-b|^2 / (2 h^2)),
h the median pairwise distance of the pooled sample (the median heuristic). Its null distribution
is drawn by permuting the pooled sample's labels; the threshold is that distribution's
(1 - level) quantile and the p value the share of permutations at least as large as the
observed statistic (the observed one counted among them, so p >= 1 / (permutations + 1)).
``indistinguishable`` is ``mmd2 <= threshold``: at ``level`` 0.05 a perfect recall fails about
one stage in twenty by chance.

Both samples are subsampled (seeded) to at most ``max_rows`` rows each, which bounds the kernel
matrix at (2 max_rows)^2 entries.
"""

from __future__ import annotations

import torch
from torch import Tensor

#: Default rows per sample, permutations and level of :func:`mmd_permutation_test`.
MAX_ROWS, PERMUTATIONS, LEVEL = 300, 200, 0.05


def _unbiased_mmd2(k: Tensor, labels: Tensor) -> Tensor:
    """Unbiased MMD^2 for each row of ``labels`` (P, 2n) of 0/1 (1 = first sample), kernel
    matrix ``k`` (2n, 2n), first and second samples of equal size n."""
    a = labels.to(k.dtype)
    b = 1.0 - a
    n = a[0].sum()
    diag = k.diagonal()

    def within(w: Tensor) -> Tensor:  # sum over pairs i != j inside the sample
        return torch.einsum("pi,ij,pj->p", w, k, w) - w @ diag

    cross = torch.einsum("pi,ij,pj->p", a, k, b)
    return within(a) / (n * (n - 1)) + within(b) / (n * (n - 1)) - 2.0 * cross / (n * n)


@torch.no_grad()
def mmd_permutation_test(x: Tensor, y: Tensor, generator: torch.Generator | None = None,
                         max_rows: int = MAX_ROWS, permutations: int = PERMUTATIONS,
                         level: float = LEVEL) -> dict[str, float | bool]:
    """MMD^2 of ``x`` (N, D) against ``y`` (K, D), the permutation threshold at ``level`` and
    the p value; both samples cut to the same size min(N, K, max_rows) by a seeded draw.

    Raises:
        ValueError: fewer than 2 rows in a sample, or the samples' widths differ.
    """
    if x.dim() != 2 or y.dim() != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"two-sample test: samples of shape {tuple(x.shape)} and "
                         f"{tuple(y.shape)} (need (N, D) and (K, D))")
    n = min(len(x), len(y), max_rows)
    if n < 2:
        raise ValueError(f"two-sample test: {min(len(x), len(y))} row(s) in a sample (need 2)")
    xs = x[torch.randperm(len(x), generator=generator)[:n]].double()
    ys = y[torch.randperm(len(y), generator=generator)[:n]].double()
    pooled = torch.cat([xs, ys])
    d2 = torch.cdist(pooled, pooled).pow(2)
    off = d2[~torch.eye(2 * n, dtype=torch.bool)]
    h2 = float(off.median()) if float(off.median()) > 0 else 1.0
    k = torch.exp(-d2 / (2.0 * h2))
    observed = torch.cat([torch.ones(n), torch.zeros(n)]).unsqueeze(0)
    perms = torch.stack([observed[0, torch.randperm(2 * n, generator=generator)]
                         for _ in range(permutations)])
    null = _unbiased_mmd2(k, perms)
    stat = float(_unbiased_mmd2(k, observed)[0])
    threshold = float(torch.quantile(null, 1.0 - level))
    p = (1 + int((null >= stat).sum())) / (permutations + 1)
    return {"mmd2": stat, "mmd2_threshold": threshold, "mmd_p": p, "mmd_rows": n,
            "indistinguishable": stat <= threshold}
