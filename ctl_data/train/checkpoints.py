"""Per-stage checkpoints: safetensors weights + ``meta.json``, never pickle.

Layout ``runs/ID/METHOD/seed-S/stage-I-NAME/``:
- ``traversability.safetensors``: the ensemble T^i (batched weights, leading member axis);
- ``recall.safetensors``: the recall CVAE R^i (methods that use one: proposed, ngr);
- ``memory.safetensors``: data a method keeps between stages (cm: past training data; imost:
  its cluster buffer), counted in ``memory_bytes``;
- ``recall_samples.safetensors``: a few recalled phi for the report's PCA (not memory);
- ``meta.json``: config, normalisation, columns, dataset fingerprints, parent, the environments
  seen (``envs_seen``), losses, epochs, memory bytes, test NLLs, and ``files``: the sha256 of
  each tensor file above. Written last and atomically: a stage is finished iff it exists.

``parent`` names the stage before as a path relative to the stage's run folder
(``proposed/seed-0/stage-1-d1``; ``../ID/...`` for the stage a ``--from`` run continued), so a
runs folder moved or copied to another machine still chains (:func:`parent_folder`). Stages
written before named it by its absolute path; those are still read, and where that path is
gone, the same run/method/seed/stage beside this stage's run is taken.

Reading a stage checks it: ``meta.json`` against :class:`StageMeta` (one error naming the field
and what is wrong: types, a method this ctl does not know, normalisation vectors as long as the
columns), each tensor file against its sha256 before it is loaded, and a ``parent`` chain for
loops (:func:`lineage`).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import torch
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from ctl_data import atomic, checked
from ctl_data.atomic import file_sha256
from ctl_data.errors import CheckpointError, CtlError
from ctl_data.train.config import TrainConfig, train_config_from_dict
from ctl_data.train.ensemble import Normaliser, VectorEnsemble
from ctl_data.train.recall import RecallCVAE
from ctl_data.train.registry import method_names
from ctl_data.versions import FORMATS, check_format

META_VERSION = FORMATS["checkpoint"].current
T_FILE, R_FILE, MEM_FILE = "traversability.safetensors", "recall.safetensors", "memory.safetensors"
SAMPLES_FILE = "recall_samples.safetensors"
TENSOR_FILES = (T_FILE, R_FILE, MEM_FILE, SAMPLES_FILE)
#: What to do for a stage written before its folder had a manifest (meta.json not covered).
RETRAIN = "retrain it to have meta.json checked (ctl-train continual ...)"
RETRAIN_EDITED = "restore the file, or retrain the stage (ctl-train continual ...)"

Finite = Annotated[float, Field(allow_inf_nan=False)]
Sha256 = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]


class _Part(BaseModel):
    """A part of meta.json: strict types (no "1.0" for a number), other keys kept."""

    model_config = ConfigDict(strict=True, extra="allow")


class MetaColumns(_Part):
    phi_columns: list[str]
    v_columns: list[str]
    label_columns: list[str] = Field(min_length=1)


class MetaNormalisation(_Part):
    x_mean: list[Finite]
    x_std: list[Annotated[float, Field(gt=0, allow_inf_nan=False)]]
    y_mean: list[Finite]
    y_std: list[Annotated[float, Field(gt=0, allow_inf_nan=False)]]


class MetaSeen(_Part):
    """The seen-velocity histogram (:func:`ctl_data.train.data.seen_velocities`)."""

    bins: int = Field(ge=1)
    envs: int = Field(ge=1)
    cells: list[list[int]]
    mass: list[Finite]

    @model_validator(mode="after")
    def _consistent(self) -> MetaSeen:
        if len(self.cells) != len(self.mass) or not self.cells:
            raise ValueError(f"seen: {len(self.cells)} cells for {len(self.mass)} masses")
        if any(not 0 <= i < self.bins for c in self.cells for i in c):
            raise ValueError(f"seen: a cell index outside 0..{self.bins - 1}")
        if any(w < 0 for w in self.mass) or abs(sum(self.mass) - 1.0) > 1e-6:
            raise ValueError("seen: masses must be >= 0 and sum to 1")
        return self


class MetaLimits(_Part):
    low: list[Finite]
    high: list[Finite]
    seen: MetaSeen | None = None


class StageMeta(_Part):
    """The schema of a stage's ``meta.json`` (format 2).

    The keys the trainer reads back are checked; the others (losses, timings, ...) are kept as
    they are."""

    meta_version: int | str  # its value is checked by ctl_data.versions before this
    method: str
    seed: int = Field(ge=0)
    stage: int = Field(ge=1)
    env: str = Field(min_length=1)
    parent: str | None
    config: dict[str, Any]
    columns: MetaColumns
    normalisation: MetaNormalisation
    normalised_at: str
    velocity_limits: MetaLimits
    test_nll: dict[str, float | None]
    has_recall: bool
    has_memory: bool
    files: dict[str, Sha256] | None = None  # required: checked by read_meta with its message

    @field_validator("method")
    @classmethod
    def _known_method(cls, name: str) -> str:
        if name not in method_names():
            raise ValueError(f"unknown method {name!r} (this ctl knows: "
                             f"{', '.join(method_names())})")
        return name

    @model_validator(mode="after")
    def _consistent(self) -> StageMeta:
        c, n = self.columns, self.normalisation
        nx, ny = len(c.phi_columns) + len(c.v_columns), len(c.label_columns)
        for key, want in (("x_mean", nx), ("x_std", nx), ("y_mean", ny), ("y_std", ny)):
            got = len(getattr(n, key))
            if got != want:
                what = "phi + v columns" if key[0] == "x" else "label columns"
                raise ValueError(f"normalisation.{key} has {got} values, the checkpoint has "
                                 f"{want} {what}")
        nv = len(c.v_columns)
        for key in ("low", "high"):
            got = len(getattr(self.velocity_limits, key))
            if got != nv:
                raise ValueError(f"velocity_limits.{key} has {got} values for {nv} v columns")
        seen = self.velocity_limits.seen
        if seen is not None and any(len(c) != nv for c in seen.cells):
            raise ValueError(f"velocity_limits.seen: cells must have {nv} indices (v columns)")
        if self.files is not None:
            unknown = sorted(set(self.files) - set(TENSOR_FILES))
            if unknown:
                raise ValueError(f"files: unknown file {unknown[0]!r}")
            need = [T_FILE, *([R_FILE] if self.has_recall else []),
                    *([MEM_FILE] if self.has_memory else [])]
            missing = [f for f in need if f not in self.files]
            if missing:
                raise ValueError(f"files: no sha256 for {missing[0]}")
        return self


def _field_error(err: ValidationError) -> str:
    """The first problem of a ValidationError as ``key.path: message`` (one line)."""
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first["loc"])
    msg = str(first["msg"]).removeprefix("Value error, ")
    got = first.get("input")
    shown = "" if first["type"] in ("missing", "value_error") or isinstance(got, dict | list) \
        else f" (got {got!r})"
    more = f" (and {err.error_count() - 1} more problem(s))" if err.error_count() > 1 else ""
    return f"{loc + ': ' if loc else ''}{msg}{shown}{more}"


def read_run_json(path: Path, what: str, error: type[CtlError] = CheckpointError,
                  sha256: str | None = None) -> dict[str, Any]:
    """A run's JSON file (config.json, metrics.json, meta.json) as a dict, through the checked
    reader (:mod:`ctl_data.checked`: a regular file in its folder, size-limited, of the
    recorded ``sha256`` where given); missing, unreadable, not JSON, not UTF-8 or not an object
    is ``error`` naming the file and ``what`` it is."""
    data = checked.read_json(path, what, error, root=path.parent, sha256=sha256)
    if not isinstance(data, dict):
        raise error(f"{path}: not {what}: expected a JSON object, found "
                    f"{type(data).__name__}")
    return data


def stage_dir(run_dir: Path, method: str, seed: int, index: int, env: str) -> Path:
    return run_dir / method / f"seed-{seed}" / f"stage-{index}-{env}"


def write_run_json(path: Path, obj: Any) -> None:
    """A run or checkpoint JSON (meta.json, config.json, metrics.json): keys in insertion order,
    no final newline, as these files have always been written."""
    atomic.atomic_write_json(path, obj, sort_keys=False, final_newline=False)


def save_tensors(path: Path, tensors: dict[str, torch.Tensor]) -> str:
    """Write a safetensors file atomically; returns its sha256."""
    with atomic.atomic_path(path) as tmp:
        save_file({k: v.detach().contiguous().clone() for k, v in tensors.items()}, str(tmp))
        digest = file_sha256(tmp)
    return digest


def load_tensors(path: Path, sha256: str | None = None) -> dict[str, torch.Tensor]:
    """Load a safetensors file, first checking its bytes against ``sha256`` (where given);
    any failure is a CheckpointError naming the file."""
    if not os.path.lexists(path):
        raise CheckpointError(f"{path}: missing checkpoint file")
    checked.verify(path, sha256, "a checkpoint file", CheckpointError, root=path.parent,
                   fix="retrain the stage or restore the file", record="meta.json")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        raise CheckpointError(f"{path}: corrupt or unreadable safetensors file: {err}") from err


def read_meta(folder: Path) -> dict[str, Any]:
    """A stage's ``meta.json``, its format version and schema (:class:`StageMeta`) checked.

    Raises:
        CheckpointError: ``folder`` has no ``meta.json``, or one that is unreadable, of another
            format version, invalid against :class:`StageMeta` or without ``files``.
    """
    path = folder / "meta.json"
    if not path.exists():
        raise CheckpointError(f"{folder}: not a finished stage checkpoint (no meta.json)")
    meta = read_run_json(path, "a stage checkpoint's meta.json")
    version = meta.get("meta_version", 0)
    if isinstance(version, bool) or not isinstance(version, int | str):
        raise CheckpointError(f"{path}: meta_version: expected an integer, got {version!r}")
    check_format("checkpoint", version, str(path))
    try:
        StageMeta.model_validate(meta)
    except ValidationError as err:
        raise CheckpointError(f"{path}: invalid stage checkpoint: {_field_error(err)}"
                              ) from None
    if meta.get("files") is None:
        raise CheckpointError(f"{path}: files: missing (the sha256 of each tensor file)")
    # valid, and as written: the sha256 the stage's manifest records (an edit by hand of a
    # number, normalisation.y_mean say, is refused)
    manifest = checked.read_manifest(folder, CheckpointError, fix=RETRAIN)
    checked.verify(path, checked.recorded(manifest, folder, "meta.json", CheckpointError),
                   "meta.json", CheckpointError, root=folder, fix=RETRAIN_EDITED,
                   record=f"the stage's {checked.MANIFEST_FILE}")
    return meta


def _sha(meta: dict[str, Any], name: str) -> str:
    """The sha256 ``meta.json`` records for tensor file ``name`` (:func:`read_meta` checked the
    files a stage has are there)."""
    return str(meta["files"][name])


def build_ensemble(cfg: TrainConfig, in_dim: int, out_dim: int) -> VectorEnsemble:
    e = cfg.ensemble
    return VectorEnsemble(in_dim, out_dim, e.hidden, e.members, e.negative_slope, e.min_variance)


def build_recall(cfg: TrainConfig, phi_dim: int, v_dim: int) -> RecallCVAE:
    r = cfg.recall
    return RecallCVAE(phi_dim, v_dim, r.hidden, r.latent, r.negative_slope)


def _load_state(module: torch.nn.Module, path: Path, sha256: str) -> None:
    state = load_tensors(path, sha256)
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
    """A finished stage loaded back: its ``meta.json`` checked (:func:`read_meta`), its models
    built from the config it records and their weights loaded, every tensor file checked
    against its sha256 first.

    Args:
        folder: the stage's folder (``runs/ID/METHOD/seed-S/stage-I-NAME``).

    Raises:
        CheckpointError: not a finished stage (no ``meta.json``), another checkpoint format, an
            invalid ``meta.json``, or a tensor file that is missing, changed since it was
            written, unreadable or does not fit the recorded architecture.
    """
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
    _load_state(ens, folder / T_FILE, _sha(meta, T_FILE))
    rec = None
    if meta.get("has_recall"):
        rec = build_recall(cfg, phi_dim, v_dim)
        _load_state(rec, folder / R_FILE, _sha(meta, R_FILE))
    memory = (load_tensors(folder / MEM_FILE, _sha(meta, MEM_FILE)) if meta.get("has_memory")
              else {})
    return StageCheckpoint(folder, meta, cfg, norm, ens, rec, memory)


def save_stage(folder: Path, meta: dict[str, Any], ensemble: VectorEnsemble,
               recall: RecallCVAE | None, memory: dict[str, torch.Tensor],
               recall_samples: torch.Tensor | None) -> None:
    """Write all tensors first, meta.json last (atomic): the stage then counts as finished."""
    folder.mkdir(parents=True, exist_ok=True)
    files = {T_FILE: save_tensors(folder / T_FILE, ensemble.state_dict())}
    if recall is not None:
        files[R_FILE] = save_tensors(folder / R_FILE, recall.state_dict())
    if memory:
        files[MEM_FILE] = save_tensors(folder / MEM_FILE, memory)
    if recall_samples is not None and len(recall_samples):
        files[SAMPLES_FILE] = save_tensors(folder / SAMPLES_FILE, {"phi": recall_samples})
    meta = {"meta_version": META_VERSION, **meta, "has_recall": recall is not None,
            "has_memory": bool(memory), "files": files}
    text = json.dumps(meta, indent=2, sort_keys=False)  # as write_run_json writes it
    # the manifest first (meta.json's sha256): meta.json, last, marks the stage finished
    checked.write_manifest(folder, {"meta.json": hashlib.sha256(text.encode()).hexdigest()})
    atomic.atomic_write_text(folder / "meta.json", text)


def run_of(stage_folder: Path) -> Path:
    """The run folder of a stage folder ``runs/ID/METHOD/seed-S/stage-I-NAME``."""
    return Path(stage_folder).parent.parent.parent


def parent_ref(folder: Path, parent: Path) -> str:
    """How the meta.json of the stage in ``folder`` names its ``parent`` stage: the parent's
    path relative to the stage's run folder, with ``/`` separators."""
    rel = os.path.relpath(Path(parent).resolve(), run_of(folder).resolve())
    return Path(rel).as_posix()


