"""The single time-ordered pass over one bag (used by :mod:`ctl_data.extract.run`).

Odometry and commands are collected into arrays (the traction stage needs the whole series);
point clouds wait in a small heap until odometry (and the tf tree between the robot and the
cloud's frame) has passed their stamp, so their pose can be interpolated, then go to the gridmap
mapper with the nearest image; snapshots are taken every ``1 / snapshots.rate_hz`` once odometry
is ``SNAPSHOT_LATENCY_NS`` past them. Memory stays bounded: only the last few images (still
compressed) and the pending clouds are held.

Frames (:class:`~ctl_data.tf.TransformBuffer`, one per bag): the tree is ``topics.tf_static``
(read first), the dynamic ``/tf`` beside it (:func:`~ctl_data.tf.tf_topics`, read in the pass),
the pipeline's ``extrinsics`` (each replaces the bag's edge of its frame) and the odometry
itself: its messages' ``header.frame_id`` (the world frame W) and ``child_frame_id`` (the robot
frame R) name the edge ``W -> R`` they give, which the odometry owns (a ``/tf`` copy of it is
dropped and counted), so a cloud registered in W and the robot's pose agree exactly. Where the
messages leave the frames empty, ``frames.odom`` / ``frames.base`` name them. A cloud in frame F
at stamp t is fused with ``odom_T_base`` = the odometry at t and ``base_T_sensor`` = the tree's
``R_T_F`` at t, whatever F is: a sensor on the robot, R itself, or W (or a frame above it, e.g.
``map``) where the cloud is already registered. A camera image is placed at its own stamp.

Time is bounded by the data, not by the span of its stamps: an odometry gap longer than
``snapshots.max_gap`` stops the snapshot clock (the stretch before it is finished, clouds
stamped inside the gap are dropped and counted, the clock restarts with the odometry after it),
and odometry going back by more than that is refused at once (a clock reset, or one wrong
stamp: a stamp years ahead followed by the real ones).
"""

from __future__ import annotations

import bisect
import dataclasses
import heapq
import logging
from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np

from ctl_data.bags import Bag
from ctl_data.bags import clocks as clk
from ctl_data.bags import decode as dec
from ctl_data.config import TopicsConfig
from ctl_data.errors import MessageError, StageError, TransformError
from ctl_data.extract.series import Series
from ctl_data.extract.views import GridmapsView
from ctl_data.frames import PoseTrack, transform_matrix
from ctl_data.tf import TransformBuffer, tf_topics
from ctl_data.traction.measured import MotionSensors

if TYPE_CHECKING:
    from tqdm import tqdm

    from ctl_data.maps.mapper import GridMapper

log = logging.getLogger(__name__)

# A snapshot at time s is taken once odometry has passed s + SNAPSHOT_LATENCY, so that clouds
# stamped up to s (which may be logged a little after s) are fused into it.
SNAPSHOT_LATENCY_NS = 200_000_000
# An image is paired with a cloud when their stamps differ by at most this much.
IMAGE_PAIRING_NS = 50_000_000
IMAGE_BUFFER = 8
# A cloud whose frame the tree has not reached by its stamp waits; once the odometry is this far
# past it the tree is taken to have stopped there (the cloud is counted, not fused).
TF_WAIT_NS = 2_000_000_000
# The pose track and the tree's dynamic samples keep the last KEEP_POSES_NS of odometry (and what
# a waiting cloud or the next snapshot needs); older ones are dropped as the pass goes, every
# FORGET_EVERY poses, so that their memory does not grow with the bag (issue 30: an hour of
# 50 Hz odometry is 180 000 poses, twice: 25-35 MB in doubling arrays). A cloud stamped before
# what is kept (logged more than this long after its stamp) is counted as ``clouds_late``.
KEEP_POSES_NS = 30_000_000_000
FORGET_EVERY = 1024


