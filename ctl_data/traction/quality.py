"""Label quality measured from a bag: how the drive between command and motion behaves.

Pure numpy over the odometry and command arrays (the same ones the traction stage reads).
``init-pipeline`` writes what :func:`measure_drive` finds into the pipeline (with the evidence
as comments) and ``extract`` runs it again on every bag and says where the bag disagrees with
the pipeline (:func:`drive_warnings`). What is measured, each on the bag's own odometry stamps:

- **Reachable set** (``traction.reachable_v/_w``, ``reachable_shape``): on *steady* stretches
  (the command, delayed, unchanged for :data:`STEADY_S`), the measured motion against the
  command scaled into a candidate reachable set (:func:`~ctl_data.traction.command.reached`),
  over a grid of limits and both shapes, against no limit at all. A limit is reported only
  where it explains the bag clearly better (:data:`REACH_GAIN`) and cuts at least
  :data:`REACH_MIN_SHARE` of the steady moving states, whose motion lies on its boundary (a
  plateau, :data:`REACH_MAX_SPREAD`). Assumes the bag was driven on good ground
  (a flat floor): a bag with uniform slip everywhere cannot be told from a slower robot.
- **Dead time and first-order lag** per axis (``actuator_delay_*``, ``actuator_tau_*``): the pair
  on a grid that best aligns the (reached) command with the measured velocity, with a free gain
  (the traction), by least squares; reported only where it lowers the error by
  :data:`LAG_GAIN` against no lag.
- **Stale commands** (``stale_cmd_hold``): in each command gap longer than
  ``stale_cmd_timeout`` after a moving command, whether the robot was still moving that way
  ``timeout + delay`` after the command (it executes its last command) or had stopped.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy.signal import lfilter

from ctl_data.config import TractionConfig
from ctl_data.traction.command import NS, DriveModel, input_events, reached, zoh

#: Grid of the dead times and time constants tried, s.
DELAYS = tuple(round(0.02 * i, 2) for i in range(51))
TAUS = (0.0, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.6, 0.8)
#: A lag is reported where it lowers the RMS error of the fit to at most this share of no lag's.
LAG_GAIN = 0.8
#: The command is steady where it has not changed for this long (after its delay), s.
STEADY_S = 0.4
#: A reachable set is reported where its robust error is at most this share of no limit's ...
REACH_GAIN = 0.3
#: ... and it cuts at least this share of the steady moving states ...
REACH_MIN_SHARE = 0.05
#: ... and the motion of the states it cuts lies on its boundary: their median distance from
#: it, relative to the reached command, is at most this (a plateau: the drive's limit; traction
#: that varies with the ground scatters the motion below the commands instead).
REACH_MAX_SPREAD = 0.2
#: The fits read at most this many states (evenly spaced), to stay well under a second per bag.
MAX_FIT_STATES = 3000
#: The fit reads at most this many seconds of the bag (from its first command).
FIT_WINDOW_S = 600.0
GRID_S = 0.01


@dataclass(frozen=True)
class AxisLag:
    """The dead time and time constant that best align command and motion on one axis."""

    delay: float
    tau: float
    gain: float  # the least-squares traction of the fit
    rms: float  # of the best fit
    rms_no_lag: float  # of the fit with no lag
    samples: int

    @property
    def found(self) -> bool:
        return self.samples > 0 and self.rms < LAG_GAIN * self.rms_no_lag


@dataclass(frozen=True)
class Reach:
    """The reachable set that best explains the steady motion (None: no limit)."""

    v: float | None
    w: float | None
    shape: str
    cut_share: float  # of the steady moving states the set cuts
    err: float  # robust error (normalised) of this set
    err_no_limit: float
    steady: int  # steady moving states compared
    cmd_max: tuple[float, float]  # largest |v|, |w| commanded
    meas_max: tuple[float, float]  # 95th percentile of |vx|, |wz| measured on steady states
    plateau_spread: float = math.nan  # median relative distance of the cut states from the set


@dataclass(frozen=True)
class Holding:
    """Command gaps longer than the timeout after a moving command, and what the robot did."""

    gaps: int
    kept_moving: int
    stopped: int

    @property
    def hold(self) -> bool | None:
        """Whether the robot executes its last command (None: no gap to tell)."""
        if not self.kept_moving + self.stopped:
            return None
        return self.kept_moving > self.stopped


@dataclass(frozen=True)
class DriveEvidence:
    """What :func:`measure_drive` found (see the module doc)."""

    lag: tuple[AxisLag, AxisLag]
    reach: Reach
    holding: Holding
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["lag"] = [{**asdict(a), "found": a.found} for a in self.lag]
        d["holding"] = {**asdict(self.holding), "hold": self.holding.hold}
        return d


def _clean(ns: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ok = np.isfinite(rows).all(axis=1)
    ns, rows = ns[ok], rows[ok]
    order = np.argsort(ns, kind="stable")
    ns, rows = ns[order], rows[order]
    keep = np.ones(len(ns), bool)
    keep[1:] = ns[1:] != ns[:-1]
    return ns[keep], rows[keep]


def _median3(y: np.ndarray) -> np.ndarray:
    """A running median of 3 samples (odometry twists have single-sample spikes)."""
    if len(y) < 3:
        return y
    out = y.copy()
    out[1:-1] = np.median(np.stack([y[:-2], y[1:-1], y[2:]]), axis=0)
    return out


def _fit_lag(t: np.ndarray, y: np.ndarray, grid: np.ndarray, u: np.ndarray) -> AxisLag:
    """Best (delay, tau) on the grid: ``y(t) ~ g * lag(u)(t - delay)``."""
    best: tuple[float, float, float, float] | None = None
    no_lag = math.nan
    pos = (t - grid[0]) / GRID_S  # the uniform grid: interpolation by index
    for tau in TAUS:
        if tau > 0:
            e = math.exp(-GRID_S / tau)
            a = lfilter([0.0, 1.0 - e], [1.0, -e], u)
        else:
            a = u
        for d in DELAYS:
            x = pos - d / GRID_S
            i = np.clip(np.floor(x).astype(np.int64), 0, len(a) - 2)
            f = np.clip(x - i, 0.0, 1.0)
            p = np.where(x < 0, 0.0, a[i] * (1 - f) + a[i + 1] * f)
            den = float(p @ p)
            g = float(p @ y) / den if den > 0 else 0.0
            rms = float(np.sqrt(np.mean((y - g * p) ** 2)))
            if tau == 0 and d == 0:
                no_lag = rms
            if best is None or rms < best[0] - 1e-12:
                best = (rms, d, tau, g)
    assert best is not None
    return AxisLag(best[1], best[2], round(best[3], 4), round(best[0], 5), round(no_lag, 5),
                   len(t))


def _steady(t: np.ndarray, ev_ns: list[np.ndarray], ev_val: list[np.ndarray],
            delay: tuple[float, float]) -> np.ndarray:
    """States whose delayed command (both axes) has not changed for :data:`STEADY_S`."""
    ok = np.ones(len(t), bool)
    for a in (0, 1):
        now = zoh(t - delay[a] * NS, ev_ns[a], ev_val[a])
        before = zoh(t - (delay[a] + STEADY_S) * NS, ev_ns[a], ev_val[a])
        mid = zoh(t - (delay[a] + STEADY_S / 2) * NS, ev_ns[a], ev_val[a])
        ok &= (np.abs(now - before) <= 0.01 * np.abs(now) + 1e-9) & \
            (np.abs(now - mid) <= 0.01 * np.abs(now) + 1e-9)
    return ok


def _fit_reach(cmd: np.ndarray, meas: np.ndarray, deadband: float) -> Reach:
    """The reachable set on steady moving states (``cmd`` the delayed command there)."""
    moving = (np.abs(cmd) >= deadband).any(axis=1)
    c, m = cmd[moving], meas[moving]
    cmd_max = (float(np.abs(c[:, 0]).max(initial=0)), float(np.abs(c[:, 1]).max(initial=0)))
    top = (float(np.percentile(np.abs(m[:, 0]), 95)) if len(m) else 0.0,
           float(np.percentile(np.abs(m[:, 1]), 95)) if len(m) else 0.0)
    scale = np.array([max(top[0], deadband), max(top[1], deadband)])

    def err(pred: np.ndarray) -> float:
        r = (((m - pred) / scale) ** 2).sum(axis=1)
        k = max(1, int(0.9 * len(r)))
        return float(np.mean(np.partition(r, k - 1)[:k]))  # the worst 10 % left out

    none = Reach(None, None, "wheels", 0.0, err(c) if len(c) else 0.0, err(c) if len(c) else 0.0,
                 len(c), cmd_max, top)
    if len(c) < 10 or not any(cmd_max):
        return none
    best = none
    coarse = [(shape, scale[0] * fv, scale[1] * fw) for shape in ("wheels", "axes")
              for fv in np.geomspace(0.3, 3.0, 25) for fw in np.geomspace(0.3, 3.0, 25)]
    for stage in (0, 1):  # a coarse grid, then a fine one around the best of it
        if stage == 1:
            if best.v is None or best.w is None:
                break
            fine = np.linspace(0.9, 1.1, 11)
            grid = [(best.shape, best.v * fv, best.w * fw) for fv in fine for fw in fine]
        else:
            grid = coarse
        for shape, lv, lw in grid:
            lim = (max(float(lv), 1e-3), max(float(lw), 1e-3))
            pred = reached(c, lim, shape)
            e = err(pred)
            if e < best.err - 1e-12:
                cut = float((np.abs(pred - c) > 0.05 * np.abs(c) + 1e-12).any(axis=1).mean())
                best = Reach(round(lim[0], 3), round(lim[1], 3), shape, round(cut, 4),
                             round(e, 5), round(none.err, 5), len(c), cmd_max, top)
    spread = math.nan
    if best.v is not None:
        pred = reached(c, (best.v, best.w), best.shape)
        cut = (np.abs(pred - c) > 0.05 * np.abs(c) + 1e-12).any(axis=1)
        rel = np.linalg.norm((m - pred) / scale, axis=1) / \
            np.maximum(np.linalg.norm(pred / scale, axis=1), 1e-9)
        spread = round(float(np.median(rel[cut])), 4) if cut.any() else math.nan
    best = dataclasses.replace(best, plateau_spread=spread)
    if best.v is None or best.err > REACH_GAIN * none.err or best.cut_share < REACH_MIN_SHARE \
            or not spread <= REACH_MAX_SPREAD:
        return Reach(None, None, best.shape, best.cut_share, best.err, round(none.err, 5),
                     len(c), cmd_max, top, spread)
    # clipped axes: a limit above every command of its axis cuts nothing, it is not measured
    # (a wheel-speed set needs both: together they shape how the two axes share the wheels)
    v = best.v if best.shape == "wheels" or best.v < cmd_max[0] else None
    w = best.w if best.shape == "wheels" or (best.w or 0) < cmd_max[1] else None
    return Reach(v, w, best.shape, best.cut_share, best.err, best.err_no_limit, best.steady,
                 cmd_max, top, spread)


def _holding(t: np.ndarray, vel: np.ndarray, cmd_ns: np.ndarray, cmd: np.ndarray,
             m: DriveModel) -> Holding:
    gaps = kept = stopped = 0
    nxt = np.append(cmd_ns[1:], max(int(t[-1]), int(cmd_ns[-1])) + 1)  # the last: odometry's end
    late = np.flatnonzero(nxt - cmd_ns > m.stale_ns)
    for i in late.tolist():
        axes = [a for a in (0, 1) if abs(cmd[i, a]) >= m.deadband]
        if not axes:
            continue
        gaps += 1
        a = max(axes, key=lambda k: abs(cmd[i, k]) / (m.deadband or 1.0))
        check = int(cmd_ns[i]) + m.stale_ns + int(round(m.delay[a] * NS))
        if check >= nxt[i] or check > t[-1] or check < t[0]:
            continue
        v = float(np.interp(check, t, vel[:, a])) * math.copysign(1.0, cmd[i, a])
        if v >= m.deadband:
            kept += 1
        else:
            stopped += 1
    return Holding(gaps, kept, stopped)


def measure_drive(odom_ns: np.ndarray, vel: np.ndarray, cmd_ns: np.ndarray, cmd: np.ndarray,
                  t: TractionConfig) -> DriveEvidence | None:
    """Measure the drive on one bag: ``vel`` (N, 2) the body velocity (vx, wz) at
    ``odom_ns``; ``cmd`` (M, 2) the commands (v, w) at ``cmd_ns``; ``t`` the traction section
    (its timeout, dead-band and hold are used). None when the bag has too little to fit."""
    odom_ns, vel = _clean(np.asarray(odom_ns, np.int64), np.asarray(vel, np.float64))
    cmd_ns, cmd = _clean(np.asarray(cmd_ns, np.int64), np.asarray(cmd, np.float64))
    if len(odom_ns) < 20 or len(cmd_ns) < 2:
        return None
    start = int(cmd_ns[0])
    stop = min(int(odom_ns[-1]), start + int(FIT_WINDOW_S * NS))
    inside = (odom_ns >= start) & (odom_ns <= stop)
    if inside.sum() < 20:
        return None
    ts, ys = odom_ns[inside], vel[inside]
    if len(ts) > MAX_FIT_STATES:  # evenly spaced
        pick = np.linspace(0, len(ts) - 1, MAX_FIT_STATES).round().astype(int)
        ts, ys = ts[pick], ys[pick]
    base = DriveModel.from_config(t)
    model = DriveModel(base.stale_ns, base.hold, base.deadband, (0.0, 0.0), (0.0, 0.0))
    ev_ns, ev_val = input_events(ts, cmd_ns, cmd, ys, model)
    grid_ns = np.arange(start, stop + 1, int(GRID_S * NS), dtype=np.int64)
    tt, grid = (ts - start) / NS, (grid_ns - start) / NS

    def lags(values: list[np.ndarray]) -> tuple[AxisLag, AxisLag]:
        return (_fit_lag(tt, ys[:, 0], grid, zoh(grid_ns, ev_ns[0], values[0])),
                _fit_lag(tt, ys[:, 1], grid, zoh(grid_ns, ev_ns[1], values[1])))

    lag = lags(ev_val)
    delay = (lag[0].delay if lag[0].found else 0.0, lag[1].delay if lag[1].found else 0.0)
    steady = _steady(ts, ev_ns, ev_val, delay)
    delayed = np.stack([zoh(ts - delay[a] * NS, ev_ns[a], ev_val[a]) for a in (0, 1)], axis=1)
    reach = _fit_reach(delayed[steady], _median3(ys)[steady], t.deadband)
    if reach.v is not None or reach.w is not None:  # refit the lag on the reachable command
        cut: list[np.ndarray] = []
        for a in (0, 1):
            other = zoh(ev_ns[a], ev_ns[1 - a], ev_val[1 - a])
            pair = np.stack([ev_val[a], other] if a == 0 else [other, ev_val[a]], axis=1)
            cut.append(reached(pair, (reach.v, reach.w), reach.shape)[:, a])
        lag = lags(cut)
    holding = _holding(ts, ys, cmd_ns, cmd, DriveModel(
        base.stale_ns, True, base.deadband,
        (lag[0].delay if lag[0].found else 0.0, lag[1].delay if lag[1].found else 0.0)))
    return DriveEvidence(lag, reach, holding)


def drive_warnings(ev: DriveEvidence, t: TractionConfig) -> list[str]:
    """Where the bag's drive disagrees with the pipeline's model of it, one line each."""
    out = []
    for a, (name, dk, tk) in enumerate((("forward speed", "actuator_delay_v", "actuator_tau_v"),
                                        ("yaw rate", "actuator_delay_w", "actuator_tau_w"))):
        lag = ev.lag[a]
        conf = getattr(t, dk) + getattr(t, tk)
        meas = lag.delay + lag.tau
        if lag.found and abs(meas - conf) > max(0.15, 0.5 * max(meas, conf)):
            out.append(
                f"the {name} follows the command {meas:.2f} s late on this bag (dead time "
                f"{lag.delay:.2f} s, time constant {lag.tau:.2f} s; fit error {lag.rms:.3g} "
                f"against {lag.rms_no_lag:.3g} with no lag), the pipeline models "
                f"{conf:.2f} s (traction.{dk}={getattr(t, dk):g}, {tk}={getattr(t, tk):g}): "
                f"labels read the lag as slip; set traction.{dk}={lag.delay:g} and "
                f"{tk}={lag.tau:g} (init-pipeline measures them)")
    r = ev.reach
    for a, (name, key, unit) in enumerate((("forward speed", "reachable_v", "m/s"),
                                          ("yaw rate", "reachable_w", "rad/s"))):
        reach = (r.v, r.w)[a]
        limit = getattr(t, key)
        if reach is not None and (limit is None or abs(limit - reach) > 0.25 * reach):
            out.append(
                f"commands of the {name} up to {r.cmd_max[a]:.2f} {unit} are never reached on "
                f"this bag: the steady motion fits a reachable set ({r.shape}) with "
                f"{key}={reach:g} ({r.cut_share:.0%} of the steady moving states beyond it), "
                f"the pipeline has {key}={limit}: saturated commands read as slip; set "
                f"traction.{key}={reach:g} and reachable_shape={r.shape}")
    h = ev.holding
    if h.hold is not None and h.hold != t.stale_cmd_hold:
        did = "kept moving" if h.hold else "stopped"
        out.append(f"in {max(h.kept_moving, h.stopped)} of {h.kept_moving + h.stopped} command "
                   f"gaps longer than traction.stale_cmd_timeout={t.stale_cmd_timeout:g} s the "
                   f"robot {did}; the pipeline has traction.stale_cmd_hold="
                   f"{str(t.stale_cmd_hold).lower()}: set it to {str(h.hold).lower()}")
    return out
