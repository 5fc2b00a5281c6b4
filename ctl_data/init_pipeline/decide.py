"""The decisions of ``ctl-data init-pipeline``: a pipeline's topics, frames and limits from a
:class:`~ctl_data.init_pipeline.survey.Survey`, by message type first and then by topic name,
with what could not be decided listed with the key to set. Pure: it opens no bag and writes no
text (:mod:`ctl_data.init_pipeline.rendering` writes the :class:`Draft` it returns).

How the odometry and the command are told apart when a bag has no Twist command but two
odometries (e.g. a Husky with ``/wheel_odometry`` and ``/stereo_odometer/odometry``): by name.
An odometry whose topic names the wheels or the drive controller (:data:`WHEEL_NAMES`) is the
commanded (nominal) motion, and one that names an exteroceptive estimator (:data:`MEASURED_NAMES`:
stereo, visual, lidar, SLAM, a filter) is the measured motion. With a Twist command, the
odometry is the one ranked best by the same names (measured first, wheel last). Names are the
only signal a bag has for this: both are ``nav_msgs/Odometry`` with similar rates.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from ctl_data.bags import decode as dec
from ctl_data.config import PipelineConfig
from ctl_data.init_pipeline.sensors import (
    MeasuredMotion,
    RangeSensor,
    limits_source,
    measured_motion,
    range_sensor,
)
from ctl_data.init_pipeline.survey import Survey, TopicFacts, frame_name
from ctl_data.init_pipeline.tf_tree import (
    XY,
    connected,
    contacts_in,
    pose_in,
    wheel_offsets_from_tf,
)
from ctl_data.init_pipeline.twist import TwistFrame, twist_frame
from ctl_data.traction.quality import DriveEvidence

log = logging.getLogger(__name__)

#: Topic names of wheel odometry (the drive's own estimate: the commanded motion).
WHEEL_NAMES = re.compile(r"wheel|velocity_controller|diff_drive|drive_controller|encoder")
#: Topic names of an odometry measured from outside the drive (the measured motion).
MEASURED_NAMES = re.compile(r"stereo|visual|(^|/)vio?(/|$)|lidar|(^|/)d?lio|slam|icp|loam|"
                            r"odometer|ekf|filtered|fus|locali")
#: Topic names of point clouds, images and commands, best first.
CLOUD_NAMES = (re.compile(r"registered|points|cloud"),)
SCAN_NAMES = (re.compile(r"(^|/)scan$"), re.compile(r"scan"))
IMAGE_NAMES = (re.compile(r"color|rgb"), re.compile(r"rect"), re.compile(r"compressed"))
IMAGE_AVOID = re.compile(r"depth|disparity|mono|ir(/|$)|infra")
CMD_NAMES = (re.compile(r"(^|/)cmd_vel$"), re.compile(r"cmd"))

#: A cloud whose first message's points (at least
#: :data:`~ctl_data.init_pipeline.survey.PLANAR_MIN_POINTS`) span less height than
#: PLANAR_Z_SPAN m is a planar scan: it never sees the floor the robot stands on.
PLANAR_Z_SPAN = 0.01


@dataclass(frozen=True)
class Note:
    """A setting the bag could not decide: the pipeline key and what to do."""

    key: str
    text: str


@dataclass
class Pick:
    """One topic key's choice, the other candidates, and why."""

    key: str
    topic: str | None
    candidates: list[str]
    why: str


