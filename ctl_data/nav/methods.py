"""What ``ctl-train navigate`` drives: each checkpoint as a model over its own online map (its
dataset's pipeline and encoder, checked), and the two references.

A checkpoint's map is made with its own dataset's pipeline (``<dataset>/_pipeline.yaml``: the
elevation, snapshot and visual settings extraction used) and its own encoder (the pipeline's
``visual.encoder``, checked against the sha256 the dataset card records), so the features the
model reads online are those it was trained on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ctl_data.config import PipelineConfig
from ctl_data.datasets.read import open_dataset
from ctl_data.errors import CheckpointError, ConfigError
from ctl_data.nav.config import NavConfig
from ctl_data.nav.models import (
    ConstantTraction,
    EnsembleTraction,
    OracleTraction,
    TractionModel,
)
from ctl_data.pipeline_file import load_pipeline
from ctl_data.sim.options import SimOptions
from ctl_data.sim.world import World
from ctl_data.train.checkpoints import load_stage
from ctl_data.train.moved import run_dataset
from ctl_data.visual import FeatureExtractor


@dataclass
class NavMethod:
    """One method to drive (a checkpoint or a reference): its model and how to map for it."""

    name: str
    kind: str  # model | oracle | constant
    model: TractionModel
    info: dict[str, Any]
    pipeline: PipelineConfig | None = None  # the mapping pipeline (models only)
    features: Any = None  # its FeatureExtractor, when the model reads feature layers
    group: str = ""  # its Table IV row: the method, shared by its training seeds


def resolve_encoder(path: str, dataset: Path) -> Path:
    """The encoder folder a dataset's pipeline names: as given, or relative to the working
    folder, or to a folder above the dataset (the card stores the path as extraction got it)."""
    p = Path(path)
    if p.is_absolute() or p.exists():
        return p
    for base in dataset.resolve().parents:
        if (base / p).exists():
            return base / p
    raise CheckpointError(f"{dataset}: visual.encoder {path!r} of its _pipeline.yaml is not "
                          "found (relative to here or to a folder above the dataset)")


class Features:
    """Feature extractors by encoder + backbone, loaded once (the backbone takes seconds)."""

    def __init__(self, threads: int) -> None:
        self.threads = threads
        self.cache: dict[str, Any] = {}

    def get(self, pipe: PipelineConfig, dataset: Path, card: dict[str, Any]) -> Any:
        vis = pipe.visual
        if vis.encoder is None:
            raise CheckpointError(f"{dataset}: its pipeline has no visual.encoder, but the model "
                                  "reads feature layers")
        enc = resolve_encoder(vis.encoder, dataset)
        vis = vis.model_copy(update={"encoder": str(enc), "num_threads": self.threads})
        key = vis.model_dump_json()
        if key not in self.cache:
            fe = FeatureExtractor.from_config(vis)
            want = (card.get("encoder") or {}).get("sha256")
            have = fe.metadata.get("encoder_sha256")
            if want and have != want:
                raise CheckpointError(f"{dataset}: encoder {enc} has sha256 {str(have)[:12]}..., "
                                      f"the dataset card records {str(want)[:12]}... (another "
                                      "encoder than the one the data was extracted with)")
            self.cache[key] = fe
        return self.cache[key]


def _names(cks: list[Any]) -> list[str]:
    """Method names, made unique with seed and stage where several share one."""
    base = [str(ck.meta.get("method", "model")) for ck in cks]
    out = []
    for ck, b in zip(cks, base, strict=True):
        if base.count(b) == 1:
            out.append(b)
        else:
            out.append(f"{b}/seed-{ck.meta.get('seed')}/stage-{ck.meta.get('stage')}")
    if len(set(out)) != len(out):
        dup = sorted({n for n in out if out.count(n) > 1})[0]
        raise ConfigError(f"navigate: checkpoint {dup} is given twice")
    return out


def _groups(cks: list[Any]) -> list[str]:
    """Table IV rows: the method's name, with the stage where one method comes at several."""
    methods = [str(ck.meta.get("method", "model")) for ck in cks]
    stages: dict[str, set[Any]] = {}
    for ck, m in zip(cks, methods, strict=True):
        stages.setdefault(m, set()).add(ck.meta.get("stage"))
    return [m if len(stages[m]) == 1 else f"{m}/stage-{ck.meta.get('stage')}"
            for ck, m in zip(cks, methods, strict=True)]


