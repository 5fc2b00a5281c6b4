"""Deserialised ROS messages -> numpy. Pure functions; no bag access.

Types are the rosbags names (``nav_msgs/msg/Odometry``); ROS 1 types map to the same names.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from ctl_data.errors import MessageError

ODOM_TYPES = ("nav_msgs/msg/Odometry",)
TWIST_TYPES = ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")
CLOUD_TYPES = ("sensor_msgs/msg/PointCloud2",)
IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
CAMERA_INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)
TF_TYPES = ("tf2_msgs/msg/TFMessage",)
# topics.cmd: a velocity command, or an odometry taken as the nominal motion (wheel odometry
# against a visual or lidar odometry as the measured one)
CMD_TYPES = (*TWIST_TYPES, *ODOM_TYPES)


def stamp_ns(header_stamp: Any) -> int:
    """builtin_interfaces/Time -> int ns."""
    return int(header_stamp.sec) * 1_000_000_000 + int(header_stamp.nanosec)


def header_or_log_ns(msg: Any, log_ns: int) -> int:
    """The header stamp when the message has a non-zero one, else the bag's log time."""
    header = getattr(msg, "header", None)
    if header is not None:
        ns = stamp_ns(header.stamp)
        if ns > 0:
            return ns
    return log_ns


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(x, y, z, w) -> 3x3 rotation matrix."""
    x, y, z, w = (float(v) for v in q)
    n = x * x + y * y + z * z + w * w
    if n < 1e-12:
        raise MessageError("zero-norm quaternion")
    s = 2.0 / n
    return np.array(
        [
            [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
            [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
            [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
        ]
    )


def odometry_row(msg: Any) -> tuple[float, float, float, float, float, float]:
    """nav_msgs/Odometry -> (x, y, yaw, twist_linear_x, twist_linear_y, twist_angular_z)."""
    p = msg.pose.pose.position
    q = msg.pose.pose.orientation
    t = msg.twist.twist
    return (
        float(p.x),
        float(p.y),
        yaw_from_quaternion(q.x, q.y, q.z, q.w),
        float(t.linear.x),
        float(t.linear.y),
        float(t.angular.z),
    )


def twist_row(msg: Any, msgtype: str) -> tuple[float, float]:
    """geometry_msgs/Twist or TwistStamped -> (v, w)."""
    t = msg.twist if msgtype.endswith("TwistStamped") else msg
    return float(t.linear.x), float(t.angular.z)


def command_row(msg: Any, msgtype: str, twist_frame: str = "body") -> tuple[float, float]:
    """A ``topics.cmd`` message -> (v, w): Twist, TwistStamped, or an Odometry's twist as the
    body's forward speed and yaw rate (``twist_frame`` parent: rotated by the pose's yaw)."""
    if msgtype in ODOM_TYPES:
        t = msg.twist.twist
        v = float(t.linear.x)
        if twist_frame == "parent":
            q = msg.pose.pose.orientation
            yaw = yaw_from_quaternion(q.x, q.y, q.z, q.w)
            v = float(np.cos(yaw) * t.linear.x + np.sin(yaw) * t.linear.y)
        return v, float(t.angular.z)
    return twist_row(msg, msgtype)


_PF_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


@dataclass(frozen=True)
class Cloud:
    """A decoded point cloud in its sensor frame."""

    frame_id: str
    stamp_ns: int
    xyz: np.ndarray  # (N, 3) float32, finite points only
    rgb: np.ndarray | None  # (N, 3) uint8 or None
    n_nonfinite: int  # points dropped for NaN / inf


def pointcloud2(msg: Any, log_ns: int = 0) -> Cloud:
    """sensor_msgs/PointCloud2 (organised or not) -> finite xyz (+ rgb if present)."""
    stamp = header_or_log_ns(msg, log_ns)
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in ("x", "y", "z") if n not in fields]
    if missing:
        raise MessageError(
            f"point cloud at stamp {stamp} ns has no {'/'.join(missing)} field "
            f"(fields: {', '.join(fields) or 'none'})"
        )
    endian = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for name in ("x", "y", "z", "rgb", "rgba"):
        f = fields.get(name)
        if f is None:
            continue
        if f.datatype not in _PF_DTYPES:
            raise MessageError(f"point cloud at stamp {stamp} ns: field {name} has unknown "
                               f"datatype {f.datatype}")
        names.append(name)
        formats.append(endian + _PF_DTYPES[f.datatype])
        offsets.append(f.offset)
    n = int(msg.width) * int(msg.height)
    step = int(msg.point_step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if n == 0 or step == 0:
        return Cloud(msg.header.frame_id, stamp, np.zeros((0, 3), np.float32), None, 0)
    row_step = int(msg.row_step) or step * int(msg.width)
    if data.size < row_step * (int(msg.height) - 1) + step * int(msg.width):
        raise MessageError(f"point cloud at stamp {stamp} ns: data is shorter than "
                           f"width*height*point_step")
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    if row_step == step * int(msg.width):
        pts = np.frombuffer(data[: n * step].tobytes(), dtype=dt)
    else:  # padded rows: take each row separately
        rows = [
            np.frombuffer(data[r * row_step : r * row_step + step * int(msg.width)].tobytes(), dt)
            for r in range(int(msg.height))
        ]
        pts = np.concatenate(rows)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float32, copy=False)
    finite = np.isfinite(xyz).all(axis=1)
    rgb = None
    color_name = "rgb" if "rgb" in names else ("rgba" if "rgba" in names else None)
    if color_name is not None:
        packed = np.ascontiguousarray(pts[color_name]).view(np.uint32)
        rgb = np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1)
        rgb = rgb.astype(np.uint8)[finite]
    return Cloud(msg.header.frame_id, stamp, xyz[finite], rgb, int((~finite).sum()))


def image_rgb(msg: Any, msgtype: str, log_ns: int = 0) -> np.ndarray:
    """sensor_msgs/CompressedImage or Image -> (H, W, 3) uint8 RGB."""
    stamp = header_or_log_ns(msg, log_ns)
    if msgtype.endswith("CompressedImage"):
        buf = np.asarray(msg.data, dtype=np.uint8)
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
        if img is None:
            raise MessageError(f"image at stamp {stamp} ns does not decode "
                               f"(format {msg.format!r})")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    h, w, enc = int(msg.height), int(msg.width), str(msg.encoding).lower()
    data = np.asarray(msg.data, dtype=np.uint8)
    chans = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}.get(enc)
    if chans is None:
        raise MessageError(f"image at stamp {stamp} ns has unsupported encoding {enc!r}")
    step = int(msg.step) or w * chans
    if data.size < step * h:
        raise MessageError(f"image at stamp {stamp} ns: data shorter than step*height")
    arr = data[: step * h].reshape(h, step)[:, : w * chans].reshape(h, w, chans)
    if enc == "mono8":
        return np.repeat(arr, 3, axis=2)
    if enc.startswith("bgr"):
        arr = arr[:, :, 2::-1]
    return np.ascontiguousarray(arr[:, :, :3])


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics of sensor_msgs/CameraInfo (distortion ignored: rectified images)."""

    frame_id: str
    width: int
    height: int
    k: np.ndarray  # 3x3

    def project(self, pts_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Optical-frame points (N, 3) -> pixel (u, v) float arrays and an in-view mask."""
        z = pts_cam[:, 2]
        ok = z > 1e-6
        zs = np.where(ok, z, 1.0)
        u = self.k[0, 0] * pts_cam[:, 0] / zs + self.k[0, 2]
        v = self.k[1, 1] * pts_cam[:, 1] / zs + self.k[1, 2]
        ok &= (u >= 0) & (u <= self.width - 1) & (v >= 0) & (v <= self.height - 1)
        return u, v, ok


def camera_info(msg: Any) -> CameraModel:
    k = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise MessageError(f"camera_info of frame {msg.header.frame_id!r} has no focal length")
    return CameraModel(msg.header.frame_id, int(msg.width), int(msg.height), k)


def tf_transforms(msg: Any) -> list[tuple[str, str, np.ndarray]]:
    """tf2_msgs/TFMessage -> [(parent, child, 4x4 matrix parent_T_child)]."""
    out = []
    for t in msg.transforms:
        m = np.eye(4)
        r = t.transform.rotation
        m[:3, :3] = quaternion_to_matrix(np.array([r.x, r.y, r.z, r.w]))
        tr = t.transform.translation
        m[:3, 3] = (tr.x, tr.y, tr.z)
        out.append((t.header.frame_id.lstrip("/"), t.child_frame_id.lstrip("/"), m))
    return out


def odometry_pose(msg: Any) -> tuple[float, float, float, float, float, float, float]:
    """nav_msgs/Odometry -> full pose (x, y, z, qx, qy, qz, qw) of the child in the parent frame."""
    p = msg.pose.pose.position
    q = msg.pose.pose.orientation
    return (float(p.x), float(p.y), float(p.z), float(q.x), float(q.y), float(q.z), float(q.w))
