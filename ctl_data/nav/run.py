"""``ctl-train navigate``: drive each checkpoint (and the two references) through the same seeded
start/goal pairs of the park; write ``nav.json``, ``nav.md`` and one figure per method.

What is driven, and how each checkpoint's online map is made, is :mod:`ctl_data.nav.methods`;
one trial is a job of :mod:`ctl_data.nav.jobs`, run here, on the local pool (``--workers``) or
on Ray (``--executor ray``) with the same results. The simulator, robot and scenarios come from
``--pipeline`` (default ``sim``), ``--env`` and ``--world-seed`` (the ``simulate --seed`` the
training bags were made with: the same park). Checkpoints of one method at several training
seeds make one Table IV row (:mod:`ctl_data.nav.table`).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import ctl_data.nav.table as table
from ctl_data import __version__
from ctl_data.errors import ConfigError
from ctl_data.executor import ExecutorSpec, Resources, raise_failures, run_jobs
from ctl_data.nav.config import NavConfig
from ctl_data.nav.jobs import TrialJob, TrialOutcome, drive, remember, setting
from ctl_data.nav.methods import NavMethod, load_models, reference_methods
from ctl_data.nav.results import NAV_FILE, MethodResult, NavDocument, summarise
from ctl_data.nav.writing import write_outputs
from ctl_data.pipeline_file import load_pipeline
from ctl_data.sim.environments import check_env

log = logging.getLogger(__name__)

REFERENCES = ("oracle", "constant")
#: Map moments kept for the figure of a method's first model (its first trial).
FIGURE_MOMENTS = 3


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
    executor: ExecutorSpec = field(default_factory=ExecutorSpec)


def _jobs(req: NavRequest, cfg: NavConfig, methods: list[NavMethod]) -> list[TrialJob]:
    """Every (method, trial); the first model of each group keeps map moments of trial 0."""
    jobs, pictured = [], set()
    for d in methods:
        first = d.kind == "model" and d.group not in pictured
        pictured.add(d.group)
        for t in range(req.trials):
            jobs.append(TrialJob(
                method=d.name, trial=t, env=req.env, world_seed=req.world_seed, seed=req.seed,
                trials=req.trials, pipeline=req.pipeline, cfg=cfg.to_dict(),
                checkpoint=str(d.info["checkpoint"]) if d.kind == "model" else None,
                reference=d.name if d.kind != "model" else None,
                moments=FIGURE_MOMENTS if first and t == 0 else 0))
    return jobs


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
    load_pipeline(req.pipeline)
    if not req.checkpoints and not req.references:
        raise ConfigError("navigate: no checkpoint given and --no-references: nothing to drive")
    methods = load_models(req.checkpoints, cfg)
    log.info("navigate: building the %s world (seed %d)", req.env, req.world_seed)
    st = setting(TrialJob("", 0, req.env, req.world_seed, req.seed, req.trials, req.pipeline,
                          cfg.to_dict()))
    if req.references:
        methods += reference_methods(st.world, st.opts)
    jobs = _jobs(req, cfg, methods)
    if req.executor.parallel == 1:
        for d in methods:  # inline: drive the models already loaded and checked
            if d.kind == "model":
                remember(str(d.info["checkpoint"]), cfg, d)
    outcomes = run_jobs(drive, jobs, [f"{j.method}/trial-{j.trial}" for j in jobs],
                        req.executor, Resources(cpus=float(cfg.loop.torch_threads)))
    raise_failures(outcomes, req.executor, "trials",
                   lambda r: f"{'goal' if r.result.reached else 'no goal'}", "nothing is written")
    by_method: dict[str, list[TrialOutcome]] = {}
    for o in outcomes:
        assert o.result is not None
        by_method.setdefault(o.result.method, []).append(o.result)
    results: list[MethodResult] = []
    timing: dict[str, Any] = {}
    moments: dict[str, Any] = {}
    for d in methods:
        got = sorted(by_method[d.name], key=lambda o: o.result.trial)
        trials = [o.result for o in got]
        results.append(MethodResult(name=d.name, kind=d.kind, info=d.info, trials=trials,
                                    summary=summarise(trials), group=d.group or d.name))
        for one in got:
            if one.moments:
                moments[d.name] = one.moments
        tm = {k: sum(o.timing[k] for o in got) for k in got[0].timing}
        timing[d.name] = {**{k: round(v, 2) for k, v in tm.items()},
                          "sim_s_per_wall_s": round(tm["sim_s"] / tm["wall_s"], 3)
                          if tm["wall_s"] > 0 else None}
    timing["load_avg"] = [round(v, 2) for v in os.getloadavg()]
    timing["executor"] = {"kind": req.executor.kind, "workers": req.executor.workers}
    rows = table.group_rows(results, req.seed)
    comps = table.comparisons(results, seed=req.seed)
    doc = NavDocument.build(
        ctl_version=__version__, env=req.env, world_seed=req.world_seed, seed=req.seed,
        trials=req.trials, pipeline=req.pipeline, config=cfg.to_dict(),
        scenarios=[sc.to_dict() for sc in st.scenarios], methods=results, timing=timing,
        table=rows, comparisons=comps, ranking=table.ranking(rows, comps),
        pictured=sorted(moments))
    return write_outputs(out, doc, st.world, st.scenarios, cfg, moments)


__all__ = ["REFERENCES", "NavRequest", "navigate"]
