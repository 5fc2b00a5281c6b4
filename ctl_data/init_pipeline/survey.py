"""What a bag says about itself, read off it for ``ctl-data init-pipeline``.

:func:`survey_bag` reads a bag's topics, types, counts and rates; the frame of the first
odometry, cloud, image and camera-info message; the tf tree (parent/child pairs of
``/tf_static`` and ``/tf``, with each edge's first transform); and the forward speeds and yaw
rates of every velocity source (Twist, TwistStamped, Odometry). The result, a :class:`Survey`,
is what the decisions (:mod:`ctl_data.init_pipeline.decide`) and the YAML file
(:mod:`ctl_data.init_pipeline.rendering`) read: neither opens a bag. Nothing here knows about
pipelines or YAML.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ctl_data.bags import TopicInfo, open_bag
from ctl_data.bags import decode as dec
from ctl_data.errors import MessageError

#: Bytes of a bag read for its tf tree and velocities (a larger bag: its first seconds only,
#: at least READ_MIN_S), so that init-pipeline takes well under 2 s on any bag.
READ_BYTES, READ_MIN_S = 64_000_000, 20.0
#: The fewest points of a cloud's first message for its height span (:attr:`TopicFacts.z_span`).
PLANAR_MIN_POINTS = 10
#: The most points of a cloud's first message whose spacing is measured (evenly subsampled; the
#: spacing is then that of the subsample, an upper bound of the cloud's own).
SPACING_POINTS = 4000
#: The most IMU messages per topic read for the measured motion (its yaw axis), and the GPS
#: fixes that show a GPS is there.
MOTION_SAMPLES, GPS_SAMPLES = 1500, 20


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
    gyro: list[tuple[float, float, float, float]] = field(default_factory=list)  # Imu: t, x, y, z
    ranges: tuple[float, float, float] | None = None  # LaserScan: range_min, range_max, step rad
    fixes: int = 0  # NavSatFix: messages with a fix (status >= 0) read
    spacing: float | None = None  # a cloud's first message: median nearest-neighbour distance, m
    range_p95: float | None = None  # ... and the 95th percentile of its points' range, m
    z_level: float | None = None  # ... and their median height in its frame, m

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


def frame_name(name: str | None) -> str:
    """A frame id as the pipeline writes it: no surrounding blanks, no leading slash."""
    return (name or "").strip().lstrip("/")


def _velocity(msg: Any, msgtype: str) -> tuple[float, float]:
    """Forward speed and yaw rate of a Twist, TwistStamped or Odometry (its twist)."""
    if msgtype in dec.ODOM_TYPES:
        t = msg.twist.twist
    else:
        t = msg.twist if msgtype.endswith("TwistStamped") else msg
    return float(t.linear.x), float(t.angular.z)


def _cloud_geometry(facts: TopicFacts, xyz: np.ndarray) -> None:
    """Point spacing, range and height of a cloud's first message (at least
    :data:`PLANAR_MIN_POINTS` points; at most :data:`SPACING_POINTS` of them, evenly taken)."""
    if len(xyz) < PLANAR_MIN_POINTS:
        return
    from scipy.spatial import cKDTree

    pts = np.asarray(xyz[:: max(1, len(xyz) // SPACING_POINTS)], dtype=np.float64)
    dist, _ = cKDTree(pts).query(pts, k=2)
    facts.spacing = float(np.median(dist[:, 1]))
    facts.range_p95 = float(np.percentile(np.linalg.norm(pts, axis=1), 95))
    facts.z_level = float(np.median(pts[:, 2]))


def _motion_pass(bag: Any, topics: dict[str, TopicFacts], motion: set[str], stop_ns: int) -> None:
    """The IMU topics' first :data:`MOTION_SAMPLES` messages, the GPS topics' first
    :data:`GPS_SAMPLES` fixes (within the read window): enough to tell an IMU's yaw axis and
    that a GPS has fixes, without decoding a 400 Hz IMU's whole stream."""
    left = set(motion)
    for name, msgtype, log_ns, msg in bag.messages(motion):
        if log_ns > stop_ns:
            break
        facts = topics[name]
        if name in left:
            _motion_sample(facts, msgtype, msg, log_ns)
            if len(facts.gyro) >= MOTION_SAMPLES or facts.fixes >= GPS_SAMPLES:
                left.discard(name)
                if not left:
                    break


def _motion_sample(facts: TopicFacts, msgtype: str, msg: Any, log_ns: int) -> None:
    """An IMU's gyro rates (at the message's stamp), or a GPS fix counted."""
    if msgtype in dec.IMU_TYPES:
        av = msg.angular_velocity
        facts.gyro.append((dec.header_or_log_ns(msg, log_ns) / 1e9, float(av.x), float(av.y),
                           float(av.z)))
    elif int(msg.status.status) >= 0:
        facts.fixes += 1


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
                facts.frame = frame_name(header.frame_id if header is not None else None)
                if msgtype in dec.ODOM_TYPES:
                    facts.child = frame_name(msg.child_frame_id)
                if msgtype in dec.CLOUD_TYPES:
                    try:
                        xyz = dec.cloud(msg, msgtype).xyz
                    except MessageError as err:
                        raise MessageError(f"{bag.path}: topic {name}: {err}") from err
                    z = xyz[:, 2]
                    _cloud_geometry(facts, xyz)
                    facts.z_span = float(z.max() - z.min()) if z.size >= PLANAR_MIN_POINTS \
                        else None
                if msgtype in dec.SCAN_TYPES:
                    facts.ranges = (float(msg.range_min), float(msg.range_max),
                                    abs(float(msg.angle_increment)))
                first.discard(name)
                if not first:
                    break
        duration = max(0, bag.end_ns - bag.start_ns) / 1e9
        window = read_window_s(bag.path, duration)
        stop_ns = bag.start_ns + int(window * 1e9)
        tf_topics = {n for n, t in topics.items() if t.msgtype in dec.TF_TYPES}
        velocity = {n for n, t in topics.items()
                    if t.msgtype in dec.TWIST_TYPES + dec.ODOM_TYPES}
        motion = {n for n, t in topics.items() if t.msgtype in dec.IMU_TYPES + dec.GPS_TYPES}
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
        if motion:
            _motion_pass(bag, topics, motion, stop_ns)
        return Survey(str(path), bag.storage, duration, topics, edges, window)

