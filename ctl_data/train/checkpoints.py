"""Per-stage checkpoints: safetensors weights + ``meta.json``, never pickle.

Layout ``runs/ID/METHOD/seed-S/stage-I-NAME/``:
- ``traversability.safetensors``: the ensemble T^i (batched weights, leading member axis);
- ``recall.safetensors``: the recall CVAE R^i (methods that use one: proposed, ngr);
- ``memory.safetensors``: data a method keeps between stages (cm: past training data; imost:
  its cluster buffer), counted in ``memory_bytes``;
- ``recall_samples.safetensors``: a few recalled phi for the report's PCA (not memory);
- ``meta.json``: config, normalisation, columns, dataset fingerprints, parent, losses, epochs,
  memory bytes, test NLLs. Written last and atomically: a stage is finished iff it exists.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from ctl_data import atomic
from ctl_data.errors import CheckpointError
from ctl_data.train.config import TrainConfig, train_config_from_dict
from ctl_data.train.ensemble import Normaliser, VectorEnsemble
from ctl_data.train.recall import RecallCVAE
from ctl_data.versions import FORMATS, check_format

META_VERSION = FORMATS["checkpoint"].current
T_FILE, R_FILE, MEM_FILE = "traversability.safetensors", "recall.safetensors", "memory.safetensors"
SAMPLES_FILE = "recall_samples.safetensors"


def stage_dir(run_dir: Path, method: str, seed: int, index: int, env: str) -> Path:
    return run_dir / method / f"seed-{seed}" / f"stage-{index}-{env}"


def write_run_json(path: Path, obj: Any) -> None:
    """A run or checkpoint JSON (meta.json, config.json, metrics.json): keys in insertion order,
    no final newline, as these files have always been written."""
    atomic.atomic_write_json(path, obj, sort_keys=False, final_newline=False)


def save_tensors(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    with atomic.atomic_path(path) as tmp:
        save_file({k: v.detach().contiguous().clone() for k, v in tensors.items()}, str(tmp))


def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    """Load a safetensors file; any failure is a CheckpointError naming the file."""
    if not path.exists():
        raise CheckpointError(f"{path}: missing checkpoint file")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        raise CheckpointError(f"{path}: corrupt or unreadable safetensors file: {err}") from err


def read_meta(folder: Path) -> dict[str, Any]:
    path = folder / "meta.json"
    if not path.exists():
        raise CheckpointError(f"{folder}: not a finished stage checkpoint (no meta.json)")
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{path}: cannot read: {err}") from err
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path}: not a stage checkpoint's meta.json")
    check_format("checkpoint", meta.get("meta_version", 0), str(path))
    return meta


def build_ensemble(cfg: TrainConfig, in_dim: int, out_dim: int) -> VectorEnsemble:
    e = cfg.ensemble
    return VectorEnsemble(in_dim, out_dim, e.hidden, e.members, e.negative_slope, e.min_variance)


def build_recall(cfg: TrainConfig, phi_dim: int, v_dim: int) -> RecallCVAE:
    r = cfg.recall
    return RecallCVAE(phi_dim, v_dim, r.hidden, r.latent, r.negative_slope)


def _load_state(module: torch.nn.Module, path: Path) -> None:
    state = load_tensors(path)
    try:
        module.load_state_dict(state)
    except RuntimeError as err:
        raise CheckpointError(f"{path}: weights do not fit the configured architecture: "
                              f"{str(err).splitlines()[0]}") from err


@dataclass
class StageCheckpoint:
    """A finished stage loaded back: models, normaliser, kept memory and its meta."""

    folder: Path
    meta: dict[str, Any]
    config: TrainConfig
    norm: Normaliser
    ensemble: VectorEnsemble
    recall: RecallCVAE | None
    memory: dict[str, torch.Tensor]

    @property
    def columns(self) -> dict[str, list[str]]:
        return dict(self.meta["columns"])


def load_stage(folder: str | Path) -> StageCheckpoint:
    folder = Path(folder)
    meta = read_meta(folder)
    try:
        cfg = train_config_from_dict(meta["config"], source=str(folder / "meta.json"))
        norm = Normaliser.from_dict(meta["normalisation"])
        cols = meta["columns"]
        phi_dim, v_dim = len(cols["phi_columns"]), len(cols["v_columns"])
        out_dim = len(cols["label_columns"])
    except KeyError as err:
        raise CheckpointError(f"{folder / 'meta.json'}: missing key {err}") from err
    ens = build_ensemble(cfg, phi_dim + v_dim, out_dim)
    _load_state(ens, folder / T_FILE)
    rec = None
    if meta.get("has_recall"):
        rec = build_recall(cfg, phi_dim, v_dim)
        _load_state(rec, folder / R_FILE)
    memory = load_tensors(folder / MEM_FILE) if meta.get("has_memory") else {}
    return StageCheckpoint(folder, meta, cfg, norm, ens, rec, memory)


def save_stage(folder: Path, meta: dict[str, Any], ensemble: VectorEnsemble,
               recall: RecallCVAE | None, memory: dict[str, torch.Tensor],
               recall_samples: torch.Tensor | None) -> None:
    """Write all tensors first, meta.json last (atomic): the stage then counts as finished."""
    folder.mkdir(parents=True, exist_ok=True)
    save_tensors(folder / T_FILE, ensemble.state_dict())
    if recall is not None:
        save_tensors(folder / R_FILE, recall.state_dict())
    if memory:
        save_tensors(folder / MEM_FILE, memory)
    if recall_samples is not None and len(recall_samples):
        save_tensors(folder / SAMPLES_FILE, {"phi": recall_samples})
    meta = {"meta_version": META_VERSION, **meta, "has_recall": recall is not None,
            "has_memory": bool(memory)}
    write_run_json(folder / "meta.json", meta)


def lineage(folder: Path) -> list[dict[str, Any]]:
    """Metas of this stage and its ancestors (oldest first), following ``parent`` while the
    parent folders still exist."""
    chain = []
    cur: Path | None = folder
    while cur is not None and (cur / "meta.json").exists():
        meta = read_meta(cur)
        chain.append(meta)
        cur = Path(meta["parent"]) if meta.get("parent") else None
    return chain[::-1]
