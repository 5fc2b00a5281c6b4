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
from ctl_data.nav.results import MethodResult, NavDocument, figure_name, moments_name
from ctl_data.sim.terrain import CLASS_NAMES, TERRAINS

if TYPE_CHECKING:
    from pathlib import Path

    from ctl_data.nav.config import NavConfig
    from ctl_data.nav.jobs import MapMoment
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


def _raster(mo: MapMoment, values: np.ndarray) -> tuple[np.ndarray, list[float]]:
    """Cell values on a grid (NaN where the map has no seen cell) and its extent."""
    res = mo.resolution
    ij = np.round((mo.cell_xy - mo.cell_xy.min(0)) / res).astype(int)
    grid = np.full(ij.max(0)[::-1] + 1, np.nan, np.float32)
    grid[ij[:, 1], ij[:, 0]] = values
    x0, y0 = mo.cell_xy.min(0)
    ext = [float(x0 - res / 2), float(x0 + res * (grid.shape[1] - 0.5)),
           float(y0 - res / 2), float(y0 + res * (grid.shape[0] - 0.5))]
    return grid, ext


def render_moments(dest: Path, m: MethodResult, moments: list[MapMoment],
                   scenarios: list[Scenario], cfg: NavConfig) -> None:
    """One PNG of what the robot believed in its first trial: per kept moment, the predicted
    traction xi_x and the cost's variance ratio r of every seen cell of its local map, with the
    path so far (solid), the rest of the path (dashed), the pose and the goal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    tr = m.trials[0]
    goal = next(sc.goal for sc in scenarios if sc.index == tr.trial)
    path = np.asarray(tr.path, np.float64).reshape(-1, 2)
    unit = cfg.cost.variance
    r_label = {"relative": "r = s2 / s2_ref (model's own reference)",
               "tau": "r = max(s2_ale + s2_epi) / tau", "epistemic": "r = max(s2_epi) / tau"}[unit]
    n = len(moments)
    fig, axes = plt.subplots(2, n, figsize=(4.0 * n, 7.6), squeeze=False)
    r_all = np.concatenate([mo.r for mo in moments])
    r_pos = r_all[r_all > 0]
    lo = float(np.percentile(r_pos, 1)) if len(r_pos) else 1e-3
    hi = max(float(r_all.max()) if len(r_all) else 1.0, lo * 10)
    for col, mo in enumerate(moments):
        for row, (vals, cmap, label) in enumerate((
                (mo.mu[:, 0], "viridis", "predicted xi_x (1 = no slip)"),
                (np.maximum(mo.r, lo), "magma", r_label))):
            ax = axes[row, col]
            grid, ext = _raster(mo, vals)
            cm = matplotlib.colormaps[cmap].copy()
            cm.set_bad("#d9d9d9")  # no seen cell: light grey, outside every colour of the map
            kw = ({"vmin": 0.0, "vmax": 1.1} if row == 0 else {"norm": LogNorm(lo, hi)})
            im = ax.imshow(np.ma.masked_invalid(grid), origin="lower", extent=ext, cmap=cm,
                           interpolation="nearest", **kw)
            k = min(mo.path_index, len(path) - 1)
            ax.plot(path[:k + 1, 0], path[:k + 1, 1], "-", color="red", lw=1.6)
            ax.plot(path[k:, 0], path[k:, 1], "--", color="red", lw=0.9, alpha=0.7)
            x, y, yaw = mo.pose
            ax.arrow(x, y, 0.6 * math.cos(yaw), 0.6 * math.sin(yaw), color="white",
                     head_width=0.2, length_includes_head=True)
            gx, gy = goal
            ax.plot([gx], [gy], "*", color="yellow", mec="k", ms=12)
            ax.set_xlim(ext[0], ext[1])
            ax.set_ylim(ext[2], ext[3])
            ax.set_aspect("equal")
            ax.set_title(f"t = {mo.t:.1f} s" if row == 0 else "", fontsize=9)
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
            fig.colorbar(im, ax=ax, shrink=0.75, label=label)
    fig.suptitle(f"{m.name}, trial {tr.trial}: what the controller read from its local map "
                 f"(grey: not seen)")
    fig.tight_layout()
    with atomic_path(dest) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    plt.close(fig)


def _f(v: float | None, fmt: str = "{:.2f}") -> str:
    return "-" if v is None else fmt.format(v)


def _ci(v: list[float], pct: bool = False) -> str:
    return (f"[{100 * v[0]:.0f}, {100 * v[1]:.0f}] %" if pct else f"[{v[0]:.2f}, {v[1]:.2f}]")


def _r_text(cost: dict) -> str:
    unit = cost.get("variance", "relative")
    tau = "the checkpoint's tau" if cost.get("tau") is None else f"tau = {cost['tau']}"
    if unit == "tau":
        return (f"r = the largest predicted variance of xi_x, xi_z (aleatoric + epistemic, "
                f"z-units) over {tau}, the recall filter's threshold for 'unfamiliar'")
    if unit == "epistemic":
        return f"r = the largest predicted epistemic variance (z-units) over {tau}"
    return (f"r = predicted variance over the model's own reference variance (the "
            f"{cost['reference_quantile']} quantile of its predictions on "
            f"{cost['reference_env']}'s training samples)")


def _table_lines(doc: NavDocument) -> list[str]:
    """The ranking and Table IV over seeds, then proposed's paired comparisons."""
    if not doc.table:
        return []
    lines = ["## Ranking", "", *[f"- {r}" for r in doc.ranking], "",
             "## Table IV over training seeds and trials", "",
             "Rates over every (seed, trial) of a method; 95 % intervals: two-stage bootstrap "
             "(seeds, then the shared start/goal pairs, resampled: keeps a model's trials "
             "together, but is a point at a rate of 0 or 1) and Wilson (trials taken as "
             "independent: too narrow when seeds differ). The ranking uses the hull of both.",
             "",
             "| method | seeds | trials per seed | goal reached | bootstrap | Wilson | OoD avoided "
             "| bootstrap | Wilson | path on OoD | bootstrap | time to goal (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in doc.table:
        seeds = "-" if r.seeds == [None] else str(len(r.seeds))
        lines.append(
            f"| {r.group} | {seeds} | {r.trials} | {r.goal.k}/{r.goal.n} ({r.goal.rate:.2f}) | "
            f"{_ci(r.goal.bootstrap)} | {_ci(r.goal.wilson)} | {r.ood_avoided.k}/"
            f"{r.ood_avoided.n} ({r.ood_avoided.rate:.2f}) | {_ci(r.ood_avoided.bootstrap)} | "
            f"{_ci(r.ood_avoided.wilson)} | {100 * r.mean_ood_fraction:.0f} % | "
            f"{_ci(r.ood_fraction_bootstrap, True)} | {_f(r.mean_time_to_goal_s, '{:.1f}')} |")
    if doc.comparisons:
        lines += ["", f"## Paired comparisons of {doc.comparisons[0].a}", "",
                  "The same (seed, pair) trials; a reference meets every seed on its pair. "
                  "Binary measures: exact McNemar test on the discordant pairs (a only / b "
                  "only); the OoD path fraction: exact sign-flip permutation test. p-values are "
                  "not corrected for the number of tests.", "",
                  "| against | measure | pairs | a | b | a only | b only | test | p |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for c in doc.comparisons:
            lines.append(f"| {c.b} | {c.measure} | {c.pairs} | {c.a_mean:.2f} | "
                         f"{c.b_mean:.2f} | {'-' if c.a_only is None else c.a_only} | "
                         f"{'-' if c.b_only is None else c.b_only} | {c.test} | {c.p:.3g} |")
    return [*lines, ""]


def render_markdown(doc: NavDocument) -> str:
    """nav.md: what ran, the ranking and Table IV over seeds, per model, the means, the
    per-trial rows, the figures."""
    c = doc.config
    lines = [
        f"# Closed-loop navigation in `{doc.env}` (ctl {doc.ctl_version})",
        "",
        f"{doc.trials} trial(s) per model, seed {doc.seed}, world seed {doc.world_seed}, "
        f"pipeline `{doc.pipeline}`. MPPI with {c['mppi']['rollouts']} rollouts, horizon "
        f"{c['mppi']['horizon']} x {c['mppi']['dt']} s; stage cost w1 Goal + w2 max(0, r - 1) + "
        f"w3 |1 - mu| + c_u f with w1 = {c['cost']['w_goal']}, w2 = {c['cost']['w_variance']}, "
        f"w3 = {c['cost']['w_slip']}, c_u = {c['cost']['unseen']}; {_r_text(c['cost'])}, "
        "unseen cells priced as the most uncertain seen cell of the map (docs/navigation.md). "
        "Each start and "
        f"goal lies on the asphalt, the straight line between them crosses grass "
        f"({', '.join(c['scenario']['ood_classes'])}: never driven while recording, out of "
        f"distribution). Goal reached: within {c['scenario']['goal_radius']} m before the "
        f"trial's time limit. OoD avoided: the robot's centre never on grass.",
        "",
        "References: `oracle` drives with the simulator's true (noise-free) traction law under "
        "its wheels (upper bound), `constant` with mu = 1 and no variance (lower bound).",
        "",
        *_table_lines(doc),
        "## Per model: trials out of " + str(doc.trials),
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
        "units); r = the cost's variance ratio there (1 = the threshold of the cost's "
        "variance term).",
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
                  "Mean variance ratio r the model gives the seen cells of its online map "
                  "(all four wheels on the cell, state inputs at their training mean), over the "
                  "control steps and trials, by the simulator's class of the cell "
                  f"({', '.join(doc.config['scenario']['ood_classes'])}: never driven while "
                  "recording). r = 1: the threshold of the cost's variance term.", "",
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
        if m.name in (doc.pictured or []):
            lines += [f"![{m.name}: its map]({moments_name(m.name)})", ""]
    return "\n".join(lines) + "\n"
