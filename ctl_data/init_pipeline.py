"""``ctl-data init-pipeline``: a first pipeline for a robot, read off one of its bags.

Three steps, each its own function:

- :func:`survey_bag` reads what a bag says about itself: topics, types, counts and rates; the
  frame of the first odometry, cloud, image and camera-info message; the tf tree (parent/child
  pairs of ``/tf_static`` and ``/tf``, with each edge's first transform); and the forward speeds
  and yaw rates of every velocity source (Twist, TwistStamped, Odometry).
- :func:`draft_pipeline` (pure) decides the topics, frames and limits, by message type first
  and then by topic name, and lists what it could not decide with the key to set.
- :func:`render` writes the draft as a commented YAML pipeline; :func:`init_pipeline` checks it
  with the pipeline loader and writes it, never over an existing file.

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
import typing
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ctl_data import __version__
from ctl_data.atomic import atomic_write_text
from ctl_data.bags import TopicInfo, open_bag
from ctl_data.bags import decode as dec
from ctl_data.config import (
    ElevationConfig,
    OdometryConfig,
    PipelineConfig,
    TopicsConfig,
    pipeline_from_dict,
)
from ctl_data.errors import ConfigError, MessageError

log = logging.getLogger(__name__)

#: Topic names of wheel odometry (the drive's own estimate: the commanded motion).
WHEEL_NAMES = re.compile(r"wheel|velocity_controller|diff_drive|drive_controller|encoder")
#: Topic names of an odometry measured from outside the drive (the measured motion).
MEASURED_NAMES = re.compile(r"stereo|visual|(^|/)vio?(/|$)|lidar|(^|/)d?lio|slam|icp|loam|"
                            r"odometer|ekf|filtered|fus|locali")
#: Topic names of point clouds, images and commands, best first.
CLOUD_NAMES = (re.compile(r"registered|points|cloud"),)
IMAGE_NAMES = (re.compile(r"color|rgb"), re.compile(r"rect"), re.compile(r"compressed"))
IMAGE_AVOID = re.compile(r"depth|disparity|mono|ir(/|$)|infra")
CMD_NAMES = (re.compile(r"(^|/)cmd_vel$"), re.compile(r"cmd"))

#: Bytes of a bag read for its tf tree and velocities (a larger bag: its first seconds only,
#: at least READ_MIN_S), so that init-pipeline takes well under 2 s on any bag.
READ_BYTES, READ_MIN_S = 64_000_000, 20.0
#: The robot section's values a bag cannot give (the defaults of :class:`RobotConfig`).
ROBOT_DEFAULTS = PipelineConfig().robot
#: A cloud whose first message's points (at least PLANAR_MIN_POINTS) span less height than
#: PLANAR_Z_SPAN m is a planar scan: it never sees the floor the robot stands on.
PLANAR_Z_SPAN, PLANAR_MIN_POINTS = 0.01, 10
#: Frames of the robot's ground contacts in the tf tree, by name.
CONTACT_NAMES = re.compile(r"wheel|caster")


@dataclass(frozen=True)
class Edge:
    """One parent -> child edge of the tf tree, with its first transform."""

    parent: str
    child: str
    topic: str
    static: bool
    transform: np.ndarray  # 4x4 parent_T_child, the first one seen


@dataclass
class TopicFacts:
    """One topic of the bag: its info, the frames of its first message, velocities read."""

    info: TopicInfo
    frame: str | None = None  # header.frame_id of the first message
    child: str | None = None  # child_frame_id (Odometry)
    v: list[float] = field(default_factory=list)
    w: list[float] = field(default_factory=list)
    poses: list[tuple[float, ...]] = field(default_factory=list)  # Odometry: t, x, y, yaw, vx, vy
    z_span: float | None = None  # PointCloud2: max - min z of the first message's points

    @property
    def name(self) -> str:
        return self.info.name

    @property
    def msgtype(self) -> str:
        return self.info.msgtype


@dataclass
class Survey:
    """What a bag says about itself (:func:`survey_bag`)."""

    path: str
    storage: str
    duration_s: float
    topics: dict[str, TopicFacts]
    edges: dict[str, Edge]  # by child frame
    read_s: float = 0.0  # seconds from the start read for tf and velocities

    @property
    def read_all(self) -> bool:
        return self.read_s >= self.duration_s

    def of_types(self, types: Iterable[str]) -> list[TopicFacts]:
        wanted = set(types)
        return [t for t in self.topics.values() if t.msgtype in wanted]


def _frame(name: str | None) -> str:
    return (name or "").strip().lstrip("/")


def _velocity(msg: Any, msgtype: str) -> tuple[float, float]:
    """Forward speed and yaw rate of a Twist, TwistStamped or Odometry (its twist)."""
    if msgtype in dec.ODOM_TYPES:
        t = msg.twist.twist
    else:
        t = msg.twist if msgtype.endswith("TwistStamped") else msg
    return float(t.linear.x), float(t.angular.z)


def _bytes(path: Path) -> int:
    if path.is_dir():
        return sum(f.stat().st_size for f in path.iterdir() if f.is_file())
    return path.stat().st_size


def read_window_s(path: Path, duration_s: float) -> float:
    """Seconds of the bag the second pass reads: all of it up to :data:`READ_BYTES`, else the
    share of the bag those bytes hold (at least :data:`READ_MIN_S`). The light topics share
    chunks with the images and clouds, so a pass over them reads the whole bag's bytes."""
    size = _bytes(path)
    if size <= READ_BYTES or duration_s <= 0:
        return duration_s
    return min(duration_s, max(READ_MIN_S, duration_s * READ_BYTES / size))


