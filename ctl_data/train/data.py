"""Reading datasets for training, and a seeded generator of small synthetic ones for tests.

A dataset folder holds Hive-partitioned Parquet ``env=<name>/split=<train|val|test>/*.parquet``,
a ``_card.json`` (keys ``phi_columns``, ``v_columns``, ``label_columns`` and ``envs``: a dict
keyed by environment name) and usually the ``_pipeline.yaml`` it was built with (robot velocity
limits). The names come from :mod:`ctl_data.datasets.read` (``CARD_FILE``, ``PIPELINE_FILE``).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from ctl_data.config import REPO_ROOT, PipelineConfig, load_pipeline
from ctl_data.datasets.read import CARD_FILE, PIPELINE_FILE
from ctl_data.errors import ConfigError, DatasetError

SPLITS = ("train", "val", "test")


@dataclass
class Card:
    """What the trainer needs from ``card.json``."""

    path: Path
    phi_columns: list[str]
    v_columns: list[str]
    label_columns: list[str]
    envs: dict[str, Any]

    @property
    def columns(self) -> dict[str, list[str]]:
        return {"phi_columns": self.phi_columns, "v_columns": self.v_columns,
                "label_columns": self.label_columns}

    def check_envs(self, names: list[str]) -> None:
        missing = [n for n in names if n not in self.envs]
        if missing:
            raise DatasetError(f"{self.path}: environment(s) {', '.join(missing)} not in the "
                               f"card (it has: {', '.join(self.envs) or 'none'})")


def load_card(data_dir: str | Path) -> Card:
    path = Path(data_dir) / CARD_FILE
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError as err:
        raise DatasetError(f"{path}: no dataset card (is {data_dir} a dataset folder?)") from err
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(f"{path}: cannot read the dataset card: {err}") from err
    for key in ("phi_columns", "v_columns", "label_columns", "envs"):
        if key not in raw:
            raise DatasetError(f"{path}: card has no key {key!r}")
    if not isinstance(raw["envs"], dict):
        raise DatasetError(f"{path}: card key 'envs' must be a dict keyed by environment name")
    return Card(path, list(raw["phi_columns"]), list(raw["v_columns"]),
                list(raw["label_columns"]), dict(raw["envs"]))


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


def _read_columns(files: list[Path], columns: list[str], where: str) -> dict[str, np.ndarray]:
    try:
        ds = pads.dataset([str(f) for f in files], format="parquet")
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(f"{where}: cannot read Parquet: {err}") from err
    missing = [c for c in columns if c not in ds.schema.names]
    if missing:
        raise DatasetError(f"{where}: missing column(s) {', '.join(missing)}")
    table = ds.to_table(columns=columns)
    return {c: table.column(c).to_numpy(zero_copy_only=False).astype(np.float32)
            for c in columns}


def load_split(data_dir: str | Path, env: str, split: str, card: Card | None = None) -> Split:
    """Load ``env``/``split`` as float32 (phi, v, y); refuse unknown envs, empty splits, NaN."""
    card = card or load_card(data_dir)
    card.check_envs([env])
    folder = Path(data_dir) / f"env={env}" / f"split={split}"
    files = sorted(folder.glob("*.parquet")) if folder.is_dir() else []
    where = str(folder)
    if not files:
        raise DatasetError(f"{where}: empty split (no Parquet files) of environment {env}")
    cols = card.phi_columns + card.v_columns + card.label_columns
    arrays = _read_columns(files, cols, where)
    for c, a in arrays.items():
        if not np.isfinite(a).all():
            raise DatasetError(f"{where}: column {c!r} has {int((~np.isfinite(a)).sum())} "
                               "NaN/inf value(s)")
    n = len(arrays[cols[0]])
    if n == 0:
        raise DatasetError(f"{where}: empty split (0 rows) of environment {env}")

    def stack(names: list[str]) -> np.ndarray:
        return np.stack([arrays[c] for c in names], axis=1).astype(np.float32)

    return Split(env, split, stack(card.phi_columns), stack(card.v_columns),
                 stack(card.label_columns))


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


def velocity_limits(data_dir: str | Path, card: Card, v_train: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, str]:
    """Per v column (low, high) in raw units, and where they came from.

    Forward-speed columns (vx, v_cmd) take robot.v_limits, yaw-rate columns (wz, w_cmd)
    robot.w_limits, from the dataset's _pipeline.yaml; without one, or for a column of neither
    kind, the training data's min/max is used and the source says so."""
    low, high = v_train.min(0).astype(np.float32), v_train.max(0).astype(np.float32)
    pipe_path = Path(data_dir) / PIPELINE_FILE
    if not pipe_path.exists():
        return low, high, f"data min/max of d1 (no {PIPELINE_FILE} in the dataset)"
    try:
        robot = load_pipeline(pipe_path).robot
    except ConfigError as err:
        raise DatasetError(f"{pipe_path}: {err}") from err
    used = []
    for i, name in enumerate(card.v_columns):
        key = name.lower().removeprefix("v_")
        if key in ("vx", "cmd", "v_cmd", "vcmd"):
            low[i], high[i] = robot.v_limits
            used.append(f"{name}=v_limits")
        elif key in ("wz", "w_cmd", "wcmd"):
            low[i], high[i] = robot.w_limits
            used.append(f"{name}=w_limits")
        else:
            used.append(f"{name}=data min/max")
    return low, high, f"{pipe_path} robot limits ({', '.join(used)})"


# ---------------------------------------------------------------- synthetic datasets

