"""Continual-learning metrics (method.md section 7): the NLL matrix n_{k,j} and forgetting f_{k,j}.

``nll[k][j]`` = n_{k,j}: ensemble NLL (s2 = s2_ale + s2_epi, mean over samples and both outputs)
on the test split of d^k after stage j, in the z-scored target space fixed at stage 1; null for
k > j (not seen yet). ``fm[k][j]`` = f_{k,j} = max(0, n_{k,j} - min_{i<j} n_{k,i}) with i ranging
over the stages k <= i < j where n_{k,i} exists; defined for j > k, null otherwise.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from ctl_data.train.ensemble import Normaliser, VectorEnsemble, ensemble_nll, predict

Matrix = list[list[float | None]]


def test_nll(model: VectorEnsemble, norm: Normaliser, x: np.ndarray, y: np.ndarray) -> float:
    """n on raw arrays ``x`` (N, D), ``y`` (N, O), normalised with the stage-1 constants."""
    model.eval()
    with torch.no_grad():
        return float(ensemble_nll(predict(model, norm.x(x)), norm.y(y)))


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