def survey_bag(path: str | Path) -> Survey:
    """Read a bag's topics, the frames of their first messages, its tf tree and velocities.

    Two passes over the light topics: the first message of each odometry, cloud, image and
    camera-info topic; then the tf topics and every Twist, TwistStamped and Odometry message
    of the first :func:`read_window_s` seconds (the whole of any bag up to
    :data:`READ_BYTES`)."""
    with open_bag(path) as bag:
        topics = {n: TopicFacts(i) for n, i in bag.topics.items()}
        framed = dec.ODOM_TYPES + dec.CLOUD_TYPES + dec.IMAGE_TYPES + dec.CAMERA_INFO_TYPES
        first = {n for n, t in topics.items() if t.msgtype in framed and t.info.count}
        if first:
            for name, msgtype, _, msg in bag.messages(first):
                facts = topics[name]
                header = getattr(msg, "header", None)
                facts.frame = _frame(header.frame_id if header is not None else None)
                if msgtype in dec.ODOM_TYPES:
                    facts.child = _frame(msg.child_frame_id)
                if msgtype in dec.CLOUD_TYPES:
                    try:
                        z = dec.pointcloud2(msg).xyz[:, 2]
                    except MessageError as err:
                        raise MessageError(f"{bag.path}: topic {name}: {err}") from err
                    facts.z_span = float(z.max() - z.min()) if z.size >= PLANAR_MIN_POINTS \
                        else None
                first.discard(name)
                if not first:
                    break
        duration = max(0, bag.end_ns - bag.start_ns) / 1e9
        window = read_window_s(bag.path, duration)
        stop_ns = bag.start_ns + int(window * 1e9)
        tf_topics = {n for n, t in topics.items() if t.msgtype in dec.TF_TYPES}
        velocity = {n for n, t in topics.items()
                    if t.msgtype in dec.TWIST_TYPES + dec.ODOM_TYPES}
        edges: dict[str, Edge] = {}
        for name, msgtype, log_ns, msg in bag.messages(tf_topics | velocity):
            if log_ns > stop_ns:
                break
            if name in tf_topics:
                try:
                    pairs = dec.tf_transforms(msg)
                except MessageError as err:
                    raise MessageError(f"{bag.path}: topic {name} at stamp {log_ns} ns: "
                                       f"{err}") from err
                for parent, child, m in pairs:
                    if child not in edges:
                        edges[child] = Edge(parent, child, name, "static" in name, m)
                continue
            v, w = _velocity(msg, msgtype)
            facts = topics[name]
            facts.v.append(v)
            facts.w.append(w)
            if msgtype in dec.ODOM_TYPES:
                x, y, yaw, vx, vy, _ = dec.odometry_row(msg)
                facts.poses.append((dec.header_or_log_ns(msg, log_ns) / 1e9, x, y, yaw, vx, vy))
        return Survey(str(path), bag.storage, duration, topics, edges, window)


