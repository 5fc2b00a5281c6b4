"""What the wheels were asked to do: the recorded commands -> the input the traction filter follows.

Pure numpy on the filter clock; the traction stage (:mod:`ctl_data.traction.estimator`) calls
:func:`drive_commands` per segment. Four things stand between a command message and the motion
a robot on perfect ground would make (each measured per bag by
:mod:`ctl_data.traction.quality` and set by ``init-pipeline``):

- **Stale commands** (``traction.stale_cmd_timeout``, ``stale_cmd_hold``): a command older than
  the timeout counts as zero, unless the robot keeps moving on it. Many drivers (the Neato's, a
  teleop node that publishes only while a key is held) execute the last command until the next
  one; zeroing it while the robot keeps turning labels that motion as a zero command. With
  ``stale_cmd_hold`` the last command stays in effect, per axis, while the measured motion of
  that axis goes on in its direction (beyond ``deadband``), checked from ``timeout + delay``
  after the command on; from the first state where it stops, the command is zero. Such states
  are ``cmd_held``: the command is inferred from the motion continuing (a robot that stops
  there gets a zero command, not a traction of 0: the bag cannot tell the two apart).
- **Saturation** (``traction.reachable_v/_w``, ``reachable_shape``): a command beyond what the
  drive can do is scaled into the reachable set. ``wheels``: ``|v| / v_max + |w| / w_max <= 1``,
  a differential drive whose wheel speeds are capped (``v +- w b <= v_max``, ``w_max = v_max /
  b``), scaled as a whole so the curvature is kept; ``axes``: each axis clipped on its own.
  An axis whose command is cut by more than :data:`SATURATION_CUT` is ``saturated``.
- **Dead time** (``traction.actuator_delay_v/_w``): the wheels follow the command that late.
- **First-order lag** (``traction.actuator_tau_v/_w``): then through ``1 / (tau s + 1)``,
  evaluated exactly on the piecewise-constant input.

The table keeps the command in effect at the state (``v_cmd, w_cmd``: as recorded, zero once
stale and not held); the filter follows :attr:`Drive.actuated`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ctl_data.config import TractionConfig

#: An axis whose command the reachable set cuts by more than this fraction is ``saturated``.
SATURATION_CUT = 0.05
NS = 1_000_000_000


@dataclass(frozen=True)
class DriveModel:
    """The drive between command and motion (see the module doc); per axis ``(v, w)``."""

    stale_ns: int
    hold: bool = False
    deadband: float = 0.05
    delay: tuple[float, float] = (0.0, 0.0)  # s
    tau: tuple[float, float] = (0.0, 0.0)  # s
    reach: tuple[float | None, float | None] = (None, None)  # m/s, rad/s; None: unlimited
    shape: str = "wheels"

    @classmethod
    def from_config(cls, t: TractionConfig) -> DriveModel:
        return cls(int(round(t.stale_cmd_timeout * NS)), t.stale_cmd_hold, t.deadband,
                   (t.actuator_delay_v, t.actuator_delay_w), (t.actuator_tau_v, t.actuator_tau_w),
                   (t.reachable_v, t.reachable_w), t.reachable_shape)


@dataclass(frozen=True)
class Drive:
    """The commands of one segment on the filter clock (n states)."""

    held: np.ndarray  # (n, 2) the command in effect (as recorded; zero when stale, not held)
    stale: np.ndarray  # (n,) no command within the timeout
    held_on: np.ndarray  # (n,) stale, but the last command kept on an axis (motion continued)
    actuated: np.ndarray  # (n, 2) what the wheels follow: reached, delayed, lagged
    saturated: np.ndarray  # (n, 2) the command driving the wheels now was cut by the reach


def reached(cmd: np.ndarray, reach: tuple[float | None, float | None],
            shape: str = "wheels") -> np.ndarray:
    """Commands ``(M, 2)`` scaled into the reachable set (see the module doc)."""
    out = np.array(cmd, dtype=np.float64, copy=True)
    lim = [math.inf if r is None else float(r) for r in reach]
    if shape == "axes":
        for a in (0, 1):
            out[:, a] = np.clip(out[:, a], -lim[a], lim[a])
        return out
    load = np.abs(out[:, 0]) / lim[0] + np.abs(out[:, 1]) / lim[1]
    return out / np.maximum(load, 1.0)[:, None]


def zoh(t: np.ndarray, ev_ns: np.ndarray, ev_val: np.ndarray) -> np.ndarray:
    """The last event value at or before each ``t`` (0 before the first event)."""
    idx = np.searchsorted(ev_ns, t, side="right") - 1
    return np.where(idx >= 0, ev_val[np.maximum(idx, 0)], 0.0) if len(ev_ns) else \
        np.zeros(len(t))


def first_order(t: np.ndarray, ev_ns: np.ndarray, ev_val: np.ndarray, tau: float) -> np.ndarray:
    """A piecewise-constant input (events, from rest) through ``1 / (tau s + 1)``, at ``t``
    (sorted); exact between events. ``tau`` 0: the input itself."""
    if tau <= 0:
        return zoh(t, ev_ns, ev_val)
    times = np.concatenate([ev_ns, t])
    is_state = np.concatenate([np.zeros(len(ev_ns), bool), np.ones(len(t), bool)])
    order = np.argsort(times, kind="stable")  # events first at equal stamps (ZOH: side=right)
    times, is_state = times[order], is_state[order]
    value = np.concatenate([ev_val, np.zeros(len(t))])[order]
    decay = np.exp(-np.diff(times, prepend=times[0]).astype(np.float64) / NS / tau).tolist()
    out = []
    a = u = 0.0
    for state, val, e in zip(is_state.tolist(), value.tolist(), decay, strict=True):
        a = u + (a - u) * e
        if state:
            out.append(a)
        else:
            u = val
    return np.asarray(out, dtype=np.float64)


def input_events(stamp: np.ndarray, cmd_ns: np.ndarray, cmd: np.ndarray, vel: np.ndarray,
                 m: DriveModel) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per axis, the raw input events: each command, and a drop to zero in each gap longer
    than the timeout (at the timeout, or where the motion stops when ``hold``)."""
    late = np.flatnonzero(np.diff(cmd_ns, append=np.iinfo(np.int64).max) > m.stale_ns)
    times, values = [], []
    for a in (0, 1):
        drops = []
        d_ns = int(round(m.delay[a] * NS))
        for i in late.tolist():
            drop = int(cmd_ns[i]) + m.stale_ns + 1  # still fresh at exactly the timeout
            u = float(cmd[i, a])
            if m.hold and abs(u) >= m.deadband:
                end = int(cmd_ns[i + 1]) if i + 1 < len(cmd_ns) else np.iinfo(np.int64).max
                k0, k1 = np.searchsorted(stamp, [drop + d_ns, end])
                if k0 >= len(stamp):  # the segment ends before the check: keep the command
                    drop = end
                else:
                    v = vel[k0:k1, a] * math.copysign(1.0, u)
                    stop = np.flatnonzero(v < m.deadband)
                    drop = end if not stop.size else \
                        max(drop, int(stamp[k0 + stop[0]]) - d_ns)
            if drop < (int(cmd_ns[i + 1]) if i + 1 < len(cmd_ns) else np.iinfo(np.int64).max):
                drops.append(drop)
        ev_ns = np.concatenate([cmd_ns, np.asarray(drops, np.int64)])
        ev_val = np.concatenate([cmd[:, a], np.zeros(len(drops))])
        order = np.argsort(ev_ns, kind="stable")
        times.append(ev_ns[order])
        values.append(ev_val[order])
    return times, values


