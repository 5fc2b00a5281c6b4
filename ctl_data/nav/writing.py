"""The files of a navigation run: one figure per method, ``nav.md``, then ``nav.json``.

The result models and their reading are :mod:`ctl_data.nav.results`, the rendering of the
figures and of ``nav.md`` :mod:`ctl_data.nav.report`; this module writes them out, ``nav.json``
last, so that a folder with a ``nav.json`` holds a complete run.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from ctl_data.atomic import atomic_write_json, atomic_write_text
from ctl_data.nav.report import render_markdown, render_method, render_moments
from ctl_data.nav.results import NAV_FILE, REPORT_FILE, NavDocument, figure_name, moments_name

if TYPE_CHECKING:
    from ctl_data.nav.config import NavConfig
    from ctl_data.nav.jobs import MapMoment
    from ctl_data.nav.scenarios import Scenario
    from ctl_data.sim.world import World


def write_outputs(out: Path, doc: NavDocument, world: World, scenarios: list[Scenario],
                  cfg: NavConfig, moments: dict[str, list[MapMoment]] | None = None) -> Path:
    """Figures first (a path figure per method, a map figure per method with moments), then
    nav.md, then nav.json (last: the run is complete)."""
    out.mkdir(parents=True, exist_ok=True)
    for m in doc.methods:
        render_method(out / figure_name(m.name), m, world, scenarios, cfg)
    for m in doc.methods:
        if moments and moments.get(m.name):
            render_moments(out / moments_name(m.name), m, moments[m.name], scenarios, cfg)
    atomic_write_text(out / REPORT_FILE, render_markdown(doc))
    atomic_write_json(out / NAV_FILE, doc.model_dump(mode="json"), sort_keys=False)
    return out / NAV_FILE
