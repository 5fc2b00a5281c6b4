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
POINTCLOUD_TYPES = ("sensor_msgs/msg/PointCloud2",)
SCAN_TYPES = ("sensor_msgs/msg/LaserScan",)
#: topics.cloud: a point cloud, or a planar laser scan (its ranges as points, :func:`laserscan`)
CLOUD_TYPES = (*POINTCLOUD_TYPES, *SCAN_TYPES)
IMU_TYPES = ("sensor_msgs/msg/Imu",)
GPS_TYPES = ("sensor_msgs/msg/NavSatFix",)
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
_PF_NAMES = {1: "INT8", 2: "UINT8", 3: "INT16", 4: "UINT16", 5: "INT32", 6: "UINT32",
             7: "FLOAT32", 8: "FLOAT64"}
# A float coordinate this small (but not zero) or this large is not a measurement: when most
# points have one, the bytes are read in the wrong order (is_bigendian does not match the data).
_SWAPPED_TINY, _SWAPPED_HUGE = 1e-30, 1e30


@dataclass(frozen=True)
class Cloud:
    """A decoded point cloud in its sensor frame."""

    frame_id: str
    stamp_ns: int
    xyz: np.ndarray  # (N, 3) float32, finite points only
    rgb: np.ndarray | None  # (N, 3) uint8 or None
    n_nonfinite: int  # points dropped for NaN / inf


def _cloud_layout(msg: Any, stamp: int) -> tuple[np.dtype, int, int, int]:
    """The numpy dtype of one point (x, y, z[, rgb|rgba]) and width, height, row_step, every
    layout field checked against the others and the data length (MessageError naming it)."""
    where = f"point cloud at stamp {stamp} ns (frame {msg.header.frame_id!r})"
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in ("x", "y", "z") if n not in fields]
    if missing:
        raise MessageError(f"{where} has no {'/'.join(missing)} field "
                           f"(fields: {', '.join(fields) or 'none'})")
    width, height = int(msg.width), int(msg.height)
    step, row_step = int(msg.point_step), int(msg.row_step)
    endian = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for name in ("x", "y", "z", "rgb", "rgba"):
        f = fields.get(name)
        if f is None:
            continue
        if f.datatype not in _PF_DTYPES:
            raise MessageError(f"{where}: field {name} has unknown datatype {f.datatype}")
        dt = np.dtype(endian + _PF_DTYPES[f.datatype])
        if int(f.offset) + dt.itemsize > step:
            raise MessageError(
                f"{where}: field {name} ({_PF_NAMES[f.datatype]} at offset {f.offset}) ends at "
                f"byte {int(f.offset) + dt.itemsize}, beyond point_step={step}")
        if name in ("rgb", "rgba") and dt.itemsize != 4:
            raise MessageError(f"{where}: field {name} is {_PF_NAMES[f.datatype]}, expected a "
                               "packed 4-byte colour (FLOAT32 or UINT32)")
        names.append(name)
        formats.append(dt)
        offsets.append(int(f.offset))
    if width * height and row_step < width * step:
        raise MessageError(f"{where}: row_step={row_step} is less than width x point_step = "
                           f"{width} x {step} = {width * step}")
    size = len(msg.data)
    if size != row_step * height:
        raise MessageError(f"{where}: data has {size} bytes, but row_step x height = "
                           f"{row_step} x {height} = {row_step * height}")
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets,
                      "itemsize": step})
    return dtype, width, height, row_step


# float32 bit patterns of the two thresholds: for a float >= 0 the order of its bits as an
# unsigned integer is the order of its value, so |x| < tiny is one integer comparison
_TINY_BITS = int(np.float32(_SWAPPED_TINY).view(np.uint32))
_HUGE_BITS = int(np.float32(_SWAPPED_HUGE).view(np.uint32))


def _rows_all(mask: np.ndarray) -> np.ndarray:
    """``mask.all(axis=1)`` of an (n, 3) mask, per column (numpy's reduction over an axis of 3
    is several times slower)."""
    return mask[:, 0] & mask[:, 1] & mask[:, 2]


def _check_byte_order(xyz: np.ndarray, pts: np.ndarray, msg: Any, stamp: int,
                      finite: np.ndarray) -> None:
    """Refuse a float cloud whose values say its bytes are in the other order: more than half of
    its finite points have a coordinate below ``_SWAPPED_TINY`` (but not 0) or above
    ``_SWAPPED_HUGE`` in magnitude."""
    if pts.dtype["x"].kind != "f" or not len(xyz):
        return
    bits = xyz.view(np.uint32) & np.uint32(0x7FFFFFFF)  # |x|, as bits (float32, C order)
    # 0 < b < tiny: b - 1 wraps 0 to the largest uint32; inf and NaN are above huge, and only
    # finite points count
    odd = ((bits - np.uint32(1)) < np.uint32(_TINY_BITS - 1)) | (bits > np.uint32(_HUGE_BITS))
    n_odd = int(np.count_nonzero((odd[:, 0] | odd[:, 1] | odd[:, 2]) & finite))
    n_finite = int(np.count_nonzero(finite))
    if n_finite == 0 or 2 * n_odd > n_finite:
        order = "big" if msg.is_bigendian else "little"
        raise MessageError(
            f"point cloud at stamp {stamp} ns (frame {msg.header.frame_id!r}): most points are "
            f"non-finite, below {_SWAPPED_TINY:g} or above {_SWAPPED_HUGE:g}: the data is not "
            f"{order}-endian as is_bigendian={bool(msg.is_bigendian)} says")