def parent_folder(folder: Path, ref: str | None) -> Path | None:
    """The parent stage folder that ``ref`` (a meta.json's ``parent``) of the stage in
    ``folder`` names; None for a first stage. A relative ``ref`` is taken from the stage's run
    folder; an absolute one (written before parents were relative) as it is where it exists,
    else the same ``ID/METHOD/seed-S/stage-I-NAME`` beside this stage's run (a runs folder
    moved or copied whole)."""
    if not ref:
        return None
    path = Path(ref)
    if not path.is_absolute():
        return Path(os.path.normpath(run_of(folder) / path))
    if path.exists() or len(path.parts) < 5:
        return path
    moved = run_of(folder).parent.joinpath(*path.parts[-4:])
    return moved if (moved / "meta.json").exists() else path


def lineage_stages(folder: Path) -> list[tuple[Path, dict[str, Any]]]:
    """(folder, meta) of this stage and its ancestors (oldest first), following ``parent``
    (:func:`parent_folder`) while the parent folders still exist; a chain that comes back to
    a stage it passed is refused (a CheckpointError naming the stage)."""
    chain: list[tuple[Path, dict[str, Any]]] = []
    seen: set[Path] = set()
    cur: Path | None = folder
    child = folder
    while cur is not None and (cur / "meta.json").exists():
        key = cur.resolve()
        if key in seen:
            raise CheckpointError(f"{child / 'meta.json'}: its parent {cur} loops back to a "
                                  f"stage of the chain (after {len(chain)} stage(s))")
        meta = read_meta(cur)
        seen.add(key)
        chain.append((cur, meta))
        child, cur = cur, parent_folder(cur, meta.get("parent"))
    return chain[::-1]


def lineage(folder: Path) -> list[dict[str, Any]]:
    """Metas of this stage and its ancestors (oldest first): :func:`lineage_stages`."""
    return [meta for _, meta in lineage_stages(folder)]
