"""Decisions of ``init-pipeline`` about the sensors beyond odometry and commands: the measured
motion of a bag without a command (an IMU's yaw rate, a GPS's speed: ``traction.measured_motion
= imu``) and, for an indoor robot, the map from its range sensor (a laser scan or a stereo /
depth cloud): resolution and height window from the sensor's range and point spacing, the noise
model from the sensor kind. Pure: reads a :class:`~ctl_data.init_pipeline.survey.Survey`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from ctl_data.bags import decode as dec
from ctl_data.config import PipelineConfig
from ctl_data.init_pipeline.survey import Survey, TopicFacts

#: The fewest moving odometry samples (|yaw rate| above TURNING) to choose the IMU's yaw axis.
MIN_TURNING = 20
TURNING = 0.05  # rad/s
#: The least |correlation| of an IMU axis with the odometry's yaw rate to take it as the yaw.
MIN_CORRELATION = 0.3
IMU_NAMES = (re.compile(r"(^|/)imu/data$"), re.compile(r"imu"))
GPS_NAMES = (re.compile(r"(^|/)fix$"), re.compile(r"gps|gnss|navsat"))


@dataclass(frozen=True)
class MeasuredMotion:
    """``traction.measured_motion=imu``: the topics, the yaw axis and the evidence."""

    imu: str
    gps: str | None
    axis: str  # traction.imu_yaw_axis
    why: str  # the evidence, for the YAML comment
    gps_why: str


def _ranked(topics: list[TopicFacts], names: tuple[re.Pattern[str], ...]) -> list[TopicFacts]:
    return sorted(topics, key=lambda t: (tuple(not p.search(t.name.lower()) for p in names),
                                         -t.info.count, t.name))


def yaw_axis(odom: TopicFacts, imu: TopicFacts) -> tuple[str | None, str]:
    """The gyro axis (with its sign) that follows the odometry's yaw rate best, and why.

    Each axis's rate, interpolated at the odometry's stamps, is correlated with the odometry's
    yaw rate; the axis with the largest |correlation| is the yaw (its sign the correlation's),
    if that is at least :data:`MIN_CORRELATION` over at least :data:`MIN_TURNING` turning
    samples. The odometry's own yaw rate is the twist's ``angular.z`` (``odom.w``)."""
    if not imu.gyro or len(odom.poses) != len(odom.w):
        return None, f"no gyro samples on {imu.name} read"
    g = np.asarray(imu.gyro, dtype=np.float64)
    g = g[np.argsort(g[:, 0], kind="stable")]
    t = np.asarray([p[0] for p in odom.poses])
    w = np.asarray(odom.w, dtype=np.float64)
    inside = (t >= g[0, 0]) & (t <= g[-1, 0]) & np.isfinite(w)
    t, w = t[inside], w[inside]
    if int((np.abs(w) > TURNING).sum()) < MIN_TURNING or np.std(w) == 0:
        return None, (f"the odometry turns too little while {imu.name} is recorded (fewer than "
                      f"{MIN_TURNING} samples above {TURNING} rad/s) to tell its yaw axis")
    corr = {}
    for i, axis in enumerate("xyz"):
        rate = np.interp(t, g[:, 0], g[:, 1 + i])
        corr[axis] = float(np.corrcoef(rate, w)[0, 1]) if np.std(rate) > 0 else 0.0
    best = max(corr, key=lambda a: abs(corr[a]))
    listed = ", ".join(f"{a} {c:+.2f}" for a, c in corr.items())
    if abs(corr[best]) < MIN_CORRELATION:
        return None, (f"no axis of {imu.name} follows the odometry's yaw rate (correlations "
                      f"{listed}, below {MIN_CORRELATION})")
    axis = best if corr[best] > 0 else f"-{best}"
    rate = np.interp(t, g[:, 0], g[:, 1 + "xyz".index(best)]) * (1 if corr[best] > 0 else -1)
    turning = np.abs(w) > TURNING
    ratio = float(np.median(rate[turning] / w[turning]))
    return axis, (f"the gyro axis {axis} of {imu.name} follows the yaw rate of {odom.name} "
                  f"(correlation per axis {listed}, over {len(t)} samples; in turns the gyro "
                  f"reads {ratio:.2f} x the odometry's yaw rate, median)")


def measured_motion(s: Survey, odom: str | None) -> tuple[MeasuredMotion | None, str]:
    """With no command in the bag: the IMU (and GPS) that measure the motion against the
    odometry ``odom`` taken as the command, or None and why not."""
    imus = _ranked(s.of_types(dec.IMU_TYPES), IMU_NAMES)
    if odom is None or not imus:
        return None, "" if odom is None else "no sensor_msgs/Imu in the bag"
    odom_t = s.topics[odom]
    whys = []
    for imu in imus:
        axis, why = yaw_axis(odom_t, imu)
        if axis is not None:
            gpss = [t for t in _ranked(s.of_types(dec.GPS_TYPES), GPS_NAMES) if t.fixes]
            gps = gpss[0].name if gpss else None
            gps_why = (f"the GPS ({gps}, {gpss[0].fixes} fixes read): its ground speed measures "
                       "the forward speed (xi_x)" if gps else
                       "no GPS fix in the bag: xi_x is not observed (only xi_z is a label)")
            return MeasuredMotion(imu.name, gps, axis, why, gps_why), ""
        whys.append(why)
    return None, "; ".join(whys)


#: Names of depth and stereo cameras' clouds (the stereo noise model), and of lidars'.
STEREO_NAMES = re.compile(r"depth|stereo|disparity|zed|realsense|camera|rgbd|oak|(^|/)cam")
LIDAR_NAMES = re.compile(r"velodyne|ouster|lidar|hesai|livox|rslidar|laser|scan")
#: The most cells on a side of the map (size / resolution) init-pipeline writes, and of a
#: snapshot (the config's own limit).
MAX_CELLS, SNAPSHOT_CELLS = 400, 128
#: Planar-laser noise (lidar model s2 = a + b r): about 1 cm at 1 m (a Neato's or a
#: TurtleBot's laser); stereo keeps the defaults of ElevationConfig (s2 = a + b r^2).
LASER_NOISE = (1e-4, 1e-4)


@dataclass(frozen=True)
class RangeSensor:
    """The map settings read off the robot's range sensor, with the evidence."""

    kind: str  # "laser" or "stereo"
    resolution: float  # elevation.resolution, m
    why: str  # of the resolution
    settings: dict[str, object]  # other elevation keys
    reasons: dict[str, str]  # why, per key (one comment each; the first of a group)


def _round_up(x: float, step: float) -> float:
    return round(math.ceil(x / step - 1e-9) * step, 6)


def range_sensor(cloud: TopicFacts | None, sensor_z: float | None = None,
                 world: bool = False) -> RangeSensor | None:
    """The map of an indoor robot from its range sensor (None: no cloud, or nothing measured).

    - kind: a LaserScan, or a planar cloud, is a laser; a PointCloud2 named as a depth or stereo
      camera (:data:`STEREO_NAMES`) is stereo, one named as a lidar is a laser; else None.
    - resolution: about twice the spacing of the points where the map is seen (a laser's beams
      at a quarter of its range; a cloud's median nearest-neighbour distance), 0.02 to 0.5 m,
      and coarse enough that the map has at most :data:`MAX_CELLS` cells a side and a snapshot
      (``snapshots.size``) at most the 128 the config allows.
    - range window (min_range, max_range, size): the laser's own range_min / range_max, a
      cloud's 95th-percentile range; the map spans twice the range (4 to 40 m). Not for a cloud
      registered in the world frame (``world``: its points' distances are not ranges).
    - height window: around the sensor's height (``sensor_z`` in the robot frame, from tf, or
      the points' own median height), from 0.5 m below the floor to 0.5 m above the sensor.
    - noise: lidar (s2 = a + b r, :data:`LASER_NOISE`) for a laser, stereo (a + b r^2) else.
    """
    if cloud is None:
        return None
    name = cloud.name.lower()
    planar = cloud.z_span is not None and cloud.z_span < 0.01
    if cloud.ranges is not None or planar or (LIDAR_NAMES.search(name)
                                              and not STEREO_NAMES.search(name)):
        kind = "laser"
    elif STEREO_NAMES.search(name):
        kind = "stereo"
    else:
        return None
    settings: dict[str, object] = {}
    reasons: dict[str, str] = {}
    if cloud.ranges is not None:
        lo, hi, step = cloud.ranges
        if not (math.isfinite(hi) and hi > 0 and step > 0):
            return None
        at = min(hi / 4, 5.0)
        spacing = at * step
        max_range = min(30.0, math.floor(hi * 10) / 10)
        whence = (f"{cloud.name} is a laser scan (range {lo:g}..{hi:g} m, "
                  f"{math.degrees(step):.2f} deg between beams): its points are {spacing:.3f} m "
                  f"apart at {at:g} m")
        settings["min_range"] = round(max(0.05, lo), 3)
        settings["max_range"] = max_range
        reasons["min_range"] = f"the scan's range_min and range_max ({lo:g}, {hi:g} m)"
    elif cloud.spacing is not None and cloud.range_p95 is not None:
        spacing = cloud.spacing
        max_range = min(30.0, _round_up(cloud.range_p95, 0.5))
        whence = (f"{cloud.name} ({'a planar laser cloud' if kind == 'laser' else kind}): the "
                  f"points of its first message are {spacing:.3f} m apart (median "
                  f"nearest-neighbour distance), 95 % within {cloud.range_p95:.1f} m")
        if cloud.frame and kind == "stereo":
            settings["max_range"] = max_range
            reasons["max_range"] = f"95 % of the first cloud's points are within {max_range:g} m"
    else:
        return None
    size = PipelineConfig().elevation.size
    if not world:
        size = min(40.0, max(4.0, _round_up(2 * max_range, 1.0)))
        settings["size"] = size
        reasons["size"] = f"twice the range ({max_range:g} m), 4..40 m"
    res = min(0.5, max(0.02, round(2 * spacing, 2)))
    res = max(res, _round_up(size / MAX_CELLS, 0.01),
              _round_up(PipelineConfig().snapshots.size / SNAPSHOT_CELLS, 0.01))
    why = (f"{whence}; the cell is about twice that (0.02..0.5 m, at most {MAX_CELLS} cells a "
           "side)")
    z = sensor_z if sensor_z is not None else cloud.z_level
    if z is not None and kind == "laser":
        band = (-0.5, round(max(0.5, z + 0.5), 1))
        settings["height_band"] = list(band)
        reasons["height_band"] = (f"the laser is at {z:.2f} m "
                                  f"({'from tf' if sensor_z is not None else 'its points'}): "
                                  "from 0.5 m below the floor to 0.5 m above the scan")
    if kind == "laser":
        settings.update(noise_model="lidar", noise_a=LASER_NOISE[0], noise_b=LASER_NOISE[1])
        reasons["noise_model"] = ("a laser's range noise grows about linearly with range: the "
                                  "lidar model s2 = a + b r, about 1 cm at 1 m")
    else:
        settings["noise_model"] = "stereo"
        reasons["noise_model"] = ("a stereo or depth camera's depth noise grows with the square "
                                  "of the range: the stereo model s2 = a + b r^2 (its defaults)")
    return RangeSensor(kind, res, why, settings, reasons)


def limits_source(cmd: TopicFacts | None, odom: TopicFacts | None) -> str:
    """Where the robot's limits came from, for their comment: a bag does not say the robot's
    own (no message type carries them), so they come from the commands (or from a wheel
    odometry taken as the command), and the odometry's fastest motion is given beside them."""
    if cmd is None:
        return ""
    if odom is None or odom.name == cmd.name or not odom.v:
        return ("; from the drive's own odometry only (no commands in the bag, and a bag does "
                "not say the robot's limits)")
    v = np.abs(np.asarray(odom.v, dtype=np.float64))
    w = np.abs(np.asarray(odom.w, dtype=np.float64))
    v, w = v[np.isfinite(v)], w[np.isfinite(w)]
    if not v.size or not w.size:
        return "; from the commands only (a bag does not say the robot's limits)"
    return (f"; from the commands only (a bag does not say the robot's limits): the odometry "
            f"{odom.name} reached at most {v.max():.2f} m/s and {w.max():.2f} rad/s")
