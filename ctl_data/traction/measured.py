"""Measured motion from sensors other than an odometry: an IMU's yaw rate and a GPS's ground
speed, on the traction filter clock (``traction.measured_motion=imu``).

With no velocity command in a bag, the wheel odometry is what the robot was asked to do (the
drive's own account of its wheel speeds: the command, ``topics.cmd``), and the true motion is
measured by sensors that do not ride on the wheels: the gyro's yaw rate (``topics.imu``) and,
outdoors, the speed of the GPS fixes (``topics.gps``). Each is a measurement of one row of the
filter's state (``wz``, ``vx``); the pose rows are not measured (the wheel odometry's pose is the
integral of the command, not an observation of the ground). A state without a fresh measurement
of an axis has that axis unobservable (pulled towards 1 like the dead-band, ``observable_*``
false): the IMU-only labels carry xi_z, and xi_x only where GPS speed is there.

Pure numpy over the arrays the bag pass decoded; no bag access.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ctl_data.config import TractionConfig
from ctl_data.traction.inputs import NS, Segment

EARTH_RADIUS_M = 6_378_137.0
#: Fewest GPS fixes in a window for a ground-speed line fit.
GPS_MIN_FIXES = 3


@dataclass(frozen=True)
class MotionSensors:
    """The IMU's yaw rates and the GPS fixes of one bag (either may be empty)."""

    imu_ns: np.ndarray  # (N,) int64
    imu_wz: np.ndarray  # (N,) rad/s, on traction.imu_yaw_axis
    gps_ns: np.ndarray  # (M,) int64
    gps: np.ndarray  # (M, 4) latitude, longitude (deg), horizontal variance (m^2), status