# ------------------------------------------------------------------------------ the decisions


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


@dataclass
class Draft:
    """The decisions of :func:`draft_pipeline`, rendered by :func:`render`."""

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
    wheel_offsets: list[tuple[float, float]] | None = None  # FL, FR, RL, RR from tf
    wheels_why: str = ""
    footprint_radius: float | None = None  # a planar cloud: the disc the robot stands on, m
    footprint_why: str = ""
    rate_hz: float | None = None  # traction.rate_hz, where the odometry is slower than default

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


def _describe(t: TopicFacts) -> str:
    text = f"{t.msgtype}, {t.info.count} message{'' if t.info.count == 1 else 's'}"
    if t.info.rate_hz >= 0.1:
        text += f", {t.info.rate_hz:.1f} Hz"
    if t.child is not None:
        return f"{text}, {t.frame or '(no frame)'} -> {t.child or '(no child frame)'}"
    return f"{text}, frame {t.frame}" if t.frame else text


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


def _connected(s: Survey, frame: str, anchors: set[str]) -> bool:
    """Whether ``frame`` reaches one of ``anchors`` along tf edges (either direction)."""
    neighbours: dict[str, set[str]] = {}
    for e in s.edges.values():
        neighbours.setdefault(e.parent, set()).add(e.child)
        neighbours.setdefault(e.child, set()).add(e.parent)
    todo, seen = [frame], {frame}
    while todo:
        f = todo.pop()
        if f in anchors:
            return True
        for n in neighbours.get(f, set()) - seen:
            seen.add(n)
            todo.append(n)
    return False


def _placed(s: Survey, d_frames: tuple[str, str], key: str, t: TopicFacts | None,
            notes: list[Note]) -> None:
    """A note when the frame of ``t`` (a cloud or camera) is not reachable from the robot."""
    if t is None:
        return
    odom_frame, base = d_frames
    frame = t.frame or ""
    if not frame:
        notes.append(Note(key, f"{t.name} has no header.frame_id: its frame is unknown"))
    elif not _connected(s, frame, {odom_frame, base}):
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


@dataclass(frozen=True)
class TwistFrame:
    """Which frame an Odometry's twist is in, told from its own poses."""

    frame: str | None  # "body", "parent", or None: could not tell
    windows: int  # moving windows compared
    err_body: float  # median |pose velocity - twist read as body|, m/s
    err_parent: float  # ... read as parent

    def text(self, topic: str) -> str:
        if not self.windows:
            return f"{topic} did not move enough to tell the frame of its twist"
        return (f"the twist of {topic} matches its poses' velocity "
                f"{'as ' + self.frame if self.frame else 'in neither frame clearly'}: median "
                f"error {self.err_body:.3f} m/s read as body, {self.err_parent:.3f} m/s as "
                f"parent, over {self.windows} moving {TWIST_WINDOW_S:g} s windows")


#: Length of the windows over which an odometry's pose velocity is compared with its twist, s.
TWIST_WINDOW_S = 0.5
#: The fewest moving windows to tell a twist's frame, how much better the chosen frame must fit
#: (median error at most this fraction of the other's), and by how much at least, m/s.
TWIST_MIN_WINDOWS, TWIST_RATIO, TWIST_MIN_GAP = 10, 0.5, 0.05