@dataclass(kw_only=True)
class Draft:
    """The decisions of :func:`draft_pipeline`, rendered by
    :func:`~ctl_data.init_pipeline.rendering.render`; built with keywords only."""

    name: str
    picks: dict[str, Pick]  # by short key: odom, cmd, cloud, image, camera_info, tf_static
    odom_frame: str
    base_frame: str
    frames_why: str
    v_limits: tuple[float, float] | None
    w_limits: tuple[float, float] | None
    limits_why: str
    notes: list[Note]
    camera: bool  # an image and its camera info found (written commented out: see render)
    odom_twist: TwistFrame | None = None  # frame of topics.odom's twist
    cmd_twist: TwistFrame | None = None  # frame of topics.cmd's twist, when it is an Odometry
    wheel_offsets: list[XY] | None = None  # FL, FR, RL, RR from tf
    wheels_why: str = ""
    footprint_radius: float | None = None  # a planar cloud: the disc the robot stands on, m
    footprint_why: str = ""
    rate_hz: float | None = None  # traction.rate_hz, where the odometry is slower than default
    drive: DriveEvidence | None = None  # measured on the bag (init_pipeline/drive.py)
    measured: MeasuredMotion | None = None  # no command: the IMU (and GPS) measure the motion
    range_sensor: RangeSensor | None = None  # an indoor robot's laser: the map's settings

    def topic(self, key: str) -> str | None:
        return self.picks[key].topic


def _score(t: TopicFacts, prefer: Iterable[re.Pattern[str]],
           avoid: re.Pattern[str] | None = None) -> tuple[int, tuple[bool, ...], int, str]:
    name = t.name.lower()
    hits = tuple(not p.search(name) for p in prefer)  # False (a hit) sorts first
    return (int(bool(avoid and avoid.search(name))), hits, -t.info.count, t.name)


def _ranked(topics: list[TopicFacts], prefer: Iterable[re.Pattern[str]],
            avoid: re.Pattern[str] | None = None) -> list[TopicFacts]:
    prefer = tuple(prefer)
    return sorted(topics, key=lambda t: _score(t, prefer, avoid))


def _wheel(t: TopicFacts) -> bool:
    return bool(WHEEL_NAMES.search(t.name.lower()))


def _odom_and_cmd(s: Survey, notes: list[Note]) -> tuple[Pick, Pick]:
    odoms = _ranked(s.of_types(dec.ODOM_TYPES), (MEASURED_NAMES,), WHEEL_NAMES)
    twists = _ranked(s.of_types(dec.TWIST_TYPES), CMD_NAMES)
    names = [t.name for t in odoms]
    if not odoms:
        notes.append(Note("topics.odom", "the bag has no nav_msgs/Odometry topic; every product "
                          "needs the robot's odometry"))
        odom = Pick("topics.odom", None, [], "no Odometry in the bag")
    elif twists or len(odoms) == 1 or all(_wheel(t) for t in odoms) \
            or not any(_wheel(t) for t in odoms):
        why = "the only Odometry" if len(odoms) == 1 else \
            "the Odometry ranked first by name (measured before wheel odometry)"
        odom = Pick("topics.odom", odoms[0].name, names[1:], why)
    else:  # wheel and measured odometries, no Twist: the wheels are the command
        measured = [t for t in odoms if not _wheel(t)]
        odom = Pick("topics.odom", measured[0].name, [n for n in names if n != measured[0].name],
                    "the measured motion: an Odometry whose name is not a wheel odometry's")
    if twists:
        cmd = Pick("topics.cmd", twists[0].name, [t.name for t in twists[1:]] +
                   [n for n in names if n != odom.topic],
                   f"the {'only ' if len(twists) == 1 else ''}Twist/TwistStamped topic"
                   f"{'' if len(twists) == 1 else ' ranked first by name (cmd_vel first)'}")
        return odom, cmd
    wheels = [t for t in odoms if _wheel(t) and t.name != odom.topic]
    if wheels:
        return odom, Pick("topics.cmd", wheels[0].name,
                          [n for n in names if n not in (odom.topic, wheels[0].name)],
                          "an Odometry named as wheel odometry: the commanded (nominal) motion, "
                          f"against {odom.topic} as the measured one")
    others = [n for n in names if n != odom.topic]
    if others:
        notes.append(Note("topics.cmd", "no Twist/TwistStamped command; the other odometries "
                          f"({', '.join(others)}) are not named as wheel odometry: if one is the "
                          "drive's own, set topics.cmd to it"))
    else:
        notes.append(Note("topics.cmd", "the bag has no command (Twist, TwistStamped) and no "
                          "second odometry (e.g. wheel odometry) to use as one: traction labels "
                          "need one; set topics.cmd when a bag has it"))
    return odom, Pick("topics.cmd", None, others, "no velocity command in the bag")


