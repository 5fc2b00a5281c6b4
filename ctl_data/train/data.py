"""The trainer's view of a dataset: float32 (phi, v, y) arrays of one environment's split.

Datasets are opened and read only through :mod:`ctl_data.datasets` (card and schema-version
checks there); this module turns a split into arrays, refusing NaN and empty splits, and adds what
the trainer records: the environment's fingerprint and the velocity limits of the recall sampler.
Synthetic datasets for tests and benchmarks: :mod:`ctl_data.datasets.synthetic`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ctl_data.config import load_pipeline
from ctl_data.datasets.read import Dataset, open_dataset
from ctl_data.datasets.read import load_split as load_split_table
from ctl_data.errors import ConfigError, DatasetError
from ctl_data.layout import PIPELINE_FILE, STATE_INPUT_LIMITS, partition_dir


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


def load_split(data_dir: str | Path, env: str, split: str, card: Dataset | None = None) -> Split:
    """Load ``env``/``split`` as float32 (phi, v, y); refuse unknown envs, empty splits, NaN."""
    ds = card or open_dataset(data_dir)
    cols = ds.phi_columns + ds.v_columns + ds.label_columns
    table = load_split_table(ds, env, split, cols)
    where = str(partition_dir(data_dir, env, split))
    arrays = {c: table.column(c).to_numpy(zero_copy_only=False).astype(np.float32)
              for c in cols}
    for c, a in arrays.items():
        if not np.isfinite(a).all():
            raise DatasetError(f"{where}: column {c!r} has {int((~np.isfinite(a)).sum())} "
                               "NaN/inf value(s)")
    if table.num_rows == 0:
        raise DatasetError(f"{where}: empty split (0 rows) of environment {env}")

    def stack(names: list[str]) -> np.ndarray:
        return np.stack([arrays[c] for c in names], axis=1).astype(np.float32)

    return Split(env, split, stack(ds.phi_columns), stack(ds.v_columns),
                 stack(ds.label_columns))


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
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def velocity_limits(card: Dataset, v_train: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
    """Per v column (low, high) in raw units, and where they came from.

    Forward-speed columns (vx, v_cmd) take robot.v_limits, yaw-rate columns (wz, w_cmd)
    robot.w_limits (:data:`ctl_data.layout.STATE_INPUT_LIMITS`), from the dataset's
    _pipeline.yaml; without one, or for a column of neither kind, the training data's min/max is
    used and the source says so."""
    low, high = v_train.min(0).astype(np.float32), v_train.max(0).astype(np.float32)
    pipe_path = card.pipeline_path
    if not pipe_path.exists():
        return low, high, f"data min/max of d1 (no {PIPELINE_FILE} in the dataset)"
    try:
        robot = load_pipeline(pipe_path).robot
    except ConfigError as err:
        raise DatasetError(f"{pipe_path}: {err}") from err
    used = []
    for i, name in enumerate(card.v_columns):
        which = STATE_INPUT_LIMITS.get(name)
        if which is not None:
            low[i], high[i] = getattr(robot, which)
        used.append(f"{name}={which or 'data min/max'}")
    return low, high, f"{pipe_path} robot limits ({', '.join(used)})"
