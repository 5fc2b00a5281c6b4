"""``demo/report.md``: the trainer's report, the dataset card, one gridmap snapshot per
environment, and the traction labels against the simulator's ground truth.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from ctl_data.atomic import atomic_write_text
from ctl_data.bags import open_bag
from ctl_data.bags.decode import stamp_ns
from ctl_data.contacts import DROP_REASONS as CONTACT_DROPS
from ctl_data.datasets import open_dataset
from ctl_data.tables import read_table

TRUTH_TOPIC = "/sim/traction"
# the card's "drops" also carries totals (pairs, samples, states, ...): show only the reasons
DROP_REASONS = (*CONTACT_DROPS, "no_snapshot", "split_guard", "split_snapshot")


def _truth(bag: Path) -> tuple[np.ndarray, np.ndarray]:
    ns, xi = [], []
    with open_bag(bag) as b:
        for _, _, _, msg in b.messages([TRUTH_TOPIC]):
            ns.append(stamp_ns(msg.header.stamp))
            xi.append((msg.vector.x, msg.vector.y))
    return np.asarray(ns, dtype=np.int64), np.asarray(xi, dtype=float).reshape(-1, 2)


def traction_vs_truth(bag: Path, extracted: Path, png: Path, title: str) -> dict[str, float]:
    """Plot smoothed and filtered xi against truth; RMSE over the states the label is for."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st = read_table(extracted / "states.parquet", "states").to_pydict()
    t_ns = np.asarray(st["stamp"], dtype=np.int64)
    tn, xi = _truth(bag)
    if len(tn) < 2 or len(t_ns) < 2:
        return {}
    truth = np.stack([np.interp(t_ns, tn, xi[:, i]) for i in range(2)], axis=1)
    t = (t_ns - t_ns[0]) / 1e9
    masks = [np.abs(np.asarray(st["v_cmd"])) >= 0.2, np.abs(np.asarray(st["w_cmd"])) >= 0.1]
    rmse: dict[str, float] = {}
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    for i, (axis, ax) in enumerate(zip(("x", "z"), axes, strict=False)):
        sm, fl = np.asarray(st[f"xi_{axis}"]), np.asarray(st[f"xi_{axis}_filt"])
        sd = np.sqrt(np.asarray(st[f"xi_{axis}_var"]))
        m = masks[i]
        if m.any():
            rmse[f"xi_{axis}_smoothed"] = float(np.sqrt(np.mean((sm[m] - truth[m, i]) ** 2)))
            rmse[f"xi_{axis}_filtered"] = float(np.sqrt(np.mean((fl[m] - truth[m, i]) ** 2)))
        rmse[f"xi_{axis}_states"] = int(m.sum())
        ax.plot(t, truth[:, i], color="black", lw=1.2, label="truth (/sim/traction)")
        ax.plot(t, fl, color="tab:orange", lw=0.8, alpha=0.8, label="EKF (filtered)")
        ax.plot(t, sm, color="tab:blue", lw=1.0, label="RTS (smoothed label)")
        ax.fill_between(t, sm - 2 * sd, sm + 2 * sd, color="tab:blue", alpha=0.15, lw=0)
        ax.scatter(t[~m], np.full((~m).sum(), ax.get_ylim()[0]), s=2, color="grey",
                   label="not scored (small command)")
        ax.set_ylabel(f"xi_{axis}")
    axes[0].legend(loc="upper right", fontsize=7, ncol=2)
    axes[1].set_xlabel("time (s)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)
    return rmse


def _card_section(card: dict[str, Any]) -> list[str]:
    md = [f"Dataset `{card['name']}`: pipeline `{card['pipeline_name']}` (hash "
          f"`{card['pipeline_hash']}`), split `{card['split']['split']}` "
          f"{'/'.join(str(f) for f in card['split']['fractions'])}, schema "
          f"v{card['schema_version']}.", ""]
    if any("rows" in e for e in card["envs"].values()):
        md += ["Rows per environment: extracted (state, snapshot) pairs, distinct rows after "
               "de-duplication (`dataset.dedupe`), the drives of each split (`bag`), and the "
               "share of test rows with an identical train row / a train state / a train state "
               "within 1 s:", "", "| env | extracted | distinct | train / val / test drives | "
               "test shared with train |", "|---|---|---|---|---|"]
        for env, e in card["envs"].items():
            r, held = e.get("rows") or {}, (e.get("held_out") or {}).get("test") or {}
            sb = e.get("split_bags")
            drives = " / ".join(", ".join(sb[s]) for s in ("train", "val", "test")) if sb \
                else "–"
            shares = " / ".join(f"{100 * (held.get(k) or 0):.0f} %" for k in (
                "identical_in_train_share", "state_in_train_share", "near_train_share"))
            md.append(f"| {env} | {r.get('extracted', '–')} | {r.get('distinct', '–')} | "
                      f"{drives} | {shares} |")
        md.append("")
    vis = {k: v for k, v in card.items() if k in ("backbone", "encoder", "random_init",
                                                  "features", "visual")}
    if vis:
        md += [f"Visual features: `{json.dumps(vis, sort_keys=True)}`", ""]
    md += ["| env | bags | train | val | test | dropped (reason: count) |",
           "|---|---|---|---|---|---|"]
    for env, e in card["envs"].items():
        drops = ", ".join(f"{k}: {v}" for k, v in e["drops"].items()
                          if v and k in DROP_REASONS) or "–"
        md.append(f"| {env} | {', '.join(b['bag_id'] for b in e['bags'])} | "
                  f"{e['samples']['train']} | {e['samples']['val']} | {e['samples']['test']} | "
                  f"{drops} |")
    md += ["", "Mean (std) of the labels and of the front-left wheel's features per environment:",
           ""]
    cols = ["xi_x", "xi_z"] + [c for c in card["phi_columns"] if c.startswith("phi_fl_")]
    md += ["| env | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for env, e in card["envs"].items():
        f = e["features"]
        md.append(f"| {env} | " + " | ".join(
            f"{f[c]['mean']:.3f} ({f[c]['std']:.3f})" if c in f else "–" for c in cols) + " |")
    return md


def _trainer_section(run_dir: Path, figures: Path) -> tuple[list[str], list[str]]:
    text = (run_dir / "report.md").read_text()
    for png in run_dir.glob("*.png"):
        shutil.copy2(png, figures / png.name)
    text = re.sub(r"\]\(([^)/]+\.png)\)", r"](figures/\1)", text)
    lines = text.splitlines()[1:]  # drop the trainer's own title
    lines = [("#" + ln if ln.startswith("#") else ln) for ln in lines]
    summary: list[str] = []
    if "## What this shows" in text:
        part = text.split("## What this shows", 1)[1].split("\n## ", 1)[0]
        summary = [ln for ln in part.strip().splitlines() if ln.strip()]
    return lines, summary


def _nav_section(nav: Path, out: Path) -> list[str]:
    """nav.md without its title, headings one level down, figures linked from the report."""
    text = (nav / "nav.md").read_text()
    rel = nav.relative_to(out) if nav.is_relative_to(out) else nav
    text = re.sub(r"\]\(([^)/]+\.png)\)", lambda m: f"]({rel / m.group(1)})", text)
    return [("#" + ln if ln.startswith("#") else ln) for ln in text.splitlines()[1:]]


def write_report(out: Path, envs: list[str], bags: Path, work: Path, data: Path, run_dir: Path,
                 steps: list[dict[str, Any]], nav: Path | None = None,
                 names: list[str] | None = None, map_at: float = 60.0) -> Path:
    """``out/report.md``; ``names``: the bag shown per environment (default the environment's
    name: ``bags/<name>.mcap``, extracted in ``work/<name>``), its map ``map_at`` s in."""
    from ctl_data.maps import show_map

    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    card = open_dataset(data).card
    trainer, summary = _trainer_section(run_dir, figures)
    md = ["# ctl demo: continual traversability learning on five simulated environments", ""]
    md += ["<!-- summary -->", *(summary or ["(the trainer wrote no summary)"]), "", ""]
    random = any("random" in json.dumps(v).lower() for k, v in card.items()
                 if k in ("backbone", "visual", "random_init"))
    if random:
        md += ["> Visual features come from a **randomly initialised** ViT-S/14 (`random-vit`): "
               "no DINOv2 weights can be downloaded here. Point `visual.weights` at a local "
               "DINOv2 download for real features.", ""]
    md += ["## What ran", "", "| step | command | seconds |", "|---|---|---|"]
    for s in steps:
        secs = "skipped (up to date)" if s.get("skipped") else f"{s['seconds']}"
        md.append(f"| {s['step']} | `{s['command']}` | {secs} |")
    md += ["", "## Continual learning", "", *trainer]
    if nav is not None and (nav / "nav.md").exists():
        md += ["", "## Closed-loop navigation (paper Table IV)", "", *_nav_section(nav, out)]
    md += ["", "## Dataset", "", *_card_section(card)]
    md += ["", "## Gridmaps", "",
           "One 2 Hz local snapshot per environment (of its first drive), halfway through it: "
           "elevation, variance, validity, geometric traversability and the three visual "
           "latents, with the "
           "robot and its four wheel contact points.", ""]
    rmse_rows = []
    for i, (env, name) in enumerate(zip(envs, names or envs, strict=True)):
        ext = work / name
        png = figures / f"map_{env}.png"
        try:
            show_map(ext, f"+{map_at:g}", png)
            md += [f"### d{i + 1}: {env}", "", f"![map {env}](figures/{png.name})", ""]
        except Exception as err:  # a missing map must not hide the rest of the report
            md += [f"### d{i + 1}: {env}", "", f"(no map: {err})", ""]
        tpng = figures / f"traction_{env}.png"
        r = traction_vs_truth(bags / f"{name}.mcap", ext, tpng, f"d{i + 1} {env}: traction")
        if r:
            rmse_rows.append((env, r))
    md += ["## Traction labels against the simulator's truth", "",
           "RMSE over states with |v_cmd| >= 0.2 (xi_x) and |w_cmd| >= 0.1 (xi_z):", "",
           "| env | xi_x smoothed | xi_x filtered | xi_z smoothed | xi_z filtered |",
           "|---|---|---|---|---|"]
    for env, r in rmse_rows:
        md.append(f"| {env} | {r.get('xi_x_smoothed', float('nan')):.3f} | "
                  f"{r.get('xi_x_filtered', float('nan')):.3f} | "
                  f"{r.get('xi_z_smoothed', float('nan')):.3f} | "
                  f"{r.get('xi_z_filtered', float('nan')):.3f} |")
    md.append("")
    for env, _ in rmse_rows:
        md += [f"![traction {env}](figures/traction_{env}.png)", ""]
    return atomic_write_text(out / "report.md", "\n".join(md) + "\n")