def _placed(s: Survey, d_frames: tuple[str, str], key: str, t: TopicFacts | None,
            notes: list[Note]) -> None:
    """A note when the frame of ``t`` (a cloud or camera) is not reachable from the robot."""
    if t is None:
        return
    odom_frame, base = d_frames
    frame = t.frame or ""
    if not frame:
        notes.append(Note(key, f"{t.name} has no header.frame_id: its frame is unknown"))
    elif not connected(s, frame, {odom_frame, base}):
        notes.append(Note(f"extrinsics.{frame}", f"frame {frame!r} of {t.name} ({key}) is not "
                          f"in the bag's tf tree: give its pose in {base} under "
                          f"'extrinsics.{frame}' (translation, rotation as x, y, z, w)"))


def _camera_info_for(image: TopicFacts, infos: list[TopicFacts]) -> TopicFacts | None:
    """The camera info in the image's namespace (longest common path), else the only one."""
    def shared(info: TopicFacts) -> int:
        a, b = image.name.split("/"), info.name.split("/")
        n = 0
        while n < min(len(a), len(b)) and a[n] == b[n]:
            n += 1
        return n

    if not infos:
        return None
    best = max(infos, key=lambda i: (shared(i), -i.info.count, i.name))
    return best if shared(best) > 1 or len(infos) == 1 else None


def _limits(cmd: TopicFacts | None, parent_twist: bool) -> tuple[
        tuple[float, float] | None, tuple[float, float] | None, str]:
    """Speed and yaw-rate limits covering the commands seen, rounded out to 0.1; an Odometry
    whose twist is in its parent frame gives its speed along its heading."""
    if cmd is None or not cmd.v:
        return None, None, ""
    v, w = np.asarray(cmd.v), np.asarray(cmd.w)
    if parent_twist and cmd.poses:
        p = np.asarray(cmd.poses)
        v = np.cos(p[:, 3]) * p[:, 4] + np.sin(p[:, 3]) * p[:, 5]
    v, w = v[np.isfinite(v)], w[np.isfinite(w)]
    if not v.size or not w.size:
        return None, None, ""

    def up(x: float) -> float:
        return max(0.1, math.ceil(round(x, 6) * 10) / 10)

    v_low = 0.0 if v.min() > -0.05 else -up(-float(v.min()))
    v_lim = (v_low, up(float(v.max())))
    w_abs = up(float(np.abs(w).max()))
    why = (f"from the {v.size} commands read on {cmd.name}"
           f"{' (twist rotated into the body frame)' if parent_twist else ''}: forward speed "
           f"{v.min():.2f}..{v.max():.2f} m/s, yaw rate {w.min():.2f}..{w.max():.2f} rad/s "
           "(rounded out to 0.1)")
    return v_lim, (-w_abs, w_abs), why


def _sensor_z(s: Survey, cloud: TopicFacts | None, world: str, base: str) -> float | None:
    """The height of a cloud's frame in the robot frame, from the tf tree (None: a world-frame
    cloud, or a frame the tree does not place)."""
    if cloud is None or not cloud.frame or cloud.frame in (world, base):
        return None
    pose = pose_in(s, cloud.frame, base)
    return None if pose is None else float(pose[2, 3])


def _cloud_why(cloud: TopicFacts | None, n: int) -> str:
    if cloud is None:
        return "no PointCloud2 or LaserScan in the bag: no gridmaps, traction labels only"
    if cloud.msgtype in dec.SCAN_TYPES:
        return ("no PointCloud2 in the bag: the laser scan ranked first by name, its ranges as "
                "points in the scan's plane" if n > 1 else
                "no PointCloud2 in the bag: the only LaserScan, its ranges as points in the "
                "scan's plane")
    return "the only PointCloud2" if n == 1 else "the PointCloud2 ranked first by name"