def twist_frame(poses: list[tuple[float, ...]]) -> TwistFrame:
    """Body or parent frame of an Odometry's twist (``odometry.twist_frame``), from its poses.

    Over windows of about :data:`TWIST_WINDOW_S`, the velocity of the pose (difference of the
    positions) is compared with the window's mean twist read as a body-frame velocity (rotated
    by the yaw) and as a parent-frame one; the frame whose median error is at most
    :data:`TWIST_RATIO` of the other's, and :data:`TWIST_MIN_GAP` below it, is the answer, when
    at least :data:`TWIST_MIN_WINDOWS` windows moved faster than 5 cm/s."""
    p = np.asarray(poses, dtype=float).reshape(-1, 6)
    if len(p) < 3:
        return TwistFrame(None, 0, math.nan, math.nan)
    t = p[:, 0]
    step = float(np.median(np.diff(t)))
    k = max(1, round(TWIST_WINDOW_S / step)) if step > 0 else 1
    if len(p) <= k:
        return TwistFrame(None, 0, math.nan, math.nan)
    dt = t[k:] - t[:-k]
    ok = dt > 0
    vel = np.stack([p[k:, 1] - p[:-k, 1], p[k:, 2] - p[:-k, 2]], 1) / np.where(ok, dt, 1)[:, None]
    yaw = p[:-k, 3] + np.angle(np.exp(1j * (p[k:, 3] - p[:-k, 3]))) / 2
    c = np.cumsum(np.vstack([np.zeros(2), p[:, 4:6]]), 0)
    twist = (c[k + 1:] - c[:-k - 1]) / (k + 1)  # mean of samples i..i+k
    cos, sin = np.cos(yaw), np.sin(yaw)
    as_body = np.stack([cos * twist[:, 0] - sin * twist[:, 1],
                        sin * twist[:, 0] + cos * twist[:, 1]], 1)
    moving = ok & (np.hypot(vel[:, 0], vel[:, 1]) > 0.05) & np.isfinite(vel).all(1) \
        & np.isfinite(twist).all(1)
    n = int(moving.sum())
    if n < TWIST_MIN_WINDOWS:
        return TwistFrame(None, n if n else 0, math.nan, math.nan)
    e_body = float(np.median(np.linalg.norm(vel - as_body, axis=1)[moving]))
    e_parent = float(np.median(np.linalg.norm(vel - twist, axis=1)[moving]))
    gap = abs(e_body - e_parent) >= TWIST_MIN_GAP  # a straight drive along x fits both
    frame = None if not gap else "body" if e_body <= TWIST_RATIO * e_parent else \
        "parent" if e_parent <= TWIST_RATIO * e_body else None
    return TwistFrame(frame, n, e_body, e_parent)


XY = tuple[float, float]


def _contacts(s: Survey, base: str) -> tuple[dict[str, XY], str]:
    """Positions (x, y) in ``base`` of the tf frames named as wheels or casters."""
    frames = sorted(f for f in {*s.edges, *(e.parent for e in s.edges.values())}
                    if CONTACT_NAMES.search(f.lower()))
    out: dict[str, XY] = {}
    for f in frames:
        m = _pose_in(s, f, base)
        if m is not None and math.hypot(m[0, 3], m[1, 3]) < 5.0:
            out[f] = (round(float(m[0, 3]), 3), round(float(m[1, 3]), 3))
    return out, ", ".join(f"{f} at ({x:.3f}, {y:.3f})" for f, (x, y) in out.items())


def wheel_offsets_from_tf(points: dict[str, XY]) -> list[XY] | None:
    """FL, FR, RL, RR from the wheel and caster frames: four or more wheels, the front-most and
    rear-most of each side; two wheels (a differential drive), the wheels and, on each side,
    the caster farthest along x from them. None when they do not make four contacts."""
    wheels = {f: p for f, p in points.items() if "wheel" in f.lower()}
    casters = {f: p for f, p in points.items() if "caster" in f.lower()}

    def sides(pts: dict[str, XY]) -> tuple[list[XY], ...]:
        left = sorted((p for p in pts.values() if p[1] > 0.01), reverse=True)
        right = sorted((p for p in pts.values() if p[1] < -0.01), reverse=True)
        return left, right

    wl, wr = sides(wheels)
    if len(wl) >= 2 and len(wr) >= 2 and wl[0][0] > wl[-1][0] and wr[0][0] > wr[-1][0]:
        return [wl[0], wr[0], wl[-1], wr[-1]]
    cl, cr = sides(casters)
    if len(wl) == 1 and len(wr) == 1 and cl and cr:
        far_l = max(cl, key=lambda p: abs(p[0] - wl[0][0]))
        far_r = max(cr, key=lambda p: abs(p[0] - wr[0][0]))
        if far_l[0] < wl[0][0] and far_r[0] < wr[0][0]:  # casters behind: the wheels are front
            return [wl[0], wr[0], far_l, far_r]
        if far_l[0] > wl[0][0] and far_r[0] > wr[0][0]:
            return [far_l, far_r, wl[0], wr[0]]
    return None