def _xyz(pts: np.ndarray) -> np.ndarray:
    """(N, 3) float32 of the points' x, y, z. Where they are three native float32 side by side
    (the common layout), one strided copy of the record array's columns; otherwise field by
    field. The same values either way."""
    dt = pts.dtype
    fx, fy, fz = (dt.fields[n] for n in ("x", "y", "z"))  # type: ignore[index]
    f32 = np.dtype(np.float32)
    off = fx[1]
    if (fx[0] == f32 and fy[0] == f32 and fz[0] == f32 and fy[1] == off + 4
            and fz[1] == off + 8 and dt.itemsize % 4 == 0 and off % 4 == 0
            and pts.flags.c_contiguous):
        cols = pts.view(np.float32).reshape(len(pts), dt.itemsize // 4)
        return np.ascontiguousarray(cols[:, off // 4:off // 4 + 3])
    return np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float32, copy=False)


def pointcloud2(msg: Any, log_ns: int = 0) -> Cloud:
    """sensor_msgs/PointCloud2 (organised or not) -> finite xyz (+ rgb if present).

    Every layout field is checked first (:func:`_cloud_layout`): fields within ``point_step``,
    ``row_step >= width x point_step``, ``len(data) == row_step x height``; big-endian data is
    decoded as such, and a float cloud whose values show the flag is wrong is refused."""
    stamp = header_or_log_ns(msg, log_ns)
    dt, width, height, row_step = _cloud_layout(msg, stamp)
    n = width * height
    if n == 0:
        return Cloud(msg.header.frame_id, stamp, np.zeros((0, 3), np.float32), None, 0)
    data = np.asarray(msg.data, dtype=np.uint8)
    step = dt.itemsize
    if row_step == step * width:
        pts = np.frombuffer(data[: n * step].tobytes(), dtype=dt)
    else:  # padded rows: take each row separately
        rows = [np.frombuffer(data[r * row_step : r * row_step + step * width].tobytes(), dt)
                for r in range(height)]
        pts = np.concatenate(rows)
    xyz = _xyz(pts)
    finite = _rows_all(np.isfinite(xyz))
    if finite.any():
        _check_byte_order(xyz, pts, msg, stamp, finite)
    rgb = None
    names = dt.names or ()
    color_name = "rgb" if "rgb" in names else ("rgba" if "rgba" in names else None)
    if color_name is not None:
        col = pts[color_name]  # to native byte order, then its 4 bytes as one packed word
        packed = np.ascontiguousarray(col.astype(col.dtype.newbyteorder("="))).view(np.uint32)
        rgb = np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1)
        rgb = rgb.astype(np.uint8)[finite]
    n_bad = n - int(np.count_nonzero(finite))
    xyz = np.compress(finite, xyz, axis=0) if n_bad else xyz  # compress: rows, 4x faster
    return Cloud(msg.header.frame_id, stamp, xyz, rgb, n_bad)


#: Most pixels an image may have (a 50 MP RGB image is 150 MB decoded); checked on the header
#: of a compressed image before it is decoded, so a small file cannot claim gigabytes.
MAX_IMAGE_PIXELS = 50_000_000


def encoded_size(buf: bytes | np.ndarray) -> tuple[int, int] | None:
    """(width, height) from a PNG or JPEG header; None for another format or no header found."""
    b = bytes(buf)
    if b[:8] == b"\x89PNG\r\n\x1a\n" and len(b) >= 24 and b[12:16] == b"IHDR":
        return int.from_bytes(b[16:20], "big"), int.from_bytes(b[20:24], "big")
    if b[:2] == b"\xff\xd8":  # JPEG: walk the markers to the first start-of-frame
        i = 2
        while i + 4 <= len(b):
            if b[i] != 0xFF:
                return None
            marker = b[i + 1]
            if marker == 0xFF:  # fill byte before a marker
                i += 1
                continue
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no length
                i += 2
                continue
            length = int.from_bytes(b[i + 2 : i + 4], "big")
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                if i + 9 > len(b):
                    return None
                return int.from_bytes(b[i + 7 : i + 9], "big"), int.from_bytes(b[i + 5 : i + 7],
                                                                                "big")
            i += 2 + length
    return None


def image_rgb(msg: Any, msgtype: str, log_ns: int = 0) -> np.ndarray:
    """sensor_msgs/CompressedImage or Image -> (H, W, 3) uint8 RGB.

    The size is checked before any pixel buffer is allocated: at most :data:`MAX_IMAGE_PIXELS`,
    from the PNG/JPEG header of a compressed image, from width, height and step (against the
    data length) of a raw one."""
    stamp = header_or_log_ns(msg, log_ns)
    if msgtype.endswith("CompressedImage"):
        buf = np.asarray(msg.data, dtype=np.uint8)
        size = encoded_size(buf) if buf.size else None
        if size is not None and (size[0] * size[1] > MAX_IMAGE_PIXELS or 0 in size):
            raise MessageError(f"image at stamp {stamp} ns: its header says {size[0]} x "
                               f"{size[1]} pixels (at most {MAX_IMAGE_PIXELS} and not empty)")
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
    if h <= 0 or w <= 0 or h * w > MAX_IMAGE_PIXELS:
        raise MessageError(f"image at stamp {stamp} ns is {w} x {h} pixels (at least 1 x 1, at "
                           f"most {MAX_IMAGE_PIXELS} pixels)")
    step = int(msg.step) or w * chans
    if step < w * chans:
        raise MessageError(f"image at stamp {stamp} ns: step={step} is less than width x "
                           f"channels = {w} x {chans} ({enc})")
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
    """sensor_msgs/CameraInfo -> pinhole model; refuses an image size of 0, a non-finite
    intrinsic matrix and a focal length or principal point that is not a positive number."""
    where = f"camera_info of frame {msg.header.frame_id!r}"
    width, height = int(msg.width), int(msg.height)
    if width <= 0 or height <= 0:
        raise MessageError(f"{where}: image size {width} x {height} (width and height must be "
                           "positive)")
    k = np.asarray(msg.k, dtype=np.float64)
    if k.size != 9 or not np.isfinite(k).all():
        raise MessageError(f"{where}: k must be 9 finite numbers, got {k.tolist()}")
    k = k.reshape(3, 3)
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise MessageError(f"{where} has no focal length (k fx={k[0, 0]:g}, fy={k[1, 1]:g})")
    return CameraModel(msg.header.frame_id, width, height, k)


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


def laserscan(msg: Any, log_ns: int = 0) -> Cloud:
    """sensor_msgs/LaserScan -> its points in the scan's frame at its stamp.

    Beam i at ``angle_min + i * angle_increment`` with range r gives ``(r cos a, r sin a, 0)``;
    a range that is NaN, infinite, below ``range_min`` or above ``range_max`` (no return, or
    the sensor's own out-of-range codes) is dropped and counted in ``n_nonfinite``. The points
    are all at the stamp of the scan's start (``time_increment``, the beam-to-beam delay, is
    not applied: a few milliseconds over a scan of a slow indoor robot)."""
    stamp = header_or_log_ns(msg, log_ns)
    where = f"laser scan at stamp {stamp} ns (frame {msg.header.frame_id!r})"
    r = np.asarray(msg.ranges, dtype=np.float64)
    a0, da = float(msg.angle_min), float(msg.angle_increment)
    lo, hi = float(msg.range_min), float(msg.range_max)
    if not (np.isfinite(a0) and np.isfinite(da)):
        raise MessageError(f"{where}: angle_min={a0:g}, angle_increment={da:g} are not finite")
    if len(r) > 1 and da == 0:
        raise MessageError(f"{where}: angle_increment is 0 with {len(r)} ranges")
    angles = a0 + da * np.arange(len(r))
    ok = np.isfinite(r) & (r > 0)
    if np.isfinite(lo):
        ok &= r >= lo
    if np.isfinite(hi) and hi > 0:
        ok &= r <= hi
    rr, aa = r[ok], angles[ok]
    xyz = np.stack([rr * np.cos(aa), rr * np.sin(aa), np.zeros_like(rr)], axis=1)
    return Cloud(msg.header.frame_id, stamp, xyz.astype(np.float32), None,
                 int(len(r) - ok.sum()))


def cloud(msg: Any, msgtype: str, log_ns: int = 0) -> Cloud:
    """A ``topics.cloud`` message (:data:`CLOUD_TYPES`) -> its points in its frame."""
    if msgtype in SCAN_TYPES:
        return laserscan(msg, log_ns)
    return pointcloud2(msg, log_ns)


_AXES = {"x": 0, "y": 1, "z": 2}


def imu_yaw_rate(msg: Any, axis: str = "z") -> float:
    """sensor_msgs/Imu -> the gyro's rate about ``axis`` (``x``, ``y``, ``z``, or with a
    leading ``-``: the negative), rad/s."""
    av = msg.angular_velocity
    value = float((av.x, av.y, av.z)[_AXES[axis.lstrip("-")]])
    return -value if axis.startswith("-") else value


def navsat_row(msg: Any) -> tuple[float, float, float, float]:
    """sensor_msgs/NavSatFix -> (latitude deg, longitude deg, horizontal position variance m^2,
    status): the variance is the mean of the covariance's east and north terms (NaN where the
    covariance is unknown), the status -1 where there is no fix."""
    cov = msg.position_covariance
    known = int(msg.position_covariance_type) > 0
    var = 0.5 * (float(cov[0]) + float(cov[4])) if known else float("nan")
    return float(msg.latitude), float(msg.longitude), var, float(msg.status.status)
