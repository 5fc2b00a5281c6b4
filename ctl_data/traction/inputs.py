"""Odometry and command arrays -> clean, segmented inputs on the traction filter clock.

Pure numpy over the rows the orchestrator decoded; no bag access. What happens to bad input:

- **NaN / inf rows** (any column) are skipped and counted per topic; more than
  ``traction.max_bad_fraction`` of a topic's messages is a :class:`MessageError` naming the
  topic key and the first bad stamp.
- **Time going backwards** by less than ``traction.max_gap`` (out-of-order delivery, stamp
  jitter) is repaired by a stable sort and counted; by more than ``max_gap`` it is a clock reset
  (e.g. a simulator restarted inside one recording) and refused with the stamp: states of two
  time bases cannot share one table keyed by stamp. Repeated stamps keep the first message.
- **Jumps forward** by more than ``max_gap`` split the recording into segments; each segment is
  filtered and smoothed on its own (``segment`` column), the splits are listed in the stats.
  Segments shorter than one filter step are dropped and counted.
- **Commands** are held (zero-order hold) on the filter clock; one older than
  ``traction.stale_cmd_timeout`` (or none yet) is ``cmd_stale`` and counts as zero unless the
  robot keeps moving on it (``stale_cmd_hold``); saturation, dead time and lag: the drive model
  of :mod:`ctl_data.traction.command`, so slow acceleration is not mistaken for slip. The table
  keeps the command in effect itself (``v_cmd, w_cmd``).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np

from ctl_data.errors import MessageError, StageError
from ctl_data.traction.command import DriveModel, drive_commands

NS = 1_000_000_000


@dataclass(frozen=True)
class Segment:
    """One gap-free stretch of odometry resampled to the filter clock (n states)."""

    stamp: np.ndarray  # (n,) int64 ns
    pose: np.ndarray  # (n, 3) x, y, yaw unwrapped
    body_vel: np.ndarray  # (n, 2) body vx, wz
    cmd: np.ndarray  # (n, 2) the command in effect (zero when stale and not held)
    cmd_stale: np.ndarray  # (n,) bool
    actuated: np.ndarray  # (n, 2) what the wheels follow: reached, delayed, lagged
    cmd_held: np.ndarray  # (n,) bool: stale, the last command kept (motion continued)
    saturated: np.ndarray  # (n, 2) bool: the command was cut to the reachable set


def check_shape(ns: np.ndarray, rows: np.ndarray, cols: int, what: str, source: str) -> None:
    if ns.ndim != 1 or rows.ndim != 2 or rows.shape != (ns.shape[0], cols):
        raise StageError(
            f"{source}: {what}: expected stamps (N,) and rows (N, {cols}), got "
            f"{ns.shape} and {rows.shape}"
        )


def finite_rows(
    ns: np.ndarray,
    rows: np.ndarray,
    key: str,
    topic: str,
    source: str,
    max_bad_fraction: float,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Drop rows with a NaN / inf value; refuse when more than ``max_bad_fraction`` are bad."""
    good = np.isfinite(rows).all(axis=1)
    n_bad = int((~good).sum())
    if n_bad and n_bad > max_bad_fraction * len(ns):
        first = int(ns[np.argmin(good)])
        raise MessageError(
            f"{source}: {key} {topic}: {n_bad} of {len(ns)} messages have NaN or infinite "
            f"values (first at stamp {first} ns), more than traction.max_bad_fraction="
            f"{max_bad_fraction:g}"
        )
    if not n_bad:
        return ns, rows, 0  # nothing to drop: no copy of a long series
    return ns[good], rows[good], n_bad