def draft_pipeline(s: Survey, name: str) -> Draft:
    """Decide the pipeline of the robot that recorded ``s``: topics, frames, limits, notes."""
    notes: list[Note] = []
    odom, cmd = _odom_and_cmd(s, notes)
    picks = {"odom": odom, "cmd": cmd}

    odom_t = s.topics.get(odom.topic) if odom.topic else None
    odom_frame = _frame(odom_t.frame if odom_t else None)
    base = _frame(odom_t.child if odom_t else None)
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

    clouds = _ranked(s.of_types(dec.CLOUD_TYPES), CLOUD_NAMES)
    cloud = clouds[0] if clouds else None
    picks["cloud"] = Pick("topics.cloud", cloud.name if cloud else None,
                          [t.name for t in clouds[1:]],
                          ("the only PointCloud2" if len(clouds) == 1 else
                           "the PointCloud2 ranked first by name") if cloud else
                          "no PointCloud2 in the bag: no gridmaps, traction labels only")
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
    if cmd_twist is not None and cmd_twist.frame == "parent" and not _has_cmd_twist_key():
        notes.append(Note("topics.cmd", f"{cmd_twist.text(cmd.topic or '')}; so its "
                          "twist.linear.x is not the forward speed, and no key says so for "
                          "topics.cmd: check that traction reads the forward speed from it"))
    v_lim, w_lim, limits_why = _limits(cmd_t, cmd_twist is not None
                                       and cmd_twist.frame == "parent")
    if limits_why and not s.read_all:
        limits_why += f" in the first {s.read_s:.0f} s of the bag"
    contacts, listed = _contacts(s, base)
    offsets = wheel_offsets_from_tf(contacts)
    if offsets is None:
        notes.append(Note("robot.wheel_offsets", "a bag does not say where the wheels touch the "
                          f"ground: set the four contact points (x forward, y left, m) in {base}"
                          + (f" (its tf has {listed})" if listed else "")))
        wheels_why = ""
    else:
        wheels_why = f"from the tf tree's wheel and caster frames, in {base}: {listed}"
    footprint, footprint_why = None, ""
    if cloud is not None and cloud.z_span is not None and cloud.z_span < PLANAR_Z_SPAN \
            and "footprint_radius" in ElevationConfig.model_fields:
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
    return Draft(name, picks, odom_frame, base, why, v_lim, w_lim, limits_why, notes,
                 image is not None and info is not None, odom_twist, cmd_twist, offsets,
                 wheels_why, footprint, footprint_why, rate_hz)


# ------------------------------------------------------------------------------ the YAML file


def _scalar(value: Any) -> str:
    """A YAML scalar or flow list that reads back as ``value``."""
    if value is None:
        return "null"
    if isinstance(value, str):
        plain = value and not re.search(r"[:#'\"{}\[\],&*!|>%@`]|^\s|\s$|^-", value)
        return value if plain and yaml.safe_load(value) == value else \
            '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_scalar(v) for v in value) + "]"
    return yaml.safe_dump(value, default_flow_style=True).split("\n")[0].removesuffix(" ...")


def _has_cmd_twist_key() -> bool:
    """Whether the pipeline says the frame of a command Odometry's twist."""
    return "cmd_twist_frame" in OdometryConfig.model_fields


def _nullable(key: str) -> bool:
    """Whether ``topics.<key>`` may be null (the robot has no such input)."""
    return type(None) in typing.get_args(TopicsConfig.model_fields[key].annotation)


def _cap(text: str) -> str:
    return text[:1].upper() + text[1:]


