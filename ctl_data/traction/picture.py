"""``ctl-data show-labels DIR``: a picture of what the traction labels measured.

Two columns (forward speed and yaw rate), three rows over time: the command as recorded
(``v_cmd``), the command the filter follows (``v_drive``: reached, delayed, lagged) and the
measured velocity (``vx``); the label ``xi`` (smoothed, with its 2-sigma band, and the EKF's
filtered estimate) against 1; and which flags are set. Flagged stretches are shaded in every
row: saturated (orange), command held while the robot kept moving (blue), stale command taken
as zero (grey), excluded from the samples (red); states where the axis is not observed (the
command in the dead-band) are hatched out of the label row. matplotlib is imported only here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ctl_data.errors import OutputError

NS = 1e9
#: flag column (or expression) -> (colour, legend text)
SHADES = {
    "saturated": ("tab:orange", "saturated (command beyond the reachable set)"),
    "cmd_held": ("tab:blue", "stale command held (the robot kept moving)"),
    "stale_zero": ("0.5", "stale command taken as zero"),
    "excluded": ("tab:red", "excluded from the samples"),
}


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges [a, b) where ``mask`` is true."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.flatnonzero(np.diff(m.astype(np.int8)))
    return list(zip(d[0::2].tolist(), d[1::2].tolist(), strict=True))


def _shade(ax: Any, t: np.ndarray, mask: np.ndarray, colour: str, alpha: float = 0.18) -> None:
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.1
    for a, b in _runs(mask):
        ax.axvspan(t[a] - dt / 2, t[b - 1] + dt / 2, color=colour, alpha=alpha, lw=0)


def label_flags(s: dict[str, np.ndarray], axis: int) -> dict[str, np.ndarray]:
    """The shaded flags of one axis (0: x, 1: z) of a states table given as columns."""
    sat = s["saturated_x"] if axis == 0 else s["saturated_z"]
    return {"saturated": sat, "cmd_held": s["cmd_held"],
            "stale_zero": s["cmd_stale"] & ~s["cmd_held"], "excluded": s["excluded"]}


def show_labels(out_dir: Path, png: Path) -> dict[str, Any]:
    """Draw ``out_dir/states.parquet`` to ``png``; returns what was drawn (states, seconds,
    per axis the share of states under each flag).

    Raises:
        OutputError: ``out_dir`` has no states table (run ``ctl-data extract`` first), or the
            picture cannot be written.
    """
    from ctl_data.tables import read_table

    path = Path(out_dir) / "states.parquet"
    if not path.is_file():
        raise OutputError(f"{out_dir}: no states.parquet (the traction labels): run ctl-data "
                          "extract BAG --out DIR first")
    table = read_table(path, "states")
    s = {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}
    if not len(s["stamp"]):
        raise OutputError(f"{path}: no states to draw")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    t = (s["stamp"] - s["stamp"][0]) / NS
    fig, axes = plt.subplots(3, 2, figsize=(14, 8.5), sharex=True,
                             gridspec_kw={"height_ratios": [3, 3, 1]})
    drawn: dict[str, Any] = {"states": int(len(t)), "seconds": round(float(t[-1]), 2)}
    for a, (name, unit, cmd, drive, meas, xi, obs) in enumerate((
            ("forward speed", "m/s", "v_cmd", "v_drive", "vx", "xi_x", "observable_x"),
            ("yaw rate", "rad/s", "w_cmd", "w_drive", "wz", "xi_z", "observable_z"))):
        flags = label_flags(s, a)
        top, mid, low = axes[0, a], axes[1, a], axes[2, a]
        for ax in (top, mid, low):
            for key, m in flags.items():
                _shade(ax, t, m, SHADES[key][0])
        top.plot(t, s[cmd], color="k", lw=1, drawstyle="steps-post", label=f"{cmd} (recorded)")
        if drive in s:
            top.plot(t, s[drive], color="tab:purple", lw=1.2, label=f"{drive} (followed)")
        top.plot(t, s[meas], color="tab:green", lw=1.2, label=f"{meas} (measured)")
        top.set_ylabel(f"{name} ({unit})")
        top.legend(loc="upper right", fontsize=8)
        top.set_title(f"{name}: command, followed command and measured motion")
        sd = 2 * np.sqrt(np.maximum(s[f"{xi}_var"], 0))
        mid.fill_between(t, s[xi] - sd, s[xi] + sd, color="tab:green", alpha=0.2, lw=0,
                         label="2 sigma")
        mid.plot(t, s[xi], color="tab:green", lw=1.4, label=f"{xi} (label, smoothed)")
        mid.plot(t, s[f"{xi}_filt"], color="tab:olive", lw=0.8, ls="--", label="EKF (filtered)")
        mid.axhline(1.0, color="k", lw=0.6, ls=":")
        _shade(mid, t, ~s[obs], "white", alpha=0.7)  # not observed: the label is not a label
        mid.set_ylim(-0.2, 2.0)
        mid.set_ylabel(xi)
        mid.legend(loc="upper right", fontsize=8)
        rows = list(flags)
        for i, key in enumerate(rows):
            low.fill_between(t, i, i + np.asarray(flags[key], float) * 0.8, step="mid",
                             color=SHADES[key][0], lw=0)
        low.set_yticks(np.arange(len(rows)) + 0.4, rows, fontsize=8)
        low.set_xlabel("time from the first state (s)")
        drawn[xi] = {k: round(float(np.mean(m)), 4) for k, m in flags.items()}
    fig.legend(handles=[Patch(color=c, alpha=0.4, label=txt) for c, txt in SHADES.values()],
               loc="lower center", ncol=4, fontsize=8)
    fig.suptitle(f"traction labels of {Path(out_dir).name} (not observed: faded)")
    fig.tight_layout(rect=(0, 0.04, 1, 0.97))
    try:
        png.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(png, dpi=110)
    except OSError as err:
        raise OutputError(f"{png}: cannot write the picture: {err}") from err
    finally:
        plt.close(fig)
    return drawn
