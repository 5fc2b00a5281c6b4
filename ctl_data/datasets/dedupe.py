"""De-duplication of a dataset's rows and the held-out checks of its splits (``dataset.dedupe``).

A state is paired with every snapshot of its association window (``contacts.window``), and the
cells under its wheels are often the same in several of them: the extraction writes one row per
(state, snapshot) pair, so a state can stand in the samples 5 to 20 times with identical features.
:func:`dedupe_rows` collapses the rows of one state (``bag_id``, ``stamp``) whose features
(phi, v, xi) are identical to one row, that of the **earliest snapshot** (the rows come sorted by
bag, stamp, snapshot stamp; the earliest snapshot is the one closest in time to the state, so the
one a block split most often keeps), and counts the rows it stood for in ``views``. Rows of one
state that differ (the map changed between snapshots) stay, each with its own count.

:func:`held_out_stats` measures, per environment, what val and test share with train: the share
of their rows that have an identical (phi, v, xi) row in train (any state), the share whose
state has a row in train, and the share with a train state of the same bag within
``dataset.guard_seconds`` (the same place a moment apart). Every split but ``random`` keeps all
rows of a state on one side, so the first two are 0 there, and :func:`check_held_out` refuses a
build where they are not (a bug); the third is 0 for ``bag`` and ``block`` (the guard) and not
for ``state`` and ``random``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa

from ctl_data.errors import DatasetError
from ctl_data.layout import LABEL_COLUMNS, SPLITS


def feature_keys(table: pa.Table, columns: Sequence[str]) -> np.ndarray:
    """One opaque key per row of ``columns`` (as float64): equal keys, identical features.

    Every value is widened to float64 and ``-0.0`` folded into ``0.0``; NaN keys are equal only
    to the same NaN bits."""
    n = table.num_rows
    if not columns:
        return np.zeros(n, dtype=np.dtype((np.void, 1)))
    arr = np.empty((n, len(columns)), dtype=np.float64)
    for j, c in enumerate(columns):
        arr[:, j] = table.column(c).to_numpy(zero_copy_only=False).astype(np.float64) + 0.0
    return _void(arr.view(np.int64))


def _void(a: np.ndarray) -> np.ndarray:
    """Rows of the 2-D int64 array ``a`` as one void scalar each (sortable, comparable)."""
    a = np.ascontiguousarray(a)
    return a.view(np.dtype((np.void, a.dtype.itemsize * a.shape[1]))).reshape(-1)


def state_keys(bag: np.ndarray, stamp: np.ndarray) -> np.ndarray:
    """One key per row for its state (bag index, stamp)."""
    return _void(np.stack([bag.astype(np.int64), stamp.astype(np.int64)], axis=1))


def dedupe_rows(state: np.ndarray, features: np.ndarray, views: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Collapse rows of one state with identical features.

    Args:
        state: a key per row of its state (:func:`state_keys`).
        features: a key per row of its features (:func:`feature_keys`).
        views: the views each row already stands for (default 1 each).

    Returns:
        The indices of the rows kept (the first of each (state, features) group, in the given
        order: with the rows sorted by snapshot stamp within a state, the earliest snapshot's),
        ascending, and the views of each kept row (the sum over its group).
    """
    n = len(state)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    both = _pair_keys(state, features)
    _, first, inverse = np.unique(both, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    w = np.ones(n, np.int64) if views is None else np.asarray(views, np.int64)
    counts = np.bincount(inverse, weights=w, minlength=len(first)).astype(np.int64)
    order = np.argsort(first, kind="stable")
    return first[order].astype(np.int64), counts[order]


def _pair_keys(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Concatenate two per-row void keys into one."""
    n = len(a)
    raw = np.concatenate([np.ascontiguousarray(a).view(np.uint8).reshape(n, -1),
                          np.ascontiguousarray(b).view(np.uint8).reshape(n, -1)], axis=1)
    raw = np.ascontiguousarray(raw)
    return raw.view(np.dtype((np.void, raw.shape[1]))).reshape(-1)


def _share(hit: np.ndarray) -> float | None:
    return round(float(hit.mean()), 6) if hit.size else None


def _near(bag: np.ndarray, stamp: np.ndarray, train: np.ndarray, rows: np.ndarray,
          within_ns: int) -> np.ndarray:
    """Per row of ``rows`` (a mask): a train state of the same bag is within ``within_ns``."""
    out = np.zeros(int(rows.sum()), bool)
    idx = np.flatnonzero(rows)
    for b in np.unique(bag[idx]):
        t = np.sort(stamp[train & (bag == b)])
        mine = bag[idx] == b
        if t.size == 0:
            continue
        q = stamp[idx[mine]]
        k = np.searchsorted(t, q)
        gap = np.minimum(np.abs(q - t[np.clip(k, 0, t.size - 1)]),
                         np.abs(q - t[np.clip(k - 1, 0, t.size - 1)]))
        out[mine] = gap <= within_ns
    return out


def held_out_stats(split: np.ndarray, state: np.ndarray, features: np.ndarray,
                   bag: np.ndarray, stamp: np.ndarray, near_ns: int
                   ) -> dict[str, dict[str, float | int | None]]:
    """What val and test share with train, for the rows kept (``split`` >= 0).

    Returns, per split ``val`` and ``test``: ``rows``, ``identical_in_train`` (rows with an
    identical (phi, v, xi) row in train, of any state), ``state_in_train`` (rows whose state
    has a row in train) and ``near_train`` (rows with a train state of the same bag within
    ``near_ns``: the same place a moment apart), each as a count and a share (None for no
    rows)."""
    train = split == 0
    out: dict[str, dict[str, float | int | None]] = {}
    for s in (1, 2):
        m = split == s
        same = np.isin(features[m], features[train]) if m.any() else np.zeros(0, bool)
        st = np.isin(state[m], state[train]) if m.any() else np.zeros(0, bool)
        near = _near(bag, stamp, train, m, near_ns)
        out[SPLITS[s]] = {"rows": int(m.sum()),
                          "identical_in_train": int(same.sum()),
                          "identical_in_train_share": _share(same),
                          "state_in_train": int(st.sum()),
                          "state_in_train_share": _share(st),
                          "near_train": int(near.sum()),
                          "near_train_share": _share(near)}
    return out


def check_held_out(env: str, mode: str, stats: dict[str, dict[str, float | int | None]]) -> None:
    """Every split but ``random`` keeps a state's rows on one side, so no val or test row may
    have an identical train row or share its state with one: a build that finds otherwise has a
    bug, and is refused.

    Raises:
        DatasetError: a val or test row of ``env`` has an identical train row or a train state.
    """
    if mode == "random":
        return
    for s, st in stats.items():
        if st["identical_in_train"] or st["state_in_train"]:
            raise DatasetError(
                f"environment {env}: dataset.split={mode} put {st['identical_in_train']} of "
                f"{st['rows']} {s} rows with an identical (phi, v, xi) row in train and "
                f"{st['state_in_train']} with their state in train; a {mode} split must share "
                "none (a bug in ctl_data.datasets.splits: please report it)")


def feature_columns(phi_columns: Sequence[str], v_columns: Sequence[str]) -> list[str]:
    """The columns that make a row's features: phi, v and the labels xi."""
    return [*phi_columns, *v_columns, *LABEL_COLUMNS]