def _comment(text: str, indent: str = "", width: int = 96) -> list[str]:
    """``text`` as ``#`` lines wrapped to ``width``."""
    import textwrap

    hang = "  " if text.startswith("- ") else ""
    return [f"{indent}# {line}" for line in
            textwrap.wrap(text, width - len(indent) - 2, break_on_hyphens=False,
                          subsequent_indent=hang)] or [f"{indent}#"]


def _tree_lines(s: Survey) -> list[str]:
    children: dict[str, list[Edge]] = {}
    for e in s.edges.values():
        children.setdefault(e.parent, []).append(e)
    roots = sorted(p for p in children if p not in s.edges)
    lines: list[str] = []

    def walk(frame: str, depth: int) -> None:
        for e in sorted(children.get(frame, []), key=lambda e: e.child):
            kind = "static" if e.static else "dynamic"
            lines.append(f"#   {'  ' * depth}{e.parent} -> {e.child}  ({kind}, {e.topic})")
            walk(e.child, depth + 1)

    for root in roots:
        walk(root, 0)
    return lines


def _pose_in(s: Survey, frame: str, base: str) -> np.ndarray | None:
    """``base_T_frame`` from the first transform of each edge, or None if not connected."""
    def up(f: str) -> dict[str, np.ndarray]:  # ancestor -> ancestor_T_f
        out, acc, seen = {f: np.eye(4)}, np.eye(4), {f}
        while f in s.edges and s.edges[f].parent not in seen:
            acc = s.edges[f].transform @ acc
            f = s.edges[f].parent
            seen.add(f)
            out[f] = acc
        return out

    a_frame, a_base = up(frame), up(base)
    common = [f for f in a_frame if f in a_base]
    if not common:
        return None
    return np.linalg.inv(a_base[common[0]]) @ a_frame[common[0]]


