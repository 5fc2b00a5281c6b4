"""Seeded synthetic datasets for the trainer's tests and benchmarks, in the real format.

Each environment draws wheel features around its own centre and its own traction law (the same
features mean different traction elsewhere: what continual learning has to cope with). The rows
are written by :func:`ctl_data.datasets.write.write_dataset`, the writer of ``build-dataset``:
schema ``samples``, Hive partitions, ``_card.json`` and ``_pipeline.yaml``, so
:func:`ctl_data.datasets.open_dataset` reads them with every check.

The drawn numbers depend on the seed only; the columns the generator does not draw (pose, stamps,
wheel contact points) are filled from the row index and the robot's wheel offsets, and the label
variances with the environment's noise variance.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ctl_data.config import PipelineConfig
from ctl_data.datasets.write import card_header, write_dataset
from ctl_data.layout import LABEL_COLUMNS, SPLITS, VARIANCE_COLUMNS, WHEELS, phi_columns
from ctl_data.pipeline_file import load_pipeline

LAYERS = ["geo_trav", "feat_0", "feat_1", "feat_2"]
#: The state inputs, named as contacts.state_inputs names them.
V_COLUMNS = ["vx", "wz", "v_cmd", "w_cmd"]
STEP_NS = 100_000_000  # rows are 0.1 s apart, as the traction filter's clock at 10 Hz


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
    cols["vx"] = np.clip(v_cmd * rng.uniform(0.5, 1.1, n) + 0.03 * rng.standard_normal(n),
                         0.0, None)
    cols["wz"] = w_cmd * rng.uniform(0.3, 1.0, n) + 0.02 * rng.standard_normal(n)
    cols["v_cmd"], cols["w_cmd"] = v_cmd, w_cmd
    cols["xi_x"], cols["xi_z"] = xi_x, xi_z
    return {k: v.astype(np.float32) for k, v in cols.items()}


def _samples_hash(cfg: PipelineConfig) -> str:
    """The provenance hash extraction stamps into samples rows made with ``cfg`` and every
    stage (the contacts product's, see :mod:`ctl_data.extract.cache`)."""
    from ctl_data.extract.cache import product_hashes
    from ctl_data.extract.products import PRODUCTS, STAGES

    return product_hashes({p.name: p.view(cfg, set(STAGES)) for p in PRODUCTS})["contacts"]


def _rows(cols: dict[str, np.ndarray], idx: np.ndarray, bag_id: str, noise: float,
          cfg: PipelineConfig, phi_cols: list[str]) -> pa.Table:
    """Samples rows ``idx`` with the schema's fixed columns filled (robot at rest at the origin:
    the wheel contact points are the wheel offsets)."""
    k = len(idx)
    stamp = idx.astype(np.int64) * STEP_NS
    fixed: dict[str, Any] = {
        "bag_id": pa.array([bag_id] * k, pa.string()), "stamp": stamp, "snapshot_stamp": stamp,
        "segment": np.zeros(k, np.int32), "x": np.zeros(k), "y": np.zeros(k),
        "yaw": np.zeros(k),
    }
    for w, (ox, oy) in zip(WHEELS, cfg.robot.wheel_offsets, strict=True):
        fixed[f"wheel_{w}_x"], fixed[f"wheel_{w}_y"] = np.full(k, ox), np.full(k, oy)
    drawn = {c: cols[c][idx] for c in phi_cols + V_COLUMNS + LABEL_COLUMNS}
    variances = {c: np.full(k, noise ** 2) for c in VARIANCE_COLUMNS}
    flags = {"observable_x": np.ones(k, bool), "observable_z": np.ones(k, bool),
             "views": np.ones(k, np.int32),
             "pipeline_hash": pa.array([_samples_hash(cfg)] * k, pa.string())}
    return pa.table({**fixed, **drawn, **variances, **flags})


def make_synthetic_dataset(out_dir: str | Path, envs: int = 5, n: int = 1000, seed: int = 0,
                           pipeline: bool = True) -> Path:
    """Write (replacing) a dataset of ``envs`` environments ``d1, d2, ...`` of ``n`` samples each
    (random 80/10/10 split), distinct feature distributions and traction laws, with the pipeline
    the shipped ``sim`` pipeline as its _pipeline.yaml unless ``pipeline=False``."""
    out = Path(out_dir)
    rng = np.random.default_rng(seed)
    cfg = load_pipeline("sim")
    v_lim, w_lim = cfg.robot.v_limits, cfg.robot.w_limits
    phi_cols = phi_columns(LAYERS)
    parts: dict[str, dict[str, pa.Table]] = {}
    card_envs: dict[str, Any] = {}
    for e in range(envs):
        name = f"d{e + 1}"
        law: dict[str, Any] = {
            "centre": rng.uniform(-2.0, 2.0, 3), "spread": rng.uniform(0.4, 0.8),
            "geo_mean": rng.uniform(0.3, 0.9), "base_x": rng.uniform(0.5, 1.0),
            "a_x": rng.uniform(-0.6, 0.6), "w_x": rng.normal(0, 1.5, 3),
            "amp_x": rng.uniform(0.1, 0.4), "speed_x": rng.uniform(-0.2, 0.3),
            "base_z": rng.uniform(0.3, 0.9), "a_z": rng.uniform(-0.6, 0.6),
            "w_z": rng.normal(0, 1.5, 3), "amp_z": rng.uniform(0.1, 0.4),
            "turn_z": rng.uniform(-0.3, 0.5), "noise": rng.uniform(0.02, 0.08)}
        cols = _env_samples(rng, law, n, v_lim, w_lim)
        order = rng.permutation(n)
        cuts = dict(zip(SPLITS, (order[: int(0.8 * n)], order[int(0.8 * n): int(0.9 * n)],
                                 order[int(0.9 * n):]), strict=True))
        parts[name] = {s: _rows(cols, idx, f"synthetic-{name}", float(law["noise"]), cfg,
                                phi_cols) for s, idx in cuts.items()}
        counts = {s: len(idx) for s, idx in cuts.items()}
        card_envs[name] = {"samples": counts, "samples_total": n, "synthetic": True}
    card = {**card_header(out.name, cfg, pipeline_file=pipeline), "synthetic": True, "seed": seed,
            "phi_columns": phi_cols, "v_columns": V_COLUMNS, "label_columns": LABEL_COLUMNS,
            "variance_columns": VARIANCE_COLUMNS, "layers": LAYERS, "wheels": list(WHEELS),
            "envs": card_envs}
    return write_dataset(out, parts, card, cfg, phi_cols, V_COLUMNS, pipeline_file=pipeline)
