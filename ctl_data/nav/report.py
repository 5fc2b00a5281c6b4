"""``nav.md`` and the figures of a navigation run: Table IV, the means, one picture per method.

Each figure has one panel per trial: the simulator's terrain-class map around the scenario
(grass, the OoD class, hatched), the true path, the start (circle, with the heading) and the goal
(star, with the goal radius).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ctl_data.atomic import atomic_path
from ctl_data.nav.results import MethodResult, NavDocument, figure_name
from ctl_data.sim.terrain import CLASS_NAMES, TERRAINS

if TYPE_CHECKING:
    from pathlib import Path

    from ctl_data.nav.config import NavConfig
    from ctl_data.nav.scenarios import Scenario
    from ctl_data.sim.world import World

MARGIN_M = 3.0
#: The paper's Table IV (3 trials each in environment 1 after d1..d5): (goal reached, OoD avoided)
PAPER_TABLE_IV = {"cm": (3, 3), "imost": (3, 0), "wvn": (2, 0), "lwf": (3, 0), "ngr": (3, 1),
                  "proposed": (3, 3)}


def _crop(world: World, sc: Scenario, path: np.ndarray) -> tuple[np.ndarray, list[float]]:
    pts = np.vstack([path, [sc.start[:2]], [sc.goal]])
    lo, hi = pts.min(0) - MARGIN_M, pts.max(0) + MARGIN_M
    fc0, fr0 = world.to_cells(lo[0], lo[1])
    fc1, fr1 = world.to_cells(hi[0], hi[1])
    h, w = world.shape
    c0, c1 = max(0, math.floor(float(fc0))), min(w - 1, math.ceil(float(fc1)))
    r0, r1 = max(0, math.floor(float(fr0))), min(h - 1, math.ceil(float(fr1)))
    classes = world.classes[r0:r1 + 1, c0:c1 + 1]
    x0, y0 = world.origin
    res = world.resolution
    ext = [float(x0 + (c0 - 0.5) * res), float(x0 + (c1 + 0.5) * res),
           float(y0 + (r0 - 0.5) * res), float(y0 + (r1 + 0.5) * res)]
    return classes, ext


def render_method(dest: Path, m: MethodResult, world: World, scenarios: list[Scenario],
                  cfg: NavConfig) -> None:
    """One PNG: a panel per trial (module docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Patch

    palette = np.array([t.color for t in TERRAINS], np.float32) / 255.0
    ood = [CLASS_NAMES.index(n) for n in cfg.scenario.ood_classes]
    n = len(m.trials)
    ncol = min(3, n)
    nrow = -(-n // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 4.0 * nrow + 0.6), squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    for ax, tr, sc in zip(axes.ravel(), m.trials, scenarios, strict=False):
        path = np.asarray(tr.path, np.float64).reshape(-1, 2)
        classes, ext = _crop(world, sc, path)
        ax.imshow(palette[classes], origin="lower", extent=ext, interpolation="nearest")
        grass = np.isin(classes, ood).astype(float)
        ax.contourf(grass, levels=[0.5, 1.5], colors="none", hatches=["//"], origin="lower",
                    extent=ext)
        ax.plot(path[:, 0], path[:, 1], "-", color="red", lw=1.8)
        sx, sy, syaw = sc.start
        ax.plot([sx], [sy], "o", color="white", mec="k", ms=8)
        ax.arrow(sx, sy, 0.8 * math.cos(syaw), 0.8 * math.sin(syaw), color="white",
                 head_width=0.25, length_includes_head=True)
        ax.plot([sc.goal[0]], [sc.goal[1]], "*", color="yellow", mec="k", ms=14)
        ax.add_patch(Circle(sc.goal, cfg.scenario.goal_radius, fill=False, color="yellow"))
        state = "goal" if tr.reached else "no goal"
        ax.set_title(f"trial {tr.trial}: {state}, {100 * tr.ood_fraction:.0f} % OoD, "
                     f"{tr.path_length_m:.1f} m", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal")
    handles = [Patch(facecolor="none", hatch="//", label="grass (OoD)"),
               plt.Line2D([], [], color="red", label="path"),
               plt.Line2D([], [], marker="o", ls="", color="white", mec="k", label="start"),
               plt.Line2D([], [], marker="*", ls="", color="yellow", mec="k", label="goal")]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=9)
    s = m.summary
    fig.suptitle(f"{m.name}: goal {s.goal_reached}/{s.trials}, OoD avoided "
                 f"{s.ood_avoided}/{s.trials}")
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    with atomic_path(dest) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)


def _f(v: float | None, fmt: str = "{:.2f}") -> str:
    return "-" if v is None else fmt.format(v)


def render_markdown(doc: NavDocument) -> str:
    """nav.md: what ran, Table IV, the means, the per-trial rows, the figures."""
    c = doc.config
    lines = [
        f"# Closed-loop navigation in `{doc.env}` (ctl {doc.ctl_version})",
        "",
        f"{doc.trials} trial(s) per method, seed {doc.seed}, world seed {doc.world_seed}, "
        f"pipeline `{doc.pipeline}`. MPPI with {c['mppi']['rollouts']} rollouts, horizon "
        f"{c['mppi']['horizon']} x {c['mppi']['dt']} s; stage cost w1 Goal + w2 max(0, r - 1) + "
        f"w3 |1 - mu| + c_u f with w1 = {c['cost']['w_goal']}, w2 = {c['cost']['w_variance']}, "
        f"w3 = {c['cost']['w_slip']}, c_u = {c['cost']['unseen']}; r = predicted variance over "
        f"the model's own reference variance (the {c['cost']['reference_quantile']} quantile of "
        f"its predictions on {c['cost']['reference_env']}'s training samples), unseen cells "
        "priced as the most uncertain seen cell of the map (docs/navigation.md). Each start and "
        f"goal lies on the asphalt, the straight line between them crosses grass "
        f"({', '.join(c['scenario']['ood_classes'])}: never driven while recording, out of "
        f"distribution). Goal reached: within {c['scenario']['goal_radius']} m before the "
        f"trial's time limit. OoD avoided: the robot's centre never on grass.",
        "",
        "References: `oracle` drives with the simulator's true (noise-free) traction law under "
        "its wheels (upper bound), `constant` with mu = 1 and no variance (lower bound).",
        "",
        "## Table IV: trials out of " + str(doc.trials),
        "",
        "| method | goal reached | OoD avoided | paper (goal, OoD) |",
        "|---|---|---|---|",
    ]
    for m in doc.methods:
        s = m.summary
        paper = PAPER_TABLE_IV.get(str(m.info.get("method") or ""))
        p = f"{paper[0]}/3, {paper[1]}/3" if paper and m.kind == "model" else "-"
        lines.append(f"| {m.name} | {s.goal_reached}/{s.trials} | {s.ood_avoided}/{s.trials} "
                     f"| {p} |")
    lines += [
        "",
        "## Means over trials",
        "",
        "Time to goal over the trials that reached it; slip = 1 - true traction, mean over the "
        "path; s2 = predicted variance at the robot's wheels (xi_x + xi_z, the model's z-scored "
        "units); r = the cost's relative variance there (s2 over the model's reference "
        "variance; 1 = as certain as on terrain it was trained on).",
        "",
        "| method | time to goal (s) | path (m) | on OoD | slip x | slip z | s2 | r |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m in doc.methods:
        s = m.summary
        lines.append(f"| {m.name} | {_f(s.mean_time_to_goal_s, '{:.1f}')} | "
                     f"{s.mean_path_length_m:.1f} | {100 * s.mean_ood_fraction:.0f} % | "
                     f"{s.mean_slip_x:.3f} | {s.mean_slip_z:.3f} | {_f(s.mean_s2, '{:.3f}')} | "
                     f"{_f(s.mean_r, '{:.2f}')} |")
    scored = [m for m in doc.methods if m.summary.map_r]
    if scored:
        names = sorted({k for m in scored for k in m.summary.map_r})
        lines += ["", "## How each model scores its map, by true terrain class", "",
                  "Mean relative variance r the model gives the seen cells of its online map "
                  "(all four wheels on the cell, state inputs at their training mean), over the "
                  "control steps and trials, by the simulator's class of the cell "
                  f"({', '.join(doc.config['scenario']['ood_classes'])}: never driven while "
                  "recording). r = 1: as certain as on the reference training samples.", "",
                  "| method | " + " | ".join(names) + " |",
                  "|---|" + "---|" * len(names)]
        for m in scored:
            lines.append(f"| {m.name} | " + " | ".join(
                _f(m.summary.map_r.get(k), "{:.2f}") for k in names) + " |")
    lines += ["", "## Trials", "",
              "| method | trial | goal | time (s) | path (m) | on OoD | slip x | slip z | s2 | r | "
              "fallbacks |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for m in doc.methods:
        for t in m.trials:
            lines.append(f"| {m.name} | {t.trial} | {'yes' if t.reached else 'no'} | "
                         f"{_f(t.time_to_goal_s, '{:.1f}')} | {t.path_length_m:.1f} | "
                         f"{100 * t.ood_fraction:.0f} % | {t.mean_slip_x:.3f} | "
                         f"{t.mean_slip_z:.3f} | {_f(t.mean_s2, '{:.3f}')} | "
                         f"{_f(t.mean_r, '{:.2f}')} | {t.fallbacks} |")
    lines += ["", "## Scenarios", "", "| trial | start (x, y, yaw) | goal | along the trail (m) "
              "| straight (m) | of it on grass (m) | into the grass (m) | time limit (s) |",
              "|---|---|---|---|---|---|---|---|"]
    for sc in doc.scenarios:
        st, g = sc["start"], sc["goal"]
        lines.append(f"| {sc['index']} | ({st[0]:.1f}, {st[1]:.1f}, {st[2]:.2f}) | "
                     f"({g[0]:.1f}, {g[1]:.1f}) | {sc['route_m']:.1f} | {sc['straight_m']:.1f} "
                     f"| {sc['grass_m']:.1f} | {sc['depth_m']:.2f} | {sc['time_limit_s']:.0f} |")
    lines += ["", "## Paths", ""]
    for m in doc.methods:
        lines += [f"### {m.name}", "", f"![{m.name}]({figure_name(m.name)})", ""]
    return "\n".join(lines) + "\n"