class BagProgress:
    """Bag-seconds progress (tqdm), or nothing."""

    def __init__(self, enabled: bool, total_s: float, desc: str, position: int = 0) -> None:
        self.bar: tqdm[Any] | None = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=round(total_s, 1), unit="bag-s", desc=desc, position=position,
                            dynamic_ncols=True, leave=True,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} "
                            "bag-s [{elapsed}<{remaining}, {rate_fmt}]")
        self.t0 = 0
        self.done = 0.0

    def update(self, log_ns: int) -> None:
        if self.bar is None:
            return
        if not self.t0:
            self.t0 = log_ns
        now = round((log_ns - self.t0) / 1e9, 1)
        if now > self.done:
            self.bar.update(now - self.done)
            self.done = now

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class BagPass:
    """State of the single time-ordered pass over one bag.

    Odometry is always read; commands when ``commands`` (the traction stage); clouds, and
    images when ``maps.visual`` is set, when ``maps`` is given (the gridmaps product: its view
    of the config, and the mapper they are fed to)."""

    def __init__(self, bag: Bag, topics: TopicsConfig, commands: bool,
                 maps: GridmapsView | None = None, mapper: GridMapper | None = None,
                 cmd_twist_frame: str = "body", measured: bool = False,
                 imu_axis: str = "z") -> None:
        if (maps is None) != (mapper is None):
            # a caller's mistake, not bad input: no one-line `error:` for it
            raise ValueError("BagPass: the pass feeds a mapper with the gridmaps sections: give "
                             "both maps and mapper, or neither")
        self.bag, self.topics, self.commands = bag, topics, commands
        self.cmd_twist_frame = cmd_twist_frame  # of an Odometry as the command (traction's)
        self.maps, self.mapper = maps, mapper
        self.visual = maps is not None and maps.visual is not None
        # numpy chunks, not lists of tuples (ctl_data.extract.series: 5x less for long bags)
        self.odom_ns, self.odom = Series(0, np.int64), Series(6, np.float64)
        self.cmd_ns, self.cmd = Series(0, np.int64), Series(2, np.float64)
        # traction.measured_motion=imu: the IMU's yaw rates and the GPS fixes
        self.measured, self.imu_axis = measured, imu_axis
        self.imu_ns, self.imu_wz = Series(0, np.int64), Series(0, np.float64)
        self.gps_ns, self.gps = Series(0, np.int64), Series(4, np.float64)
        self.clocks: dict[str, clk.TopicClock] = {}  # where each topic's messages go in time
        self.track = PoseTrack()
        self.pending: list[tuple[int, int, dec.Cloud]] = []  # heap by stamp
        self.images: deque[tuple[int, str, Any]] = deque(maxlen=IMAGE_BUFFER)
        self.period_ns = int(1e9 / maps.snapshots.rate_hz) if maps is not None else 0
        self.gap_ns = int(round(maps.snapshots.max_gap * 1e9)) if maps is not None else 0
        self.gaps: list[tuple[int, int]] = []  # (last stamp before, first after) of each gap
        # images through the backbone at visual.rate_hz (small slack for stamp jitter)
        self.image_period_ns = (int(0.9e9 / maps.visual.rate_hz)
                                if maps is not None and maps.visual is not None else 0)
        self.last_image_ns = -(2**62)
        self.next_snap: int | None = None
        self.counts = {"clouds": 0, "clouds_before_odom": 0, "clouds_after_odom": 0,
                       "images": 0, "images_failed": 0, "clouds_with_image": 0, "snapshots": 0,
                       "odom_gaps": 0, "clouds_in_odom_gap": 0, "clouds_late": 0}
        self.tf = TransformBuffer(str(bag.path))
        self.tf_static_topic, self.tf_topic = tf_topics(topics.tf_static, bag.topics,
                                                        str(bag.path))
        self.world, self.robot = "", ""  # the odometry's frames (read_static)
        self.odom_origin = f"odometry {topics.odom}"
        self.tf_misses = {"clouds_outside_tf": 0, "images_outside_tf": 0}
        self.first_miss: dict[str, str] = {}  # the first reason of each kind of miss
        self.counts_world_clouds = 0  # clouds registered in a world frame (odom, map)
        self.camera: dec.CameraModel | None = None
        self._seq = 0
        self._frames: dict[str, Any] | None = None  # frames_used, kept once the pass is over
        self.forgot_ns = -(2**62)  # poses and tree samples before this stamp are dropped
        self._poses_since_forget = 0

    # -- static inputs read before the main pass --------------------------------------------
    def read_static(self) -> None:
        """The odometry's frames, the static tree (tf_static, then the pipeline's extrinsics)
        and the camera model; the camera's frame must be connected to the robot's."""
        maps, topics = self.maps, self.topics
        if maps is None:  # odometry and commands need no frames
            return
        self.world, self.robot = maps.frames.odom, maps.frames.base
        for _, _, _, msg in self.bag.messages([topics.odom]):
            self.world = msg.header.frame_id.lstrip("/") or self.world
            self.robot = msg.child_frame_id.lstrip("/") or self.robot
            break
        if self.tf_static_topic is not None:
            for topic, _, log_ns, msg in self.bag.messages([self.tf_static_topic]):
                self.tf.add_message(msg, topic, static=True, log_ns=log_ns)
        self.tf.own(self.robot, self.odom_origin)
        # frames.base names the robot frame where the bag's tree does not have it
        parent = maps.frames.base if maps.frames.base in self.tf else self.robot
        for child, t in maps.extrinsics.items():
            self.tf.set_static(parent, child, transform_matrix(t.translation, t.rotation),
                               origin=f"extrinsics.{child}", override=True)
        if self.visual:
            assert topics.camera_info is not None
            for _, _, _, msg in self.bag.messages([topics.camera_info]):
                try:
                    self.camera = dec.camera_info(msg)
                except MessageError as err:
                    raise MessageError(f"{self.bag.path}: topic {topics.camera_info}: "
                                       f"{err}") from err
                break
            if self.camera is None:
                raise StageError(f"{self.bag.path}: no message on {topics.camera_info}")
            if self.tf_topic is None:  # nothing can connect it later: refuse before the pass
                self.tf.path(self.robot, self.camera.frame_id)
        differ = [f"frames.{k} is {mine!r}" for k, mine, got in (
            ("odom", maps.frames.odom, self.world), ("base", maps.frames.base, self.robot))
            if mine != got]
        if differ:
            log.info("%s: the odometry's frames are %r -> %r (%s: used where a message leaves "
                     "them empty)", self.bag.path, self.world, self.robot, ", ".join(differ))

    def frames_used(self) -> dict[str, Any]:
        """For the manifest: the frames the maps were made in and where the tree came from."""
        if self._frames is not None:  # the pass is over (_release)
            return self._frames
        return {"world": self.world, "robot": self.robot, "tf_static": self.tf_static_topic,
                "tf": self.tf_topic, "tree": self.tf.describe(),
                "dropped_tf_samples": dict(self.tf.dropped), **self.tf_misses,
                "clouds_in_world_frame": self.counts_world_clouds,
                "first_miss": self.first_miss}

    def read_clocks(self, topics: list[str]) -> None:
        """Each topic's header clock against the receive times (:mod:`ctl_data.bags.clocks`);
        one line where some are moved onto the receive clock."""
        self.clocks = clk.place(clk.survey_clocks(self.bag, topics), self.topics.clock)
        line = clk.summary(self.clocks)
        if line is not None:
            log.info("%s: %s", self.bag.path, line)

    def clocks_used(self) -> dict[str, Any]:
        """For the manifest: per topic, its header offset and where its messages were placed."""
        return {"mode": self.topics.clock, "line": clk.summary(self.clocks),
                "topics": {n: c.describe() for n, c in self.clocks.items()}}

    def _ns(self, topic: str, msg: Any, log_ns: int) -> int:
        return clk.placed_ns(self.clocks.get(topic), clk.message_header_ns(msg), log_ns)

    # -- the main pass ----------------------------------------------------------------------
    def run(self, progress: BagProgress) -> None:
        t = self.topics
        maps = self.maps is not None
        topics = [t.odom]
        if self.commands and t.cmd != t.odom:
            topics.append(t.cmd)
        if self.commands and self.measured:
            topics += [n for n in (t.imu, t.gps) if n is not None and n not in topics]
        if maps:
            assert t.cloud is not None  # planning required it
            topics.append(t.cloud)
        if self.visual:
            assert t.image is not None
            topics.append(t.image)
        if maps and self.tf_topic is not None:
            topics.append(self.tf_topic)
        self.read_clocks(topics)
        both = self.commands and t.cmd == t.odom  # one topic, two roles (pose and command)
        for topic, msgtype, log_ns, msg in self.bag.messages(topics):
            progress.update(log_ns)
            if topic == t.odom:
                ns = self._ns(topic, msg, log_ns)
                self.odom_ns.append(ns)
                self.odom.append(dec.odometry_row(msg))
                if both:
                    self.cmd_ns.append(ns)
                    self.cmd.append(dec.command_row(msg, msgtype, self.cmd_twist_frame))
                if maps:
                    pose = dec.odometry_pose(msg)
                    if np.all(np.isfinite(pose)):
                        self._pose(ns, pose)
            elif topic == self.tf_topic:
                c = self.clocks.get(topic)
                self.tf.add_message(msg, topic, static=False, log_ns=log_ns,
                                    shift_ns=None if c is not None and c.placed == "receive"
                                    else (c.shift_ns if c is not None else 0))
            elif topic == t.cmd:
                self.cmd_ns.append(self._ns(topic, msg, log_ns))
                self.cmd.append(dec.command_row(msg, msgtype, self.cmd_twist_frame))
            elif self.measured and topic == t.imu:
                self.imu_ns.append(self._ns(topic, msg, log_ns))
                self.imu_wz.append(dec.imu_yaw_rate(msg, self.imu_axis))
            elif self.measured and topic == t.gps:
                self.gps_ns.append(self._ns(topic, msg, log_ns))
                self.gps.append(dec.navsat_row(msg))
            elif topic == t.cloud:
                try:
                    cloud = dec.cloud(msg, msgtype, log_ns)
                except MessageError as err:
                    raise MessageError(f"{self.bag.path}: topic {topic}: {err}") from err
                cloud = dataclasses.replace(cloud, stamp_ns=self._ns(topic, msg, log_ns))
                self.counts["clouds"] += 1
                heapq.heappush(self.pending, (cloud.stamp_ns, self._seq, cloud))
                self._seq += 1
            elif topic == t.image:
                self.images.append((self._ns(topic, msg, log_ns), msgtype, msg))
        if maps and len(self.track):
            self._drain(self.track.last_ns + SNAPSHOT_LATENCY_NS, final=True)
            self.counts["clouds_after_odom"] += len(self.pending)
            self.pending.clear()
        if maps:
            self._release()

    def _release(self) -> None:
        """The pass is over: keep what the manifest reads of the tree, drop the pose track and
        the tree's samples (an hour of 50 Hz odometry is 20 to 35 MB of them) before the
        traction stage runs."""
        self._frames = self.frames_used()
        self.track = PoseTrack()
        self.tf = TransformBuffer(str(self.bag.path))

    def _pose(self, ns: int, pose: tuple[float, ...]) -> None:
        """One odometry pose: the track, the tree's edge world -> robot, then due clouds;
        across a gap the snapshot clock restarts, a step back beyond it is refused."""
        if sum(v * v for v in pose[3:]) < 1e-12:
            raise MessageError(f"{self.bag.path}: topic {self.topics.odom}: the pose of "
                               f"{self.robot!r} in {self.world!r} at stamp {ns} ns has a "
                               f"zero-norm quaternion")
        if len(self.track):
            last = self.track.last_ns
            if last - ns > self.gap_ns:
                raise MessageError(
                    f"{self.bag.path}: topic {self.topics.odom} (topics.odom): time goes "
                    f"backwards by {(last - ns) / 1e9:.3f} s at stamp {ns} ns (after {last} ns; "
                    f"more than snapshots.max_gap={self.gap_ns / 1e9:g} s): a clock reset or a "
                    "wrong stamp; split the bag there or fix the stamp")
            if ns - last > self.gap_ns:
                self._end_stretch(ns)
        n = len(self.track)
        self.track.append(ns, pose)
        if len(self.track) == n:  # out of order or repeated: the traction stage counts those
            return
        self.tf.add_samples(self.world, self.robot, np.array([ns]), np.array([pose[:3]]),
                            np.array([pose[3:]]), origin=self.odom_origin)
        if self.next_snap is None:
            self.next_snap = ns + self.period_ns
        self._drain(self.track.last_ns)
        self._poses_since_forget += 1
        if self._poses_since_forget >= FORGET_EVERY:
            self._forget()

    def _forget(self) -> None:
        """Drop the poses and tree samples no cloud or snapshot can still ask for: older than
        KEEP_POSES_NS before the last pose, the first waiting cloud and the next snapshot (less
        the image pairing window, for the camera of the oldest cloud)."""
        self._poses_since_forget = 0
        cut = self.track.last_ns - KEEP_POSES_NS
        if self.pending:
            cut = min(cut, self.pending[0][0])
        if self.next_snap is not None:
            cut = min(cut, self.next_snap)
        cut -= IMAGE_PAIRING_NS
        if cut <= self.forgot_ns:
            return
        self.forgot_ns = cut
        self.track.forget_before(cut, least=FORGET_EVERY)
        self.tf.forget_before(cut, least=FORGET_EVERY)

    def _end_stretch(self, resume_ns: int) -> None:
        """An odometry gap up to ``resume_ns``: finish the snapshots of the stretch before it,
        drop the clouds stamped inside it, restart the snapshot clock after it."""
        last = self.track.last_ns
        self._drain(last + SNAPSHOT_LATENCY_NS, final=True)
        kept = [c for c in self.pending if c[0] >= resume_ns]
        self.counts["clouds_in_odom_gap"] += len(self.pending) - len(kept)
        heapq.heapify(kept)
        self.pending = kept
        self.gaps.append((last, resume_ns))
        self.counts["odom_gaps"] += 1
        self.next_snap = None

    def _in_gap(self, ns: int) -> bool:
        i = bisect.bisect_right(self.gaps, (ns, 2**63)) - 1
        return i >= 0 and self.gaps[i][0] < ns < self.gaps[i][1]

    def _tf_ready(self, cloud: dec.Cloud, now: int) -> bool:
        """The tree reaches the cloud's frame at its stamp, or the odometry is TF_WAIT_NS past
        it (stop waiting: a frame connected later, or a tree that stopped, misses the cloud)."""
        try:
            latest = self.tf.latest(self.robot, cloud.frame_id)
        except TransformError:  # not connected (yet)
            latest = -float("inf")
        return cloud.stamp_ns <= latest or now - cloud.stamp_ns > TF_WAIT_NS

    def _drain(self, now: int, final: bool = False) -> None:
        while True:
            c = self.pending[0][0] if self.pending else None
            s = self.next_snap
            assert s is not None
            if c is not None and c <= min(now, s):
                if not final and not self._tf_ready(self.pending[0][2], now):
                    return  # the tree has not caught up with this cloud yet
                self._integrate(heapq.heappop(self.pending)[2])
            elif s + SNAPSHOT_LATENCY_NS <= now and (not final or s <= self.track.last_ns):
                assert self.mapper is not None
                try:
                    self.mapper.snapshot(s, self.track.at(s))
                except StageError as err:  # the mapper's messages do not know the bag
                    raise StageError(f"{self.bag.path}: {err}") from err
                self.counts["snapshots"] += 1
                self.next_snap = s + self.period_ns
            else:
                return

    def _miss(self, key: str, err: TransformError, what: str) -> None:
        self.tf_misses[key] += 1
        self.first_miss.setdefault(key, f"{err} ({what})")

    def _integrate(self, cloud: dec.Cloud) -> None:
        if cloud.stamp_ns < self.track.first_ns:
            self.counts["clouds_before_odom"] += 1
            return
        if cloud.stamp_ns < self.forgot_ns + IMAGE_PAIRING_NS:  # its poses are gone
            self.counts["clouds_late"] += 1
            return
        if self.gaps and self._in_gap(cloud.stamp_ns):  # no pose there to put it at
            self.counts["clouds_in_odom_gap"] += 1
            return
        assert self.maps is not None
        assert self.mapper is not None
        odom_T_base = self.track.at(cloud.stamp_ns)
        try:
            base_T_sensor = self.tf.lookup(self.robot, cloud.frame_id, cloud.stamp_ns)
        except TransformError as err:  # not connected, or outside the tree's samples
            self._miss("clouds_outside_tf", err,
                       f"cloud on {self.topics.cloud} at stamp {cloud.stamp_ns} ns")
            return
        if cloud.frame_id.lstrip("/") in self.tf.ancestors(self.robot):
            # registered in the world (odom, map): no sensor origin to measure ranges from, so
            # the points are handed in the robot frame at their stamp (ranges from the robot)
            pts = cloud.xyz.astype(np.float64) @ base_T_sensor[:3, :3].T + base_T_sensor[:3, 3]
            cloud = dataclasses.replace(cloud, frame_id=self.robot,
                                        xyz=pts.astype(np.float32))
            base_T_sensor = np.eye(4)
            self.counts_world_clouds += 1
        image = None
        base_T_camera = None
        due = cloud.stamp_ns - self.last_image_ns >= self.image_period_ns
        if self.visual and self.images and due:
            stamp, msgtype, msg = min(self.images, key=lambda im: abs(im[0] - cloud.stamp_ns))
            if abs(stamp - cloud.stamp_ns) <= IMAGE_PAIRING_NS:
                base_T_camera = self._camera_at(stamp, cloud.stamp_ns)
            if base_T_camera is not None:
                self.counts["images"] += 1
                try:
                    image = dec.image_rgb(msg, msgtype)
                    self.counts["clouds_with_image"] += 1
                    self.last_image_ns = cloud.stamp_ns
                except MessageError:
                    self.counts["images_failed"] += 1
        try:
            self.mapper.add_cloud(
                cloud, odom_T_base, base_T_sensor,
                image=image, camera=self.camera if image is not None else None,
                base_T_camera=base_T_camera if image is not None else None,
            )
        except (MessageError, StageError) as err:  # the mapper's messages do not know the bag
            raise type(err)(f"{self.bag.path}: topic {self.topics.cloud}: {err}") from err

    def _camera_at(self, image_ns: int, cloud_ns: int) -> np.ndarray | None:
        """The camera at the image's stamp, in the robot frame at the cloud's stamp (the mapper
        places the cloud's points with the robot pose at the cloud's stamp); None (counted)
        where the tree has no transform at that stamp."""
        assert self.camera is not None
        try:
            base_T_camera = self.tf.lookup(self.robot, self.camera.frame_id, image_ns)
        except TransformError as err:
            self._miss("images_outside_tf", err, f"image on {self.topics.image} at stamp "
                       f"{image_ns} ns")
            return None
        if image_ns == cloud_ns or not self.track.covers(image_ns):
            return base_T_camera
        # the robot moved between the two stamps: base(cloud) <- base(image) <- camera
        moved: np.ndarray = (np.linalg.inv(self.track.at(cloud_ns)) @ self.track.at(image_ns)
                             @ base_T_camera)
        return moved

    def check(self) -> None:
        if self.mapper is not None and "clouds_outside_tf" in self.first_miss and \
                self.mapper.counts["clouds"] == 0:
            raise TransformError(f"none of the {self.counts['clouds']} clouds could be placed "
                                 f"in the robot frame {self.robot!r}: "
                                 f"{self.first_miss['clouds_outside_tf']}")
        if self.visual and self.counts["images"] == 0 and self.tf_misses["images_outside_tf"]:
            raise TransformError(f"none of the {self.tf_misses['images_outside_tf']} images "
                                 f"paired with a cloud could be placed in the robot frame "
                                 f"{self.robot!r}: {self.first_miss['images_outside_tf']}")
        if self.visual and self.counts["images"] and self.counts["images_failed"] == \
                self.counts["images"]:
            raise MessageError(f"{self.bag.path}: topic {self.topics.image}: none of the "
                               f"{self.counts['images']} images decodes")


def odom_arrays(p: BagPass) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return p.odom_ns.array(), p.odom.array(), p.cmd_ns.array(), p.cmd.array()


def sensor_arrays(p: BagPass) -> MotionSensors | None:
    """The IMU's yaw rates and the GPS fixes of the pass (None unless it read them)."""
    if not p.measured:
        return None
    return MotionSensors(p.imu_ns.array(), p.imu_wz.array(), p.gps_ns.array(), p.gps.array())