def render(d: Draft, s: Survey) -> str:
    """The draft as a commented YAML pipeline (same survey and name -> same bytes)."""
    undecided = d.notes
    out = [f"# Pipeline `{d.name}`, written by `ctl-data init-pipeline` (ctl {__version__}) from",
           f"# {s.path} ({s.storage}, {s.duration_s:.1f} s, {len(s.topics)} topics).",
           "# Every key is documented in ctl_data/config.py; a key not written here takes its",
           "# default there. Check the choices below, then: ctl-data extract BAG --pipeline "
           "THIS_FILE"]
    if undecided:
        out.append("#")
        out.append("# Not decided from the bag (set these by hand):")
        for n in undecided:
            out += _comment(f"- {n.key}: {n.text}", "", 96)
    out += ["", f"name: {_scalar(d.name)}", "", "robot:"]
    robot = ROBOT_DEFAULTS
    if d.wheel_offsets is not None:
        out += _comment(f"Ground contacts (x forward, y left, m) FL, FR, RL, RR {d.wheels_why}.",
                        "  ")
        offsets = d.wheel_offsets
    else:
        out += _comment("Not in the bag: wheel contact points (x forward, y left) in frames.base, "
                        "m: FL, FR, RL, RR (the defaults: a Jackal's).", "  ")
        offsets = list(robot.wheel_offsets)
    out.append(f"  wheel_offsets: {_scalar([list(o) for o in offsets])}")
    if d.v_limits is not None and d.w_limits is not None:
        out += _comment(f"Limits {d.limits_why}; set the robot's own if you know them.", "  ")
        v_lim, w_lim = d.v_limits, d.w_limits
    else:
        out += _comment("No commands to read limits from: the defaults; set the robot's own.",
                        "  ")
        v_lim, w_lim = robot.v_limits, robot.w_limits
    out.append(f"  v_limits: {_scalar(list(v_lim))}     # m/s")
    out.append(f"  w_limits: {_scalar(list(w_lim))}    # rad/s")
    out.append(f"  height: {_scalar(robot.height)}    # m, not in a bag")
    out += ["", "frames:"]
    out += _comment(f"From {d.frames_why}.", "  ")
    out.append(f"  odom: {_scalar(d.odom_frame)}")
    out.append(f"  base: {_scalar(d.base_frame)}")
    if d.odom_twist is not None:
        out += ["", "odometry:"]
        out += _comment(_cap(d.odom_twist.text(d.topic("odom") or "")) + ".", "  ")
        out.append(f"  twist_frame: {d.odom_twist.frame or 'body'}")
    if d.cmd_twist is not None and d.cmd_twist.frame is not None and _has_cmd_twist_key():
        out += ["", "odometry:"] if d.odom_twist is None else []
        out += _comment(f"Of topics.cmd: {d.cmd_twist.text(d.topic('cmd') or '')}.", "  ")
        out.append(f"  cmd_twist_frame: {d.cmd_twist.frame}")
    if d.rate_hz is not None:
        odom_t = s.topics[d.topic("odom") or ""]
        out += ["", "traction:"]
        out += _comment(f"The filter clock at the odometry's rate ({odom_t.info.rate_hz:.1f} Hz; "
                        "the default is faster).", "  ")
        out.append(f"  rate_hz: {_scalar(d.rate_hz)}")
    if d.footprint_radius is not None:
        out += ["", "elevation:"]
        out += _comment(_cap(d.footprint_why) + ".", "  ")
        out.append(f"  footprint_radius: {_scalar(d.footprint_radius)}")
    out += ["", "topics:"]
    for key in ("odom", "cmd", "cloud", "image", "camera_info", "tf_static"):
        if key not in TopicsConfig.model_fields:  # pragma: no cover - a renamed key
            continue
        p = d.picks[key]
        t = s.topics.get(p.topic) if p.topic else None
        if p.why:
            out += _comment(_cap(p.why) + (f": {_describe(t)}" if t else "") + ".", "  ")
        if key == "cmd" and d.cmd_twist is not None:
            out += _comment(_cap(d.cmd_twist.text(p.topic or "")) + ".", "  ")
        if p.candidates:
            out += _comment("Other candidates: " + ", ".join(
                f"{c} [{s.topics[c].msgtype}]" for c in p.candidates) + ".", "  ")
        if p.topic is not None and key in ("image", "camera_info"):
            # features need weights and an encoder: written for the user to switch on
            out += [f"  # {key}: {_scalar(p.topic)}", f"  {key}: null"]
        elif p.topic is None and not _nullable(key):
            # left out: its default names a topic the bag lacks, so extract says which it has
            out.append(f"  # {key}: (none found; default {TopicsConfig.model_fields[key].default})")
        else:
            out.append(f"  {key}: {_scalar(p.topic)}")
    if s.edges:
        read = "" if s.read_all else f"; its first {s.read_s:.0f} s"
        out += ["", f"# The bag's tf tree (parent -> child; first transform of each edge{read}):"]
        out += _tree_lines(s)
    elif d.picks["cloud"].topic or d.picks["image"].topic:
        out += ["", "# The bag has no tf: sensor frames other than frames.odom and frames.base "
                "need 'extrinsics'."]
    out += ["", "contacts:"]
    out += _comment("Geometry only: the samples read the geometric layer"
                    + (" (the camera's features: see the notes above)." if d.camera else "."),
                    "  ")
    out.append("  layers: [geo_trav]")
    return "\n".join(out) + "\n"


def _check(text: str, where: str) -> PipelineConfig:
    data = yaml.safe_load(text)
    if not isinstance(data, dict):  # pragma: no cover - render writes a mapping
        raise ConfigError(f"{where}: init-pipeline wrote no mapping")
    return pipeline_from_dict(data, source=where)


def init_pipeline(bag: str | Path, out: str | Path, name: str | None = None) -> Draft:
    """Survey ``bag``, decide its pipeline, write it to ``out`` (never over an existing file).

    The text is checked with the pipeline loader before it is written; what could not be
    decided is logged as a warning (and is in the file's comments)."""
    out = Path(out)
    if out.exists():
        raise ConfigError(f"{out}: already exists; init-pipeline never overwrites a file: give "
                          "another --out, or remove it first")
    s = survey_bag(bag)
    d = draft_pipeline(s, name or out.stem)
    text = render(d, s)
    _check(text, str(out))
    try:
        atomic_write_text(out, text)
    except OSError as err:
        raise ConfigError(f"{out}: cannot write the pipeline: {err}") from err
    for n in d.notes:
        log.warning("not decided: %s: %s", n.key, n.text)
    return d
