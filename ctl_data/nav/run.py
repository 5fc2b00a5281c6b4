"""``ctl-train navigate``: drive each checkpoint (and the two references) through the same seeded
start/goal pairs of the park; write ``nav.json``, ``nav.md`` and one figure per method.

A checkpoint's map is made with its own dataset's pipeline (``<dataset>/_pipeline.yaml``: the
elevation, snapshot and visual settings extraction used) and its own encoder (the pipeline's
``visual.encoder``, checked against the sha256 the dataset card records), so the features the
model reads online are those it was trained on. The simulator, robot and scenarios come from
``--pipeline`` (default ``sim``), ``--env`` and ``--world-seed`` (the ``simulate --seed`` the
training bags were made with: the same park).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ctl_data import __version__
from ctl_data.config import PipelineConfig
from ctl_data.datasets.read import open_dataset
from ctl_data.errors import CheckpointError, ConfigError
from ctl_data.nav.config import NavConfig
from ctl_data.nav.loop import OnlineMapper, TrialLog, run_trial
from ctl_data.nav.models import (
    ConstantTraction,
    EnsembleTraction,
    OracleTraction,
    TractionModel,
)
from ctl_data.nav.results import (
    NAV_FILE,
    MethodResult,
    NavDocument,
    TrialResult,
    summarise,
    trial_result,
)
from ctl_data.nav.scenarios import Scenario, make_scenarios, ood_indices
from ctl_data.nav.writing import write_outputs
from ctl_data.pipeline_file import load_pipeline
from ctl_data.sim.environments import build_world, check_env
from ctl_data.sim.options import SimOptions, options_from_pipeline
from ctl_data.sim.world import World
from ctl_data.train.checkpoints import load_stage
from ctl_data.visual import FeatureExtractor

log = logging.getLogger(__name__)

REFERENCES = ("oracle", "constant")


@dataclass
class NavRequest:
    """What ``ctl-train navigate`` was asked."""

    checkpoints: list[Path]
    out: Path
    env: str = "park"
    trials: int = 3
    seed: int = 0
    world_seed: int = 0
    pipeline: str = "sim"
    references: bool = True
    overwrite: bool = False
    cfg: NavConfig | None = None


@dataclass
class NavMethod:
    """One method to drive (a checkpoint or a reference): its model and how to map for it."""

    name: str
    kind: str  # model | oracle | constant
    model: TractionModel
    info: dict[str, Any]
    pipeline: PipelineConfig | None = None  # the mapping pipeline (models only)
    features: Any = None  # its FeatureExtractor, when the model reads feature layers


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
    for ck, name in zip(cks, _names(cks), strict=True):
        model = EnsembleTraction(ck, name, cfg.allow_velocity_ratio, unit=cfg.cost.variance,
                                 tau=cfg.cost.tau)
        ds_path = Path((ck.meta.get("dataset") or {}).get("path", ""))
        if not (ds_path / "_card.json").exists():
            raise CheckpointError(f"{ck.folder}: its dataset {ds_path} (meta.json dataset.path) "
                                  "is not there; the online map needs the dataset's pipeline "
                                  "and encoder")
        card = open_dataset(ds_path)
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
                if feats is not None else None, "reference_variance": ref}
        methods.append(NavMethod(name, "model", model, info, pipe, feats))
    return methods


def reference_methods(world: World, opts: SimOptions) -> list[NavMethod]:
    """The oracle (true traction) and the constant (mu = 1) references."""
    wb = float(opts.robot.wheel_offsets[0][0] - opts.robot.wheel_offsets[2][0])
    return [NavMethod("oracle", "oracle", OracleTraction(world, wb),
                   {"what": "the simulator's noise-free traction law under the wheels (knows "
                    "the terrain; upper reference)"}),
            NavMethod("constant", "constant", ConstantTraction(),
                   {"what": "mu = 1, s2 = 0 everywhere (lower reference)"})]


def trial_seed(seed: int, trial: int) -> int:
    """One seed per (run seed, trial): every method meets the same noise in a trial."""
    return int(np.random.default_rng([int(seed), int(trial), 16]).integers(2**31))


def navigate(req: NavRequest) -> Path:
    """Run every method over every trial; write the outputs into ``req.out``; return nav.json.

    Every check (the request, the pipeline, each checkpoint with its dataset and encoder) runs
    before any driving; the figures, ``nav.md`` and, last, ``nav.json`` are written at the end
    (:func:`~ctl_data.nav.writing.write_outputs`).

    Args:
        req: what to drive (the checkpoints, the references), where (``env``, ``world_seed``,
            ``pipeline``), how often (``trials``, ``seed``), the navigation config (``cfg``,
            default :class:`~ctl_data.nav.config.NavConfig`) and the output folder.

    Returns:
        The path of the ``nav.json`` written.

    Raises:
        ConfigError: an unknown ``env``, ``trials`` < 1, ``nav.json`` already in ``req.out``
            without ``overwrite``, a bad pipeline, nothing to drive, or one checkpoint given
            twice.
        CheckpointError: a checkpoint that cannot be read or driven (its dataset or encoder
            not found or another than it was trained with, inputs the rollout cannot give,
            no usable reference variance).
        DatasetError: a checkpoint's dataset card that cannot be read.
    """
    cfg = req.cfg or NavConfig()
    check_env(req.env)
    if req.trials < 1:
        raise ConfigError(f"--trials {req.trials}: must be at least 1")
    out = Path(req.out)
    if (out / NAV_FILE).exists() and not req.overwrite:
        raise ConfigError(f"{out / NAV_FILE}: already exists (use --overwrite to replace it)")
    ood = ood_indices(cfg.scenario.ood_classes)
    pipe = load_pipeline(req.pipeline)
    base = SimOptions(physics_hz=cfg.loop.physics_hz)
    opts, topics = options_from_pipeline(pipe, base)
    if not req.checkpoints and not req.references:
        raise ConfigError("navigate: no checkpoint given and --no-references: nothing to drive")
    torch.set_num_threads(cfg.loop.torch_threads)
    methods = load_models(req.checkpoints, cfg)
    log.info("navigate: building the %s world (seed %d)", req.env, req.world_seed)
    world = build_world(req.env, req.world_seed, size_m=opts.world_size_m)
    scenarios = make_scenarios(world, cfg.scenario, req.trials, req.seed)
    if req.references:
        methods += reference_methods(world, opts)
    results: list[MethodResult] = []
    timing: dict[str, Any] = {}
    for d in methods:
        trials: list[TrialResult] = []
        logs: list[TrialLog] = []
        for sc in scenarios:
            s = trial_seed(req.seed, sc.index)
            factory = None
            if d.pipeline is not None:
                def factory(s: int = s, d: NavMethod = d) -> OnlineMapper:
                    assert d.pipeline is not None
                    return OnlineMapper(world, opts, topics, d.pipeline, d.features, s)
            tl = run_trial(world, opts.robot, opts, topics, sc, d.model, cfg, s, factory)
            tr = trial_result(tl, sc, ood, every=max(1, round(cfg.mppi.dt * cfg.loop.physics_hz)))
            trials.append(tr)
            logs.append(tl)
            log.info("navigate: %s trial %d: %s in %.1f s sim (%.1f s wall), path %.1f m, "
                     "%.0f %% on OoD", d.name, sc.index,
                     "goal" if tr.reached else "no goal", tl.sim_seconds, tl.seconds_wall,
                     tr.path_length_m, 100 * tr.ood_fraction)
        results.append(MethodResult(name=d.name, kind=d.kind, info=d.info, trials=trials,
                                    summary=summarise(trials)))
        sim_s = sum(t.sim_seconds for t in logs)
        wall = sum(t.seconds_wall for t in logs)
        timing[d.name] = {"sim_s": round(sim_s, 2), "wall_s": round(wall, 2),
                          "cpu_s": round(sum(t.seconds_cpu for t in logs), 2),
                          "mapping_s": round(sum(t.seconds_mapping for t in logs), 2),
                          "control_s": round(sum(t.seconds_control for t in logs), 2),
                          "sim_s_per_wall_s": round(sim_s / wall, 3) if wall > 0 else None}
    timing["load_avg"] = [round(v, 2) for v in os.getloadavg()]
    doc = NavDocument.build(
        ctl_version=__version__, env=req.env, world_seed=req.world_seed, seed=req.seed,
        trials=req.trials, pipeline=pipe.name, config=cfg.to_dict(),
        scenarios=[sc.to_dict() for sc in scenarios], methods=results, timing=timing)
    return write_outputs(out, doc, world, scenarios, cfg)


__all__ = ["REFERENCES", "NavRequest", "Scenario", "navigate"]