def reference_s2(model: EnsembleTraction, ck: Any, ds: Any, cfg: NavConfig) -> dict[str, Any]:
    """The model's own variance on terrain it was trained on: the ``cost.reference_quantile``
    quantile of its predicted s2_x + s2_z (z-units) over the training split of
    ``cost.reference_env`` (the park, d1, by default), and how it was got."""
    env, q = cfg.cost.reference_env, cfg.cost.reference_quantile
    if env not in ds.envs:
        raise CheckpointError(f"{ds.path}: nav.cost.reference_env {env!r} is not an environment "
                              f"of the dataset (it has: {', '.join(ds.envs)})")
    cols = [*ck.columns["phi_columns"], *ck.columns["v_columns"]]
    table = ds.split(env, "train", cols)
    if table.num_rows == 0:
        raise CheckpointError(f"{ds.path}: environment {env} has no training samples for "
                              "the reference variance (nav.cost.reference_env)")
    x = np.stack([table.column(c).to_numpy().astype(np.float32) for c in cols], 1)
    with torch.no_grad():
        _, s2 = model.moments(*model.ens(ck.norm.x(x)))
    tot = s2.sum(1).double().numpy()
    ref = float(np.quantile(tot, q))
    if not (ref > 0 and math.isfinite(ref)):
        raise CheckpointError(f"{ck.folder}: its reference variance on {env} is {ref}; "
                              "cannot price variance relative to it")
    return {"s2_ref": round(ref, 6), "env": env, "split": "train", "quantile": q,
            "samples": int(table.num_rows), "s2_median": round(float(np.median(tot)), 6)}


def load_models(paths: list[Path], cfg: NavConfig) -> list[NavMethod]:
    """Every checkpoint as a model over its own online map (all checks before any driving)."""
    cks = [load_stage(p) for p in paths]
    features = Features(cfg.loop.torch_threads)
    methods = []
    for ck, name, group in zip(cks, _names(cks), _groups(cks), strict=True):
        model = EnsembleTraction(ck, name, cfg.allow_velocity_ratio, unit=cfg.cost.variance,
                                 tau=cfg.cost.tau)
        ds_meta = ck.meta.get("dataset") or {}
        ds_path = Path(ds_meta.get("path", ""))
        ds_path = run_dataset(ck.folder, str(ds_path), str(ds_meta.get("env")),
                              ds_meta.get("fingerprint")) or ds_path
        if not (ds_path / "_card.json").exists():
            raise CheckpointError(f"{ck.folder}: its dataset {ds_path} (meta.json dataset.path) "
                                  "is not there; the online map needs the dataset's pipeline "
                                  "and encoder (a moved dataset: `ctl-train continual --resume "
                                  "--data NEW` records where it is now)")
        card = open_dataset(ds_path)
        ref = None
        if cfg.cost.variance == "relative":
            ref = reference_s2(model, ck, card, cfg)
            model.s2_ref = ref["s2_ref"]
        pipe = load_pipeline(card.pipeline_path)
        feats = (features.get(pipe, ds_path, card.card)
                 if any(layer.startswith("feat_") for layer in model.layers) else None)
        info = {"checkpoint": str(ck.folder), "method": ck.meta.get("method"),
                "seed": ck.meta.get("seed"), "stage": ck.meta.get("stage"),
                "env": ck.meta.get("env"), "dataset": str(ds_path),
                "v_columns": model.v_columns, "layers": model.layers,
                "encoder_sha256": card.card.get("encoder", {}).get("sha256")
                if feats is not None else None, "variance_unit": model.unit,
                "tau": model.tau, "reference_variance": ref}
        methods.append(NavMethod(name, "model", model, info, pipe, feats, group))
    return methods


def reference_methods(world: World, opts: SimOptions) -> list[NavMethod]:
    """The oracle (true traction) and the constant (mu = 1) references."""
    wb = float(opts.robot.wheel_offsets[0][0] - opts.robot.wheel_offsets[2][0])
    return [NavMethod("oracle", "oracle", OracleTraction(world, wb),
                      {"what": "the simulator's noise-free traction law under the wheels "
                       "(knows the terrain; upper reference)"}, group="oracle"),
            NavMethod("constant", "constant", ConstantTraction(),
                      {"what": "mu = 1, s2 = 0 everywhere (lower reference)"},
                      group="constant")]