def step_means(stamp: np.ndarray, ns: np.ndarray, values: np.ndarray,
               dt_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """The mean of the samples within half a step of each state (``(t - dt/2, t + dt/2]``) and
    whether there was one; NaN samples are left out."""
    good = np.isfinite(values)
    ns, values = ns[good], values[good]
    order = np.argsort(ns, kind="stable")
    ns, values = ns[order], values[order]
    csum = np.concatenate([[0.0], np.cumsum(values)])
    lo = np.searchsorted(ns, stamp - dt_ns // 2, side="right")
    hi = np.searchsorted(ns, stamp + dt_ns // 2, side="right")
    count = hi - lo
    have = count > 0
    mean = np.where(have, (csum[hi] - csum[lo]) / np.maximum(count, 1), np.nan)
    return mean, have


def local_en(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """(M,) degrees -> (M, 2) east, north metres from the first fix (equirectangular: exact to
    well under a millimetre per metre over a few kilometres)."""
    la, lo = np.radians(lat), np.radians(lon)
    east = (lo - lo[0]) * EARTH_RADIUS_M * np.cos(la[0])
    north = (la - la[0]) * EARTH_RADIUS_M
    return np.stack([east, north], axis=1)


def gps_ground_speed(gps_ns: np.ndarray, gps: np.ndarray, window_s: float,
                     max_var: float) -> tuple[np.ndarray, np.ndarray]:
    """The ground speed at each usable fix: the slope of a straight-line fit of east and north
    against time over the fixes within ``window_s / 2`` of it (at least :data:`GPS_MIN_FIXES`).
    Fixes with no fix (status < 0) or a horizontal variance above ``max_var`` are not used.
    Returns the fixes' stamps and speeds (m/s) of the windows that had enough fixes."""
    ok = (gps[:, 3] >= 0) & np.isfinite(gps[:, 0]) & np.isfinite(gps[:, 1])
    ok &= ~(gps[:, 2] > max_var)  # an unknown (NaN) variance is kept
    ns, g = gps_ns[ok], gps[ok]
    if len(ns) < GPS_MIN_FIXES:
        return np.zeros(0, np.int64), np.zeros(0)
    order = np.argsort(ns, kind="stable")
    ns, g = ns[order], g[order]
    en = local_en(g[:, 0], g[:, 1])
    t = (ns - ns[0]).astype(np.float64) / NS
    half = int(window_s * NS / 2)
    lo = np.searchsorted(ns, ns - half, side="left")
    hi = np.searchsorted(ns, ns + half, side="right")

    def window_sum(x: np.ndarray) -> np.ndarray:
        c = np.concatenate([[0.0], np.cumsum(x)])
        return c[hi] - c[lo]

    n = (hi - lo).astype(np.float64)
    st, stt = window_sum(t), window_sum(t * t)
    denom = stt - st * st / np.maximum(n, 1)
    use = (n >= GPS_MIN_FIXES) & (denom > 1e-9)
    slopes = []
    for col in (en[:, 0], en[:, 1]):
        sx, stx = window_sum(col), window_sum(t * col)
        slopes.append((stx - st * sx / np.maximum(n, 1)) / np.where(use, denom, 1.0))
    speed = np.hypot(slopes[0], slopes[1])
    return ns[use], speed[use]


def measured_motion(seg: Segment, meas: np.ndarray, observable: np.ndarray,
                    sensors: MotionSensors, cfg: TractionConfig
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, ...],
                               dict[str, int]]:
    """The filter's measurements of one segment from the IMU (and GPS).

    Args:
        seg: the segment (its stamps, its actuated command for the speed's sign).
        meas: (n, 5) the odometry's x, y, psi, vx, wz (the first row starts the filter; the
            rows without a sensor measurement keep these values in the table).
        observable: (n, 2) the dead-band test of the command.
        sensors: the IMU's yaw rates and the GPS fixes.
        cfg: the traction section.

    Returns:
        ``meas`` with wz (IMU) and vx (GPS speed signed by the command) filled in, the (n, 5)
        mask of rows measured, the observability (an axis also needs its measurement), the
        five variances and the counts of states measured per sensor.
    """
    dt_ns = int(round(NS / cfg.rate_hz))
    meas = meas.copy()
    mask = np.zeros((len(meas), 5), bool)
    wz, have_w = step_means(seg.stamp, sensors.imu_ns, sensors.imu_wz, dt_ns)
    meas[have_w, 4] = wz[have_w]
    mask[:, 4] = have_w
    have_v = np.zeros(len(meas), bool)
    if len(sensors.gps_ns):
        fix_ns, speed = gps_ground_speed(sensors.gps_ns, sensors.gps, cfg.gps_window,
                                         cfg.gps_max_var)
        if len(fix_ns):
            near = _nearest_gap(seg.stamp, fix_ns) <= int(cfg.gps_window * NS / 2)
            have_v = near & (seg.stamp >= fix_ns[0]) & (seg.stamp <= fix_ns[-1])
            v = np.interp(seg.stamp.astype(np.float64), fix_ns.astype(np.float64), speed)
            sign = np.where(seg.actuated[:, 0] < 0, -1.0, 1.0)
            meas[have_v, 3] = (sign * v)[have_v]
    mask[:, 3] = have_v
    obs = observable & np.stack([have_v, have_w], axis=1)
    r = list(cfg.r)
    r[3] = cfg.r_gps_speed * max(1.0, cfg.gps_window * cfg.rate_hz)
    r[4] = cfg.r_imu_wz
    counts = {"states_with_imu": int(have_w.sum()), "states_with_gps": int(have_v.sum())}
    return meas, mask, obs, tuple(r), counts


def _nearest_gap(stamp: np.ndarray, ns: np.ndarray) -> np.ndarray:
    """|stamp - the nearest of ns| for each stamp (ns sorted, not empty)."""
    i = np.clip(np.searchsorted(ns, stamp), 1, len(ns) - 1) if len(ns) > 1 else \
        np.zeros(len(stamp), np.intp)
    if len(ns) == 1:
        return np.abs(stamp - ns[0])
    return np.minimum(np.abs(stamp - ns[i - 1]), np.abs(stamp - ns[i]))


def describe(sensors: MotionSensors, counts: dict[str, int], cfg: TractionConfig,
             imu_topic: str | None, gps_topic: str | None) -> dict[str, Any]:
    """The manifest's record of the measured motion."""
    return {"measured_motion": "imu", "imu": imu_topic, "imu_yaw_axis": cfg.imu_yaw_axis,
            "imu_samples": int(len(sensors.imu_ns)), "gps": gps_topic,
            "gps_fixes": int(len(sensors.gps_ns)), **counts}
