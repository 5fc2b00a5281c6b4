"""The trainer's view of a dataset: float32 (phi, v, y) arrays of one environment's split.

Datasets are opened and read only through :mod:`ctl_data.datasets` (card and schema-version
checks there); this module turns a split into arrays, refusing NaN and empty splits, and adds what
the trainer records: the environment's fingerprint and the velocity limits of the recall sampler.
Synthetic datasets for tests and benchmarks: :mod:`ctl_data.datasets.synthetic`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ctl_data import checked
from ctl_data.datasets.read import Dataset, open_dataset
from ctl_data.datasets.read import load_split as load_split_table
from ctl_data.errors import ConfigError, DatasetError
from ctl_data.layout import PIPELINE_FILE, SPLITS, STATE_INPUT_LIMITS, partition_dir
from ctl_data.pipeline_file import load_pipeline


@dataclass
class Split:
    """One environment's split as float32 arrays."""

    env: str
    split: str
    phi: np.ndarray
    v: np.ndarray
    y: np.ndarray

    @property
    def x(self) -> np.ndarray:
        return np.concatenate([self.phi, self.v], axis=1)

    def __len__(self) -> int:
        return len(self.y)


def train_columns(card: Dataset, v_columns: Sequence[str] | None = None) -> dict[str, list[str]]:
    """The columns a model trains on: the card's phi and labels, and ``v_columns`` (default: the
    card's) picked from the card's velocity columns; a column the card lacks is refused."""
    v = list(card.v_columns if v_columns is None else v_columns)
    missing = [c for c in v if c not in card.v_columns]
    if missing:
        raise DatasetError(f"{card.card_path}: no velocity column(s) {', '.join(missing)} "
                           f"(the dataset has {', '.join(card.v_columns)})")
    return {"phi_columns": card.phi_columns, "v_columns": v, "label_columns": card.label_columns}


#: Columns that identify a state: its rows (one per snapshot) share them.
STATE_KEY = ["bag_id", "segment", "stamp"]
#: The next state is at most this many times the bag's median state period later.
NEXT_STATE_MAX_GAP = 1.5


def load_training_split(data_dir: str | Path, env: str, split: str, card: Dataset | None = None,
                        v_columns: Sequence[str] | None = None, label_timing: str = "same"
                        ) -> Split:
    """Load ``env``/``split`` as float32 (phi, v, y); refuse unknown envs, empty splits, NaN.

    ``v_columns`` picks the velocity inputs (default: all of the card's). ``label_timing``
    ``next`` labels each row with the next state's xi (:func:`next_state_labels`); rows whose
    state has no next state in the environment are dropped."""
    ds = card or open_dataset(data_dir)
    return read_training_split(data_dir, env, split, ds, train_columns(ds, v_columns),
                               label_timing)


def read_training_split(data_dir: str | Path, env: str, split: str, card: Dataset,
                        columns: dict[str, list[str]], label_timing: str = "same") -> Split:
    """:func:`load_training_split` with the columns already picked (:func:`train_columns`):
    what a stage uses, picking its columns once for all the splits it reads."""
    phi_c, v_c, y_c = columns["phi_columns"], columns["v_columns"], columns["label_columns"]
    names = phi_c + v_c + y_c
    where = str(partition_dir(data_dir, env, split))
    if label_timing == "same":
        table = load_split_table(card, env, split, names)
        arrays = _float_columns(table, names)
    elif label_timing == "next":
        table = load_split_table(card, env, split, names + STATE_KEY)
        arrays = _float_columns(table, phi_c + v_c)
        nxt = next_state_labels(card, env, table, y_c)
        keep = np.isfinite(nxt).all(1)
        arrays = {c: a[keep] for c, a in arrays.items()}
        arrays.update({c: nxt[keep, i] for i, c in enumerate(y_c)})
    else:
        raise ConfigError(f"label timing {label_timing!r}: expected same or next")
    for c, a in arrays.items():
        if not np.isfinite(a).all():
            raise DatasetError(f"{where}: column {c!r} has {int((~np.isfinite(a)).sum())} "
                               "NaN/inf value(s)")
    if len(arrays[y_c[0]]) == 0:
        raise DatasetError(f"{where}: empty split (0 rows) of environment {env}"
                           + (" with a next state" if label_timing == "next" else ""))

    def stack(names: list[str]) -> np.ndarray:
        return np.stack([arrays[c] for c in names], axis=1).astype(np.float32)

    return Split(env, split, stack(phi_c), stack(v_c), stack(y_c))


