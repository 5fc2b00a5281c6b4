"""Scores of a navigation run: per trial, per method (paper Table IV), the ``nav.json`` model.

Per trial (all from the simulator's truth, which the controller never sees):

- ``reached``: the robot's true position came within ``scenario.goal_radius`` of the goal
  before the scenario's time limit; ``time_to_goal_s`` then (else null);
- ``path_length_m``: length of the true path (physics rate);
- ``ood_fraction``: fraction of that length driven with the robot's centre on an OoD class
  (``scenario.ood_classes``: the park's grass); ``entered_ood``: any of it; the paper's "OoD
  avoided" counts trials with ``entered_ood`` false;
- ``mean_slip_x``, ``mean_slip_z``: mean of 1 - xi (true traction) over the physics steps;
- ``mean_s2``: mean over control steps of the predicted variance at the robot's own wheels
  (s2_x + s2_z, the model's z-scored target units; 0 for the references, which predict none);
  ``mean_r``: the same for the cost's relative variance r (s2 over the model's reference
  variance, unseen cells priced as the map's most uncertain seen cell; 1 = as certain as on
  the terrain it was trained on); ``map_r``: per true terrain class, the mean r the model gave
  the seen cells of its map on that class (all four wheels on the cell, state inputs at the
  training mean), over the control steps: how it scores the grass it never drove;
- ``final_distance_m``, ``sim_s``, ``fallbacks`` (control steps that used the buffered plan),
  and the path at the control rate.

``nav.json`` is a :class:`NavDocument` (pydantic: its JSON schema is
``NavDocument.model_json_schema()``), versioned as ``FORMATS["nav"]``
(:mod:`ctl_data.versions`); ``timing`` is the only part that changes between identical runs.
:mod:`ctl_data.nav.writing` writes it with ``nav.md`` and the figures
(:mod:`ctl_data.nav.report`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import BaseModel, ConfigDict

from ctl_data.errors import SchemaError
from ctl_data.sim.terrain import CLASS_NAMES
from ctl_data.versions import FORMATS, check_format

if TYPE_CHECKING:
    from ctl_data.nav.loop import TrialLog
    from ctl_data.nav.scenarios import Scenario

NAV_FILE = "nav.json"
REPORT_FILE = "nav.md"
NAV_VERSION = str(FORMATS["nav"].current)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TrialResult(_Model):
    trial: int
    reached: bool
    time_to_goal_s: float | None
    path_length_m: float
    ood_fraction: float
    entered_ood: bool
    mean_slip_x: float
    mean_slip_z: float
    mean_s2: float | None
    mean_r: float | None
    map_r: dict[str, float]
    final_distance_m: float
    sim_s: float
    fallbacks: int
    path: list[list[float]]  # [[x, y], ...] at the control rate, true positions


class Summary(_Model):
    trials: int
    goal_reached: int  # Table IV "goal reached": trials
    ood_avoided: int  # Table IV "OoD avoided": trials that never entered an OoD class
    mean_time_to_goal_s: float | None  # over the trials that reached it
    mean_path_length_m: float
    mean_ood_fraction: float
    mean_slip_x: float
    mean_slip_z: float
    mean_s2: float | None
    mean_r: float | None
    map_r: dict[str, float]


class MethodResult(_Model):
    name: str
    kind: str  # model | oracle | constant
    info: dict[str, Any]
    trials: list[TrialResult]
    summary: Summary
    #: the Table IV row it belongs to: the method (``proposed``), shared by its training seeds;
    #: a reference's own name
    group: str = ""


class RateRow(_Model):
    """A rate over seeds x trials with its 95 % intervals (:mod:`ctl_data.nav.stats`)."""

    k: int
    n: int
    rate: float
    bootstrap: list[float]  # two-stage (seeds, then pairs): what the ranking uses
    wilson: list[float]  # trials taken as independent


class GroupRow(_Model):
    """One Table IV row: a method over its training seeds and the shared trials."""

    group: str
    kind: str
    seeds: list[int | None]
    trials: int  # per seed
    goal: RateRow
    ood_avoided: RateRow
    mean_ood_fraction: float
    ood_fraction_bootstrap: list[float]
    mean_time_to_goal_s: float | None
    mean_path_length_m: float


class Comparison(_Model):
    """A paired test of ``a`` against ``b`` on the same (seed, pair) trials."""

    a: str
    b: str
    measure: str  # goal | ood_avoided | ood_fraction
    pairs: int
    a_mean: float
    b_mean: float
    a_only: int | None  # binary measures: discordant pairs
    b_only: int | None
    test: str
    p: float


class NavDocument(_Model):
    format_version: str
    ctl_version: str
    env: str
    world_seed: int
    seed: int
    trials: int
    pipeline: str
    config: dict[str, Any]
    scenarios: list[dict[str, Any]]
    methods: list[MethodResult]
    timing: dict[str, Any]
    #: Table IV over seeds (1.2): a row per group, proposed's paired comparisons, the ranking
    table: list[GroupRow] = []
    comparisons: list[Comparison] = []
    ranking: list[str] = []
    pictured: list[str] = []  # methods with a map-moments figure (navmap_<method>.png)

    @classmethod
    def build(cls, **kw: Any) -> NavDocument:
        return cls(format_version=NAV_VERSION, **kw)


def _r(v: Any, nd: int = 4) -> float:
    return round(float(v), nd)


def trial_result(tl: TrialLog, sc: Scenario, ood: np.ndarray, every: int = 5) -> TrialResult:
    """Score one trial (module docstring)."""
    x, y = np.asarray(tl.x), np.asarray(tl.y)
    seg = np.hypot(np.diff(x), np.diff(y))
    length = float(seg.sum())
    on = np.isin(np.asarray(tl.terrain), ood)
    ood_len = float((seg * on[:-1]).sum())
    frac = ood_len / length if length > 0 else float(on[0])
    s2 = [v for v in tl.s2_now if math.isfinite(v)]
    r = [v for v in tl.r_now if math.isfinite(v)]
    gx, gy = sc.goal
    idx = list(range(0, len(x), every))
    if idx[-1] != len(x) - 1:
        idx.append(len(x) - 1)
    return TrialResult(
        trial=sc.index, reached=tl.reached_at is not None,
        time_to_goal_s=_r(tl.reached_at, 2) if tl.reached_at is not None else None,
        path_length_m=_r(length, 3), ood_fraction=_r(frac), entered_ood=bool(on.any()),
        mean_slip_x=_r(1.0 - np.mean(tl.xi_x)), mean_slip_z=_r(1.0 - np.mean(tl.xi_z)),
        mean_s2=_r(np.mean(s2)) if s2 else None, mean_r=_r(np.mean(r)) if r else None,
        map_r={CLASS_NAMES[k]: _r(v[0] / v[1]) for k, v in sorted(tl.map_r.items()) if v[1]},
        final_distance_m=_r(math.hypot(x[-1] - gx, y[-1] - gy), 3),
        sim_s=_r(tl.sim_seconds, 2), fallbacks=tl.fallbacks,
        path=[[_r(x[i], 3), _r(y[i], 3)] for i in idx])


def summarise(trials: list[TrialResult]) -> Summary:
    """Table IV counts and the means over trials."""
    reached = [t.time_to_goal_s for t in trials if t.time_to_goal_s is not None]
    s2 = [t.mean_s2 for t in trials if t.mean_s2 is not None]
    r = [t.mean_r for t in trials if t.mean_r is not None]
    return Summary(
        trials=len(trials), goal_reached=sum(t.reached for t in trials),
        ood_avoided=sum(not t.entered_ood for t in trials),
        mean_time_to_goal_s=_r(np.mean(reached), 2) if reached else None,
        mean_path_length_m=_r(np.mean([t.path_length_m for t in trials]), 3),
        mean_ood_fraction=_r(np.mean([t.ood_fraction for t in trials])),
        mean_slip_x=_r(np.mean([t.mean_slip_x for t in trials])),
        mean_slip_z=_r(np.mean([t.mean_slip_z for t in trials])),
        mean_s2=_r(np.mean(s2)) if s2 else None, mean_r=_r(np.mean(r)) if r else None,
        map_r={k: _r(np.mean([t.map_r[k] for t in trials if k in t.map_r]))
               for k in sorted({k for t in trials for k in t.map_r})})


def read_nav(path: str | Path) -> NavDocument:
    """Read a nav.json back; refuse another major format version."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise SchemaError(f"{p}: cannot read: {err}") from err
    if not isinstance(data, dict):
        raise SchemaError(f"{p}: not a nav.json document")
    check_format("nav", data.get("format_version", "0.0"), str(p))
    try:
        return NavDocument.model_validate(data)
    except ValueError as err:
        raise SchemaError(f"{p}: does not match the nav.json schema: "
                          f"{str(err).splitlines()[0]}") from err


def _safe(method: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in method)


def figure_name(method: str) -> str:
    """The file name of a method's figure (``nav_<method>.png``, unsafe characters as ``-``)."""
    return f"nav_{_safe(method)}.png"


def moments_name(method: str) -> str:
    """The file name of a method's map-moments figure (``navmap_<method>.png``)."""
    return f"navmap_{_safe(method)}.png"
