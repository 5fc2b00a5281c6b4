"""Linear probe: how much terrain class the p-dim latents carry (the issue-4 check).

A multinomial logistic regression (torch, L-BFGS, small L2) on standardised latents, trained and
scored on a spatial split: cells are grouped in square blocks of the odometry frame and whole
blocks are held out, so a test cell's neighbours (which share its image patches) are never in
the training set.

Cells come from ``gridmaps.parquet`` snapshots (:func:`cells_from_gridmaps`): one row per map
cell, deduplicated over the overlapping snapshots (the latest snapshot wins, its latent being
the most fused), with the simulator's true class read at the cell centre from the truth npz.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch


@dataclass
class ProbeResult:
    accuracy: float  # held-out accuracy
    train_accuracy: float
    majority_baseline: float  # accuracy of always predicting the most frequent train class
    n_train: int
    n_test: int
    classes: list[int]
    per_class_recall: dict[int, float]


def fit_logistic(x: np.ndarray, y: np.ndarray, n_classes: int, l2: float = 1e-3,
                 seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Multinomial logistic regression; returns (weights, bias, feature mean, feature std)."""
    mean = x.mean(axis=0)
    std = x.std(axis=0) + 1e-9
    xt = torch.from_numpy(((x - mean) / std).astype(np.float64))
    yt = torch.from_numpy(y.astype(np.int64))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        w = torch.zeros(x.shape[1], n_classes, dtype=torch.float64, requires_grad=True)
        b = torch.zeros(n_classes, dtype=torch.float64, requires_grad=True)
        opt = torch.optim.LBFGS([w, b], lr=1.0, max_iter=500, line_search_fn="strong_wolfe")

        def closure() -> torch.Tensor:
            opt.zero_grad()
            loss = torch.nn.functional.cross_entropy(xt @ w + b, yt) + l2 * (w * w).sum()
            loss.backward()
            return loss

        opt.step(closure)
    return w.detach().numpy(), b.detach().numpy(), mean, std


def predict_logistic(model: tuple[np.ndarray, ...], x: np.ndarray) -> np.ndarray:
    w, b, mean, std = model
    return np.argmax(((x - mean) / std) @ w + b, axis=1)


def spatial_split(xy: np.ndarray, block: float, test_fraction: float, seed: int
                  ) -> np.ndarray:
    """Boolean test mask: whole ``block`` x ``block`` m squares drawn at random."""
    keys = np.floor(xy / block).astype(np.int64)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    n_blocks = int(inv.max()) + 1 if len(inv) else 0
    rng = np.random.default_rng(seed)
    test_blocks = rng.random(n_blocks) < test_fraction
    return test_blocks[inv]


def run_probe(lat: np.ndarray, cls: np.ndarray, test: np.ndarray, seed: int = 0) -> ProbeResult:
    """Fit on ``~test``, score on ``test``. Classes are re-indexed to the ones present."""
    classes = sorted(int(c) for c in np.unique(cls))
    index = {c: i for i, c in enumerate(classes)}
    y = np.array([index[int(c)] for c in cls], dtype=np.int64)
    tr = ~test
    model = fit_logistic(lat[tr], y[tr], len(classes), seed=seed)
    pred_te = predict_logistic(model, lat[test])
    pred_tr = predict_logistic(model, lat[tr])
    counts = np.bincount(y[tr], minlength=len(classes))
    recall = {}
    for c, i in index.items():
        m = y[test] == i
        if m.any():
            recall[c] = float((pred_te[m] == i).mean())
    return ProbeResult(
        accuracy=float((pred_te == y[test]).mean()) if test.any() else float("nan"),
        train_accuracy=float((pred_tr == y[tr]).mean()),
        majority_baseline=float((y[test] == counts.argmax()).mean()) if test.any() else 0.0,
        n_train=int(tr.sum()), n_test=int(test.sum()), classes=classes, per_class_recall=recall,
    )


def truth_class_at(truth: dict[str, Any], x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Simulator class index at odometry-frame points (nearest truth cell, edges clamp)."""
    classes = np.asarray(truth["classes"])
    res = float(truth["resolution"])
    ox, oy = (float(v) for v in np.asarray(truth["origin"]))
    h, w = classes.shape
    c = np.clip(np.rint((x - ox) / res).astype(np.int64), 0, w - 1)
    r = np.clip(np.rint((y - oy) / res).astype(np.int64), 0, h - 1)
    return classes[r, c]


def cells_from_gridmaps(table: Any, p: int) -> tuple[np.ndarray, np.ndarray]:
    """Deduplicated cells with a latent: (N, 2) centres x, y and (N, p) latents.

    ``table`` is a pyarrow Table of the gridmaps schema. Cells with NaN features or
    ``is_valid == 0`` are dropped; for a cell seen in several snapshots the latest is kept.
    """
    d = table.to_pydict()
    latest: dict[tuple[int, int], tuple[float, float, np.ndarray]] = {}
    for i in range(len(d["stamp"])):
        rows, cols, res = int(d["rows"][i]), int(d["cols"][i]), float(d["resolution"][i])
        cx, cy = float(d["center_x"][i]), float(d["center_y"][i])
        feats = np.stack([np.asarray(d[f"feat_{k}"][i], np.float32) for k in range(p)], axis=1)
        valid = np.asarray(d["is_valid"][i], np.float32) > 0.5
        ok = valid & np.isfinite(feats).all(axis=1)
        rr, cc = np.divmod(np.arange(rows * cols), cols)
        xs = cx + (cc - (cols - 1) / 2) * res
        ys = cy + (rr - (rows - 1) / 2) * res
        for j in np.flatnonzero(ok):
            key = (int(np.floor(xs[j] / res)), int(np.floor(ys[j] / res)))
            latest[key] = (float(xs[j]), float(ys[j]), feats[j])
    if not latest:
        return np.zeros((0, 2)), np.zeros((0, p), np.float32)
    xy = np.array([(v[0], v[1]) for v in latest.values()])
    lat = np.stack([v[2] for v in latest.values()]).astype(np.float32)
    return xy, lat