WHEELS = ("fl", "fr", "rl", "rr")
LAYERS = ("geo_trav", "feat_0", "feat_1", "feat_2")
V_COLUMNS = ["v_vx", "v_wz", "v_cmd", "v_w_cmd"]
LABEL_COLUMNS = ["xi_x", "xi_z"]


def _env_samples(rng: np.random.Generator, law: dict[str, Any], n: int,
                 v_lim: tuple[float, float], w_lim: tuple[float, float]) -> dict[str, np.ndarray]:
    # terrain: a per-sample patch latent near the environment's centre, wheels jittered around it
    patch = law["centre"] + law["spread"] * rng.standard_normal((n, 3))
    geo = np.clip(law["geo_mean"] + 0.15 * rng.standard_normal(n), 0.0, 1.0)
    cols: dict[str, np.ndarray] = {}
    for w in WHEELS:
        cols[f"phi_{w}_geo_trav"] = np.clip(geo + 0.05 * rng.standard_normal(n), 0.0, 1.0)
        for j in range(3):
            cols[f"phi_{w}_feat_{j}"] = patch[:, j] + 0.1 * rng.standard_normal(n)
    v_cmd = rng.uniform(*v_lim, n)
    w_cmd = rng.uniform(*w_lim, n)
    lat = np.mean([[cols[f"phi_{w}_feat_{j}"] for j in range(3)] for w in WHEELS], axis=0).T
    g = np.mean([cols[f"phi_{w}_geo_trav"] for w in WHEELS], axis=0)
    # environment-specific traction law: the same features mean different traction elsewhere
    xi_x = (law["base_x"] + law["a_x"] * (g - 0.5) + np.tanh(lat @ law["w_x"])
            * law["amp_x"] - law["speed_x"] * v_cmd)
    xi_z = (law["base_z"] + law["a_z"] * (g - 0.5) + np.tanh(lat @ law["w_z"])
            * law["amp_z"] - law["turn_z"] * np.abs(w_cmd))
    xi_x = xi_x + law["noise"] * rng.standard_normal(n)
    xi_z = xi_z + law["noise"] * rng.standard_normal(n)
    # the velocity state is the previous step's motion (not xi * cmd of this step: no label leak)
    cols["v_vx"] = np.clip(v_cmd * rng.uniform(0.5, 1.1, n) + 0.03 * rng.standard_normal(n),
                           0.0, None)
    cols["v_wz"] = w_cmd * rng.uniform(0.3, 1.0, n) + 0.02 * rng.standard_normal(n)
    cols["v_cmd"], cols["v_w_cmd"] = v_cmd, w_cmd
    cols["xi_x"], cols["xi_z"] = xi_x, xi_z
    return {k: v.astype(np.float32) for k, v in cols.items()}


def make_synthetic_dataset(out_dir: str | Path, envs: int = 5, n: int = 1000, seed: int = 0,
                           pipeline: bool = True) -> Path:
    """Write a dataset with the trainer's layout: ``envs`` environments of ``n`` samples each
    (80/10/10 split), distinct feature distributions and traction laws, _card.json and (unless
    ``pipeline=False``) _pipeline.yaml copied from pipelines/sim.yaml or the defaults."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    sim = REPO_ROOT / "pipelines" / "sim.yaml"
    cfg = load_pipeline(sim) if sim.exists() else PipelineConfig()
    v_lim, w_lim = cfg.robot.v_limits, cfg.robot.w_limits
    phi_cols = [f"phi_{w}_{layer}" for w in WHEELS for layer in LAYERS]
    card_envs: dict[str, Any] = {}
    for e in range(envs):
        name = f"d{e + 1}"
        law = {"centre": rng.uniform(-2.0, 2.0, 3), "spread": rng.uniform(0.4, 0.8),
               "geo_mean": rng.uniform(0.3, 0.9), "base_x": rng.uniform(0.5, 1.0),
               "a_x": rng.uniform(-0.6, 0.6), "w_x": rng.normal(0, 1.5, 3),
               "amp_x": rng.uniform(0.1, 0.4), "speed_x": rng.uniform(-0.2, 0.3),
               "base_z": rng.uniform(0.3, 0.9), "a_z": rng.uniform(-0.6, 0.6),
               "w_z": rng.normal(0, 1.5, 3), "amp_z": rng.uniform(0.1, 0.4),
               "turn_z": rng.uniform(-0.3, 0.5), "noise": rng.uniform(0.02, 0.08)}
        cols = _env_samples(rng, law, n, v_lim, w_lim)
        order = rng.permutation(n)
        cuts = {"train": order[: int(0.8 * n)], "val": order[int(0.8 * n): int(0.9 * n)],
                "test": order[int(0.9 * n):]}
        counts = {}
        for split, idx in cuts.items():
            folder = out / f"env={name}" / f"split={split}"
            folder.mkdir(parents=True, exist_ok=True)
            table = pa.table({c: cols[c][idx] for c in phi_cols + V_COLUMNS + LABEL_COLUMNS})
            pq.write_table(table, folder / "part-0.parquet")
            counts[split] = int(len(idx))
        card_envs[name] = {"samples": counts, "synthetic": True}
    card = {"name": "synthetic", "seed": seed, "phi_columns": phi_cols, "v_columns": V_COLUMNS,
            "label_columns": LABEL_COLUMNS, "envs": card_envs}
    tmp = out / f"{CARD_FILE}.tmp"
    tmp.write_text(json.dumps(card, indent=2))
    os.replace(tmp, out / CARD_FILE)
    if pipeline:
        (out / PIPELINE_FILE).write_text(sim.read_text() if sim.exists()
                                           else json.dumps(cfg.to_dict(), indent=2))
    return out