def ordered(
    ns: np.ndarray, rows: np.ndarray, key: str, topic: str, source: str, max_gap_ns: int
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Sort small out-of-order deliveries, drop repeated stamps, refuse a clock reset."""
    counts = {"reordered": 0, "duplicates": 0}
    if len(ns) < 2:
        return ns, rows, counts
    # A message earlier than everything seen before it by more than max_gap: clock reset.
    back = np.maximum.accumulate(ns)[:-1] - ns[1:]
    if (back > max_gap_ns).any():
        i = int(np.argmax(back > max_gap_ns)) + 1
        raise MessageError(
            f"{source}: {key} {topic}: time goes backwards by {back[i - 1] / NS:.3f} s at stamp "
            f"{int(ns[i])} ns (message {i}; more than traction.max_gap={max_gap_ns / NS:g} s): "
            f"the recording has two time bases (clock reset?); split the bag there"
        )
    if (back > 0).any():
        order = np.argsort(ns, kind="stable")
        counts["reordered"] = int((order != np.arange(len(ns))).sum())
        ns, rows = ns[order], rows[order]
    keep = np.ones(len(ns), bool)
    keep[1:] = ns[1:] != ns[:-1]
    counts["duplicates"] = int((~keep).sum())
    if not counts["duplicates"]:
        return ns, rows, counts  # nothing to drop: no copy of a long series
    return ns[keep], rows[keep], counts


def body_twist(odom: np.ndarray, twist_frame: str) -> np.ndarray:
    """(N, 6) odometry rows -> (N, 2) body-frame forward speed and yaw rate."""
    if twist_frame == "parent":
        c, s = np.cos(odom[:, 2]), np.sin(odom[:, 2])
        vx = c * odom[:, 3] + s * odom[:, 4]
    else:
        vx = odom[:, 3]
    return np.stack([vx, odom[:, 5]], axis=1)


def split_at_gaps(ns: np.ndarray, max_gap_ns: int) -> tuple[list[slice], list[dict[str, Any]]]:
    """Index ranges of gap-free stretches and a record of each split."""
    jumps = np.flatnonzero(np.diff(ns) > max_gap_ns) + 1
    bounds = [0, *jumps.tolist(), len(ns)]
    splits = [
        {"stamp": int(ns[j]), "after_stamp": int(ns[j - 1]), "gap_s": (ns[j] - ns[j - 1]) / NS}
        for j in jumps
    ]
    return [slice(a, b) for a, b in itertools.pairwise(bounds)], splits


def resample_segment(
    ns: np.ndarray,
    odom: np.ndarray,
    vel: np.ndarray,
    cmd_ns: np.ndarray,
    cmd: np.ndarray,
    dt_ns: int,
    drive: DriveModel,
) -> Segment | None:
    """Interpolate one stretch of odometry onto ``t0 + k dt``; the commands through the drive
    model (:func:`~ctl_data.traction.command.drive_commands`). None if < 1 step."""
    n = int((ns[-1] - ns[0]) // dt_ns) + 1
    if n < 2:
        return None
    stamp = ns[0] + dt_ns * np.arange(n, dtype=np.int64)
    t = (ns - ns[0]).astype(np.float64)
    tk = (stamp - ns[0]).astype(np.float64)
    yaw = np.unwrap(odom[:, 2])
    pose = np.stack([np.interp(tk, t, odom[:, 0]), np.interp(tk, t, odom[:, 1]),
                     np.interp(tk, t, yaw)], axis=1)
    body = np.stack([np.interp(tk, t, vel[:, 0]), np.interp(tk, t, vel[:, 1])], axis=1)
    d = drive_commands(stamp, cmd_ns, cmd, body, drive)
    return Segment(stamp, pose, body, d.held, d.stale, d.actuated, d.held_on, d.saturated)


def hold_commands(
    stamp: np.ndarray, cmd_ns: np.ndarray, cmd: np.ndarray, stale_ns: int
) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order hold of the latest command at or before each stamp; stale ones are zero."""
    idx = np.searchsorted(cmd_ns, stamp, side="right") - 1
    have = idx >= 0
    safe = np.where(have, idx, 0)
    fresh = have & (stamp - cmd_ns[safe] <= stale_ns) if len(cmd_ns) else have
    held = np.where(fresh[:, None], cmd[safe] if len(cmd_ns) else 0.0, 0.0)
    return held, ~fresh


def actuator_response(
    stamp: np.ndarray,
    cmd_ns: np.ndarray,
    cmd: np.ndarray,
    stale_ns: int,
    tau: tuple[float, float],
) -> np.ndarray:
    """The held command (zero once stale) through first-order lags ``tau = (tau_v, tau_w)`` s,
    sampled at ``stamp``; exact for a piecewise-constant input, starting at rest."""
    # Input events: each command, and a drop to zero where the next one is late (stale).
    late = np.diff(cmd_ns, append=np.iinfo(np.int64).max) > stale_ns
    ev_ns = np.concatenate([cmd_ns, cmd_ns[late] + stale_ns])
    ev_val = np.concatenate([cmd, np.zeros((int(late.sum()), 2))])
    order = np.argsort(ev_ns, kind="stable")
    ev_ns, ev_val = ev_ns[order], ev_val[order]
    # Walk the merged time line: between two instants the input is the last event's value.
    times = np.concatenate([ev_ns, stamp])
    is_state = np.concatenate([np.zeros(len(ev_ns), bool), np.ones(len(stamp), bool)])
    order = np.argsort(times, kind="stable")  # events first at equal stamps (ZOH: side=right)
    times, is_state = times[order], is_state[order]
    value = np.concatenate([ev_val, np.zeros((len(stamp), 2))])[order]
    rate = np.array([1.0 / t if t > 0 else 0.0 for t in tau])  # tau 0: replaced below
    dts = np.diff(times, prepend=times[0]).astype(np.float64) / NS
    decay = np.exp(-dts[:, None] * rate[None, :]).tolist()
    out = np.empty((len(stamp), 2))
    a = [0.0, 0.0]
    u = [0.0, 0.0]
    j = 0
    for i, (state, val) in enumerate(zip(is_state.tolist(), value.tolist(), strict=True)):
        e = decay[i]
        a = [u[0] + (a[0] - u[0]) * e[0], u[1] + (a[1] - u[1]) * e[1]]
        if state:
            out[j] = a
            j += 1
        else:
            u = val
    if not all(tau):
        held, _ = hold_commands(stamp, cmd_ns, cmd, stale_ns)
        for i, t in enumerate(tau):
            if t <= 0:
                out[:, i] = held[:, i]
    return out