def drive_commands(stamp: np.ndarray, cmd_ns: np.ndarray, cmd: np.ndarray, vel: np.ndarray,
                   m: DriveModel) -> Drive:
    """The commands of one segment on its filter clock ``stamp`` (n,), given the measured body
    velocity ``vel`` (n, 2) there (for ``hold``); see the module doc."""
    n = len(stamp)
    if not len(cmd_ns):
        z = np.zeros((n, 2))
        return Drive(z, np.ones(n, bool), np.zeros(n, bool), z, np.zeros((n, 2), bool))
    idx = np.searchsorted(cmd_ns, stamp, side="right") - 1
    fresh = (idx >= 0) & (stamp - cmd_ns[np.maximum(idx, 0)] <= m.stale_ns)
    times, values = input_events(stamp, cmd_ns, cmd, vel, m)
    held = np.stack([zoh(stamp, times[a], values[a]) for a in (0, 1)], axis=1)
    held_on = ~fresh & (np.abs(held) > 0).any(axis=1)
    # the reach acts on both axes at once: on the merged time line of both axes' events
    merged = np.unique(np.concatenate(times))
    raw = np.stack([zoh(merged, times[a], values[a]) for a in (0, 1)], axis=1)
    cut = reached(raw, m.reach, m.shape) if any(r is not None for r in m.reach) else raw
    actuated = np.empty((n, 2))
    saturated = np.zeros((n, 2), bool)
    for a in (0, 1):
        d_ns = int(round(m.delay[a] * NS))
        actuated[:, a] = first_order(stamp, merged + d_ns, cut[:, a], m.tau[a])
        if cut is not raw:
            r, c = zoh(stamp - d_ns, merged, raw[:, a]), zoh(stamp - d_ns, merged, cut[:, a])
            saturated[:, a] = (np.abs(r) >= m.deadband) & \
                (np.abs(r - c) > SATURATION_CUT * np.abs(r))
    return Drive(held, ~fresh, held_on, actuated, saturated)