def _float_columns(table: pa.Table, names: list[str]) -> dict[str, np.ndarray]:
    return {c: table.column(c).to_numpy(zero_copy_only=False).astype(np.float32) for c in names}


def _state_keys(table: pa.Table, bags: np.ndarray) -> np.ndarray:
    """(bag index, segment, stamp) per row as an (n, 3) int64 array."""
    bag = np.searchsorted(bags, np.asarray(table.column("bag_id").to_pylist(), dtype=object)
                          .astype(str))
    return np.stack([bag, table.column("segment").to_numpy().astype(np.int64),
                     table.column("stamp").to_numpy().astype(np.int64)], axis=1)


def next_state_labels(card: Dataset, env: str, table: pa.Table, labels: list[str]
                      ) -> np.ndarray:
    """The next state's labels for every row of ``table`` (NaN where there is none).

    States are the distinct (bag, segment, stamp) of the environment's rows over every split
    (the next state of a training row may sit in another split: only its label is read, never
    its features). The next state is the following stamp of the same bag and segment, when it
    is at most :data:`NEXT_STATE_MAX_GAP` x the bag's median state period later (a state whose
    every sample was dropped leaves a gap, and then there is no next state)."""
    parts = [load_split_table(card, env, s, STATE_KEY + labels) for s in SPLITS]
    every = pa.concat_tables(parts)
    bags = np.unique(np.asarray(every.column("bag_id").to_pylist(), dtype=object).astype(str))
    keys = _state_keys(every, bags)
    y = np.stack([every.column(c).to_numpy(zero_copy_only=False).astype(np.float64)
                  for c in labels], axis=1)
    uniq, first = np.unique(keys, axis=0, return_index=True)  # sorted by bag, segment, stamp
    y_state = y[first]
    same = (uniq[1:, 0] == uniq[:-1, 0]) & (uniq[1:, 1] == uniq[:-1, 1])
    gap = np.diff(uniq[:, 2])
    ok = same.copy()
    for b in np.unique(uniq[:, 0]):
        in_bag = same & (uniq[:-1, 0] == b)
        if in_bag.any():
            period = float(np.median(gap[in_bag]))
            ok[in_bag] &= gap[in_bag] <= NEXT_STATE_MAX_GAP * period
    nxt = np.full_like(y_state, np.nan)
    nxt[:-1][ok] = y_state[1:][ok]
    # every row's state is among the env's (lexicographically sorted) states
    return nxt[_lex_search(uniq, _state_keys(table, bags))]


