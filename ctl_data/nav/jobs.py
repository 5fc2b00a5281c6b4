"""One navigation trial as a job of :mod:`ctl_data.executor`: the trials of a table run in
this process, on the local pool or on Ray, with the same results whichever runs them.

A :class:`TrialJob` is small and picklable (a checkpoint path or a reference's name, the trial's
index, the request and the navigation config as plain values). :func:`drive` rebuilds what the
trial needs from them: the world and the scenarios (seeded), the method with its online map's
pipeline and encoder, each once per worker process, then runs
:func:`~ctl_data.nav.loop.run_trial` with the trial's own seed (:func:`trial_seed`) and torch
on ``nav.loop.torch_threads``. Nothing in a trial depends on which process runs it or on what ran
before it there.

A job may also keep ``moments`` pictures of what the robot believed: at that many evenly spaced
control steps of the trial, the traction (mean, label units) and the variance ratio r that the
controller read for every seen cell of its local map, beside the pose and the path so far
(the figures of ``nav.md``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ctl_data.nav.config import NavConfig
from ctl_data.nav.loop import OnlineMapper, run_trial
from ctl_data.nav.methods import load_models, reference_methods
from ctl_data.nav.models import EnsembleTraction, TractionModel
from ctl_data.nav.results import TrialResult, trial_result
from ctl_data.nav.scenarios import Scenario, make_scenarios, ood_indices
from ctl_data.pipeline_file import load_pipeline
from ctl_data.sim.environments import build_world
from ctl_data.sim.options import SimOptions, Topics, options_from_pipeline
from ctl_data.sim.world import World

log = logging.getLogger(__name__)

#: Control steps between two kept map moments while a trial runs (the picture picks among them).
MOMENT_EVERY = 5


def trial_seed(seed: int, trial: int) -> int:
    """One seed per (run seed, trial): every method meets the same noise in a trial."""
    return int(np.random.default_rng([int(seed), int(trial), 16]).integers(2**31))


@dataclass(frozen=True)
class TrialJob:
    """One (method, trial) of a navigation run."""

    method: str  # its name in the run
    trial: int  # index into the run's scenarios
    env: str
    world_seed: int
    seed: int
    trials: int
    pipeline: str
    cfg: dict[str, Any]  # NavConfig as JSON values
    checkpoint: str | None = None  # a model's stage folder, or
    reference: str | None = None  # oracle | constant
    moments: int = 0


@dataclass
class MapMoment:
    """What the controller read at one control step: per seen cell of its local map the centre
    (N, 2), the mean traction (N, 2, label units) and r (N,), the pose, and how far along the
    path (an index into the trial's control-rate path)."""

    t: float
    pose: tuple[float, float, float]
    path_index: int
    cell_xy: np.ndarray
    mu: np.ndarray
    r: np.ndarray
    resolution: float


@dataclass
class TrialOutcome:
    """A trial's result, its timing and the map moments it kept."""

    method: str
    result: TrialResult
    timing: dict[str, float]
    moments: list[MapMoment] = field(default_factory=list)


@dataclass
class _Setting:
    world: World
    opts: SimOptions
    topics: Topics
    scenarios: list[Scenario]
    cfg: NavConfig
    ood: np.ndarray


# per worker process: the settings and methods its jobs used (world builds and backbones
# take seconds; a process that drives many trials builds each once)
_SETTINGS: dict[tuple[Any, ...], _Setting] = {}
_METHODS: dict[tuple[str, str], Any] = {}


def setting(job: TrialJob) -> _Setting:
    cfg = NavConfig.model_validate(job.cfg)
    key = (job.env, job.world_seed, job.seed, job.trials, job.pipeline, cfg.model_dump_json())
    if key not in _SETTINGS:
        pipe = load_pipeline(job.pipeline)
        opts, topics = options_from_pipeline(pipe, SimOptions(physics_hz=cfg.loop.physics_hz))
        world = build_world(job.env, job.world_seed, size_m=opts.world_size_m)
        scenarios = make_scenarios(world, cfg.scenario, job.trials, job.seed)
        _SETTINGS.clear()  # one setting at a time per process
        _SETTINGS[key] = _Setting(world, opts, topics, scenarios, cfg,
                                  ood_indices(cfg.scenario.ood_classes))
    return _SETTINGS[key]


def remember(checkpoint: str, cfg: NavConfig, method: Any) -> None:
    """Keep an already loaded method for this process's jobs (the inline engine)."""
    _METHODS[(checkpoint, cfg.model_dump_json())] = method


def _method(job: TrialJob, st: _Setting) -> Any:
    if job.reference is not None:
        refs = {m.name: m for m in reference_methods(st.world, st.opts)}
        return refs[job.reference]
    assert job.checkpoint is not None
    key = (job.checkpoint, st.cfg.model_dump_json())
    if key not in _METHODS:
        _METHODS[key] = load_models([Path(job.checkpoint)], st.cfg)[0]
    return _METHODS[key]


class MomentRecorder:
    """Keeps the controller's map every :data:`MOMENT_EVERY` control steps of a trial."""

    def __init__(self) -> None:
        self.kept: list[MapMoment] = []

    def __call__(self, tick: int, t: float, pose: tuple[float, float, float],
                 model: TractionModel) -> None:
        if tick % MOMENT_EVERY or not isinstance(model, EnsembleTraction) or model.local is None:
            return
        self.kept.append(MapMoment(
            t=round(t, 3), pose=(float(pose[0]), float(pose[1]), float(pose[2])),
            path_index=tick, cell_xy=model.cell_xy.astype(np.float32),
            mu=model.cell_mu.numpy().astype(np.float32),
            r=model.cell_r.numpy().astype(np.float32), resolution=float(model.local.res)))

    def pick(self, n: int) -> list[MapMoment]:
        """``n`` moments evenly spaced over the trial (its start excluded)."""
        if n <= 0 or not self.kept:
            return []
        idx = np.unique(np.linspace(0, len(self.kept) - 1, n + 1)[1:].round().astype(int))
        return [self.kept[i] for i in idx]


def drive(job: TrialJob) -> TrialOutcome:
    """Run one trial (module docstring)."""
    st = setting(job)
    torch.set_num_threads(st.cfg.loop.torch_threads)
    d = _method(job, st)
    sc = st.scenarios[job.trial]
    s = trial_seed(job.seed, sc.index)
    factory = None
    if d.pipeline is not None:
        def factory() -> OnlineMapper:
            return OnlineMapper(st.world, st.opts, st.topics, d.pipeline, d.features, s)
    rec = MomentRecorder() if job.moments else None
    t0 = time.perf_counter()
    tl = run_trial(st.world, st.opts.robot, st.opts, st.topics, sc, d.model, st.cfg, s, factory,
                   observer=rec)
    tr = trial_result(tl, sc, st.ood,
                      every=max(1, round(st.cfg.mppi.dt * st.cfg.loop.physics_hz)))
    log.info("navigate: %s trial %d: %s in %.1f s sim (%.1f s wall), path %.1f m, "
             "%.0f %% on OoD", job.method, sc.index, "goal" if tr.reached else "no goal",
             tl.sim_seconds, time.perf_counter() - t0, tr.path_length_m, 100 * tr.ood_fraction)
    timing = {"sim_s": tl.sim_seconds, "wall_s": tl.seconds_wall, "cpu_s": tl.seconds_cpu,
              "mapping_s": tl.seconds_mapping, "control_s": tl.seconds_control}
    return TrialOutcome(job.method, tr, timing, rec.pick(job.moments) if rec else [])