def draft_pipeline(s: Survey, name: str) -> Draft:
    """Decide the pipeline of the robot that recorded ``s``: topics, frames, limits, notes."""
    notes: list[Note] = []
    odom, cmd = _odom_and_cmd(s, notes)
    measured = None
    if cmd.topic is None and odom.topic is not None:
        measured, why_not = measured_motion(s, odom.topic)
        if measured is not None:  # the wheel odometry is the command, the IMU the measurement
            notes[:] = [n for n in notes if n.key != "topics.cmd"]
            cmd = Pick("topics.cmd", odom.topic, cmd.candidates,
                       f"no velocity command in the bag: the odometry {odom.topic} (the "
                       "drive's own account of its wheels) is the command, and the IMU"
                       f"{' and the GPS' if measured.gps else ''} measure the motion "
                       "(traction.measured_motion=imu)")
        elif why_not:
            notes.append(Note("topics.imu", f"{why_not}: without a command or an IMU there "
                              "is no traction label"))
    picks = {"odom": odom, "cmd": cmd}

    odom_t = s.topics.get(odom.topic) if odom.topic else None
    odom_frame = frame_name(odom_t.frame if odom_t else None)
    base = frame_name(odom_t.child if odom_t else None)
    dynamic = [e for e in s.edges.values() if not e.static]
    why = f"header.frame_id and child_frame_id of {odom.topic}" if odom_t else ""
    if odom_t and not base:
        under = [e.child for e in dynamic if e.parent == odom_frame]
        if len(under) == 1:
            base, why = under[0], f"{odom.topic} has no child_frame_id: the tf child of " \
                f"{odom_frame}"
    if not odom_frame or not base:
        notes.append(Note("frames", f"{odom.topic or 'the odometry'} names no "
                          f"{'frame' if not odom_frame else 'child frame'}: set frames.odom "
                          "(world) and frames.base (robot) to the odometry's frames"))
        odom_frame = odom_frame or "odom"
        base = base or "base_link"
        why = why or "defaults"
    if s.edges and base not in s.edges and base not in {e.parent for e in s.edges.values()}:
        log.debug("%s: base frame %s is not in the tf tree", s.path, base)

    # a point cloud before a laser scan (a scan is a cloud of one plane: the map's last resort)
    clouds = (_ranked(s.of_types(dec.POINTCLOUD_TYPES), CLOUD_NAMES)
              + _ranked(s.of_types(dec.SCAN_TYPES), SCAN_NAMES))
    cloud = clouds[0] if clouds else None
    picks["cloud"] = Pick("topics.cloud", cloud.name if cloud else None,
                          [t.name for t in clouds[1:]],
                          _cloud_why(cloud, len(clouds)))
    _placed(s, (odom_frame, base), "topics.cloud", cloud, notes)

    images = _ranked(s.of_types(dec.IMAGE_TYPES), IMAGE_NAMES, IMAGE_AVOID)
    infos = s.of_types(dec.CAMERA_INFO_TYPES)
    image = info = None
    for candidate in images:
        info = _camera_info_for(candidate, infos)
        if info is not None:
            image = candidate
            break
    if images and image is None:
        notes.append(Note("topics.camera_info", f"no sensor_msgs/CameraInfo beside the image "
                          f"topics ({', '.join(t.name for t in images)}): without a camera "
                          "model the visual stage cannot run; set topics.image and "
                          "topics.camera_info"))
    picks["image"] = Pick("topics.image", image.name if image else None,
                          [t.name for t in images if t is not image],
                          "the image ranked first by name (colour, rectified, compressed; "
                          "not depth) with a camera info beside it; not read until the features "
                          "are set up (see the notes above)" if image else
                          "no camera: gridmaps with the geometric layers, contacts on geo_trav")
    picks["camera_info"] = Pick("topics.camera_info", info.name if info else None,
                                [t.name for t in infos if t is not info],
                                "the camera info in the image's namespace" if info else "")
    _placed(s, (odom_frame, base), "topics.camera_info", info, notes)
    if image is not None and info is not None:
        notes.append(Note("topics.image", f"the bag has a camera ({image.name}, "
                          f"{info.name}); its feature layers need DINOv2 weights on disk "
                          "(visual.weights) and an encoder trained on your bags (ctl-train "
                          "encoder --pipeline THIS_FILE, then visual.encoder): until then the "
                          "file reads geometry only; set topics.image and topics.camera_info "
                          "(written commented out) and contacts.layers with them"))

    statics = sorted(n for n, t in s.topics.items()
                     if t.msgtype in dec.TF_TYPES and "static" in n)
    tfs = sorted(n for n, t in s.topics.items() if t.msgtype in dec.TF_TYPES)
    static = "/tf_static" if "/tf_static" in statics or (not statics and "/tf" in tfs) else \
        (statics[0] if statics else None)
    dynamic_tf = static.replace("_static", "") if static else None
    picks["tf_static"] = Pick("topics.tf_static", static,
                              [n for n in tfs if n not in (static, dynamic_tf)],
                              f"the tf tree: static {static}"
                              + (f", dynamic {dynamic_tf} (read with it)" if dynamic_tf in tfs
                                 else "") if static else "no tf in the bag")

    odom_twist = twist_frame(odom_t.poses) if odom_t else None
    if odom_twist is not None and odom_twist.frame is None:
        notes.append(Note("odometry.twist_frame", f"{odom_twist.text(odom.topic or '')}; the "
                          "file keeps body (REP 105): set parent if the twist is in the odometry "
                          "frame"))
    cmd_t = s.topics.get(cmd.topic) if cmd.topic else None
    cmd_twist = twist_frame(cmd_t.poses) if cmd_t is not None and cmd_t.poses else None
    v_lim, w_lim, limits_why = _limits(cmd_t, cmd_twist is not None
                                       and cmd_twist.frame == "parent")
    if limits_why and not s.read_all:
        limits_why += f" in the first {s.read_s:.0f} s of the bag"
    if limits_why:
        limits_why += limits_source(cmd_t, odom_t)
    contacts, listed = contacts_in(s, base)
    offsets = wheel_offsets_from_tf(contacts)
    if offsets is None:
        notes.append(Note("robot.wheel_offsets", "a bag does not say where the wheels touch the "
                          f"ground: set the four contact points (x forward, y left, m) in {base}"
                          + (f" (its tf has {listed})" if listed else "")))
        wheels_why = ""
    else:
        wheels_why = f"from the tf tree's wheel and caster frames, in {base}: {listed}"
    footprint, footprint_why = None, ""
    if cloud is not None and cloud.z_span is not None and cloud.z_span < PLANAR_Z_SPAN:
        pts = list(contacts.values())
        why = (f"{cloud.name} is a planar scan (its points span {cloud.z_span:.3f} m of height):"
               " it never sees the floor the robot stands on")
        if pts:
            footprint = max(0.05, math.ceil(max(math.hypot(x, y) for x, y in pts) / 0.05
                                            - 1e-9) * 0.05)
            footprint = round(footprint, 2)
            footprint_why = f"{why}; the disc around the ground contacts' frames, rounded up"
        else:
            notes.append(Note("elevation.footprint_radius", f"{why}: set the radius (m) of the "
                              "ground the robot covers, or no wheel stands on an observed cell"))
    rate = odom_t.info.rate_hz if odom_t else 0.0
    default_rate = PipelineConfig().traction.rate_hz
    rate_hz = float(max(1, round(rate))) if 0 < rate < default_rate - 0.5 else None
    notes.append(Note("robot.height", "set the robot's height above the ground (m): the map "
                      "keeps points up to it"))
    return Draft(name=name, picks=picks, odom_frame=odom_frame, base_frame=base, frames_why=why,
                 v_limits=v_lim, w_limits=w_lim, limits_why=limits_why, notes=notes,
                 camera=image is not None and info is not None, odom_twist=odom_twist,
                 cmd_twist=cmd_twist, wheel_offsets=offsets, wheels_why=wheels_why,
                 footprint_radius=footprint, footprint_why=footprint_why, rate_hz=rate_hz,
                 measured=measured,
                 range_sensor=range_sensor(cloud, _sensor_z(s, cloud, odom_frame, base),
                                           world=bool(cloud and cloud.frame == odom_frame)))