def _lex_search(sorted_keys: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Positions of ``rows`` in lexicographically sorted (n, 3) ``sorted_keys``."""
    view = np.ascontiguousarray(sorted_keys).view([("", np.int64)] * 3).ravel()
    q = np.ascontiguousarray(rows).view([("", np.int64)] * 3).ravel()
    return np.searchsorted(view, q)


def load_samples(path: str | Path, phi_columns: list[str], v_columns: list[str]) -> pa.Table:
    """A samples Parquet for ``predict``; checks its columns and NaN in them."""
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{p}: no such samples file")
    try:
        table = pq.read_table(p)
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(f"{p}: cannot read Parquet: {err}") from err
    missing = [c for c in phi_columns + v_columns if c not in table.column_names]
    if missing:
        raise DatasetError(f"{p}: missing column(s) {', '.join(missing)} "
                           "(the checkpoint was trained on them)")
    for c in phi_columns + v_columns:
        a = table.column(c).to_numpy(zero_copy_only=False).astype(np.float64)
        if not np.isfinite(a).all():
            raise DatasetError(f"{p}: column {c!r} has NaN/inf value(s)")
    return table


def env_fingerprint(data_dir: str | Path, env: str) -> str:
    """sha256 (16 hex) over the names and bytes of the environment's Parquet files."""
    h = hashlib.sha256()
    root = Path(data_dir) / f"env={env}"
    for f in sorted(root.rglob("*.parquet")):
        h.update(str(f.relative_to(root)).encode())
        h.update(checked.read_bytes(f, "a Parquet part", DatasetError, root=data_dir))
    return h.hexdigest()[:16]


#: Bins per v column of the seen-velocity histogram (``recall.velocity_sampling: seen``).
SEEN_BINS = 16


def seen_velocities(v_train: np.ndarray, limits: dict[str, Any],
                    bins: int = SEEN_BINS) -> dict[str, Any]:
    """The histogram of the velocities driven so far, for the ``seen`` recall sampler:
    ``limits["seen"]`` (the environments before this one, if any) with ``v_train`` (raw units,
    this environment's training rows) folded in at an equal share per environment.

    Each v column is cut into ``bins`` equal bins over its limits (values outside are clipped
    into the edge bins); only occupied cells are kept, as ``cells`` (K, n_v) bin indices and
    ``mass`` (K,) summing to 1. A fixed-size summary of where the robot drove, not its data:
    at most ``bins ** n_v`` numbers whatever the number of rows."""
    low, high = np.asarray(limits["low"], np.float64), np.asarray(limits["high"], np.float64)
    v = np.asarray(v_train, np.float64)
    if v.ndim != 2 or v.shape[1] != len(low) or not len(v):
        raise DatasetError(f"seen velocities: expected (n > 0, {len(low)}) rows, got {v.shape}")
    width = np.where(high > low, high - low, 1.0)
    idx = np.clip(np.floor((v - low) / width * bins), 0, bins - 1).astype(np.int64)
    cells, counts = np.unique(idx, axis=0, return_counts=True)
    mass = counts / counts.sum()
    prev = limits.get("seen")
    envs = 1
    if prev is not None:
        if int(prev["bins"]) != bins:
            raise DatasetError(f"seen velocities: {prev['bins']} bins carried, {bins} asked")
        envs = int(prev["envs"]) + 1
        keys = {tuple(c): w * (envs - 1) / envs for c, w in zip(prev["cells"], prev["mass"],
                                                                  strict=True)}
        for c, w in zip(map(tuple, cells.tolist()), mass.tolist(), strict=True):
            keys[c] = keys.get(c, 0.0) + w / envs
        ordered = sorted(keys)
        cells = np.asarray(ordered, np.int64).reshape(-1, len(low))
        mass = np.asarray([keys[c] for c in ordered])
        mass = mass / mass.sum()
    return {"bins": bins, "envs": envs, "cells": cells.tolist(), "mass": mass.tolist()}


#: The command column each measured velocity column follows.
COMMAND_OF = {"vx": "v_cmd", "wz": "w_cmd"}
#: Quantiles of measured / command over d1 that bound the recall sampler's traction ratio.
RATIO_QUANTILES = (0.01, 0.99)


def velocity_limits(card: Dataset, v_train: np.ndarray, v_columns: Sequence[str] | None = None
                    ) -> dict[str, Any]:
    """What the recall sampler needs, in raw units: per v column (low, high), where they came
    from, and for a measured column beside its command column (vx with v_cmd, wz with w_cmd) the
    range of the traction ratio measured / command on d1 (``ratios``: name -> [command, lo, hi]).

    Forward-speed columns (vx, v_cmd) take robot.v_limits, yaw-rate columns (wz, w_cmd)
    robot.w_limits (:data:`ctl_data.layout.STATE_INPUT_LIMITS`), from the dataset's
    _pipeline.yaml; without one, or for a column of neither kind, the training data's min/max is
    used and the source says so. The ratio range is the :data:`RATIO_QUANTILES` of measured /
    command over the rows whose command is at least 10% of its limit."""
    names = list(card.v_columns if v_columns is None else v_columns)
    low, high = v_train.min(0).astype(np.float32), v_train.max(0).astype(np.float32)
    pipe_path = card.pipeline_path
    if not pipe_path.exists():
        source = f"data min/max of d1 (no {PIPELINE_FILE} in the dataset)"
    else:
        try:
            robot = load_pipeline(pipe_path).robot
        except ConfigError as err:
            raise DatasetError(f"{pipe_path}: {err}") from err
        used = []
        for i, name in enumerate(names):
            which = STATE_INPUT_LIMITS.get(name)
            if which is not None:
                low[i], high[i] = getattr(robot, which)
            used.append(f"{name}={which or 'data min/max'}")
        source = f"{pipe_path} robot limits ({', '.join(used)})"
    ratios: dict[str, list[Any]] = {}
    for i, name in enumerate(names):
        cmd = COMMAND_OF.get(name)
        if cmd is None or cmd not in names:
            continue
        j = names.index(cmd)
        c = v_train[:, j].astype(np.float64)
        big = np.abs(c) >= 0.1 * max(abs(float(low[j])), abs(float(high[j])), 1e-9)
        r = v_train[big, i] / c[big] if big.any() else np.ones(1)
        lo, hi = np.quantile(r, RATIO_QUANTILES)
        ratios[name] = [cmd, float(lo), float(hi)]
    return {"low": low.tolist(), "high": high.tolist(), "source": source, "ratios": ratios}
