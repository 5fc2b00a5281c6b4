"""PointCloud2, CameraInfo and image layouts checked against their data before decoding: each
inconsistency one MessageError naming the stamp and the field; big-endian clouds decoded."""

from __future__ import annotations

import struct
import zlib
from types import SimpleNamespace as NS

import cv2
import numpy as np
import pytest

from ctl_data.bags import decode as dec
from ctl_data.errors import MessageError

STAMP = 7_000_000_000
XYZ = np.array([[1.0, 2.0, 0.5], [3.0, -1.0, 0.25], [2.5, 0.5, -0.1]], np.float32)


def cloud_msg(xyz: np.ndarray = XYZ, big: bool = False, step: int = 16, rgb: bool = True,
              **over: object) -> NS:
    """An unorganised PointCloud2 of x, y, z (FLOAT32 at 0, 4, 8) and rgb (at 12)."""
    order = ">" if big else "<"
    n = len(xyz)
    data = bytearray(step * n)
    for i, (x, y, z) in enumerate(xyz):
        data[i * step: i * step + 12] = struct.pack(order + "fff", x, y, z)
        if rgb:
            data[i * step + 12: i * step + 16] = struct.pack(order + "I", 0x00102030 + i)
    fields = [NS(name=c, offset=4 * k, datatype=7, count=1) for k, c in enumerate("xyz")]
    if rgb:
        fields.append(NS(name="rgb", offset=12, datatype=6, count=1))
    msg = dict(header=NS(stamp=NS(sec=7, nanosec=0), frame_id="cam"), height=1, width=n,
               fields=fields, is_bigendian=big, point_step=step, row_step=step * n,
               data=np.frombuffer(bytes(data), np.uint8), is_dense=True)
    msg.update(over)
    return NS(**msg)


def test_little_and_big_endian_decode_the_same() -> None:
    little = dec.pointcloud2(cloud_msg())
    big = dec.pointcloud2(cloud_msg(big=True))
    np.testing.assert_array_equal(little.xyz, XYZ)
    np.testing.assert_array_equal(big.xyz, XYZ)
    assert little.rgb is not None
    assert big.rgb is not None
    np.testing.assert_array_equal(little.rgb, big.rgb)
    np.testing.assert_array_equal(little.rgb[:, 0], [0x10, 0x10, 0x10])
    np.testing.assert_array_equal(little.rgb[:, 2], [0x30, 0x31, 0x32])


def test_wrong_endianness_flag_is_refused() -> None:
    msg = cloud_msg(big=True)
    msg.is_bigendian = False  # the data is big-endian, the flag says little
    with pytest.raises(MessageError, match=r"stamp 7000000000 ns \(frame 'cam'\): most points "
                       r".*not little-endian as is_bigendian=False says"):
        dec.pointcloud2(msg)


def _fields(**offsets: int) -> list[NS]:
    return [NS(name=c, offset=offsets.get(c, 4 * k), datatype=7, count=1)
            for k, c in enumerate("xyz")]


@pytest.mark.parametrize(("over", "match"), [
    (dict(point_step=8), r"field z \(FLOAT32 at offset 8\) ends at byte 12, beyond "
     r"point_step=8"),
    (dict(fields=_fields(z=40)), r"field z \(FLOAT32 at offset 40\) ends at byte 44, beyond "
     r"point_step=16"),
    (dict(row_step=40), r"row_step=40 is less than width x point_step = 3 x 16 = 48"),
    (dict(point_step=19, row_step=57), r"data has 48 bytes, but row_step x height = 57 x 1"),
    (dict(width=4), r"row_step=48 is less than width x point_step = 4 x 16 = 64"),
    (dict(width=4, row_step=64), r"data has 48 bytes, but row_step x height = 64 x 1 = 64"),
    (dict(height=2), r"data has 48 bytes, but row_step x height = 48 x 2 = 96"),
    (dict(fields=[*_fields(), NS(name="rgb", offset=12, datatype=2, count=1)]),
     r"field rgb is UINT8, expected a packed 4-byte colour"),
    (dict(fields=[NS(name="x", offset=0, datatype=11, count=1), *_fields()[1:]]),
     r"field x has unknown datatype 11"),
    (dict(fields=_fields()[:2]), r"has no z field"),
])
def test_inconsistent_layout_is_refused(over: dict[str, object], match: str) -> None:
    msg = cloud_msg(rgb=False, **over)
    with pytest.raises(MessageError, match=r"point cloud at stamp 7000000000 ns .*" + match):
        dec.pointcloud2(msg)


def test_padded_rows_and_empty_clouds() -> None:
    # an organised 2 x 2 cloud whose rows carry 8 bytes of padding
    xyz = np.array([[1, 1, 1], [2, 2, 2], [3, 3, 3], [4, 4, 4]], np.float32)
    flat = cloud_msg(xyz, rgb=False)
    rows = flat.data.reshape(2, 32)
    padded = np.concatenate([rows, np.zeros((2, 8), np.uint8)], axis=1).reshape(-1)
    msg = cloud_msg(xyz, rgb=False, height=2, width=2, row_step=40, data=padded)
    np.testing.assert_array_equal(dec.pointcloud2(msg).xyz, xyz)
    empty = cloud_msg(np.zeros((0, 3), np.float32), rgb=False)
    assert dec.pointcloud2(empty).xyz.shape == (0, 3)


def camera_msg(**over: object) -> NS:
    msg = dict(header=NS(stamp=NS(sec=1, nanosec=0), frame_id="cam_optical"), width=64,
               height=48, k=[50.0, 0, 32, 0, 50.0, 24, 0, 0, 1])
    msg.update(over)
    return NS(**msg)


@pytest.mark.parametrize(("over", "match"), [
    (dict(width=0), r"image size 0 x 48"),
    (dict(height=0), r"image size 64 x 0"),
    (dict(k=[float("nan"), 0, 32, 0, 50.0, 24, 0, 0, 1]), r"k must be 9 finite numbers"),
    (dict(k=[50.0, 0, float("inf"), 0, 50.0, 24, 0, 0, 1]), r"k must be 9 finite numbers"),
    (dict(k=[0.0, 0, 32, 0, 50.0, 24, 0, 0, 1]), r"has no focal length \(k fx=0, fy=50\)"),
    (dict(k=[50.0, 0, 32]), r"k must be 9 finite numbers"),
])
def test_camera_info_refused(over: dict[str, object], match: str) -> None:
    with pytest.raises(MessageError, match=r"camera_info of frame 'cam_optical'.*" + match):
        dec.camera_info(camera_msg(**over))
    assert dec.camera_info(camera_msg()).width == 64


def _png_claiming(width: int, height: int) -> bytes:
    """A PNG whose IHDR says width x height (with a valid CRC) and whose data is tiny."""
    ok, buf = cv2.imencode(".png", np.zeros((2, 2, 3), np.uint8))
    assert ok
    b = bytearray(buf.tobytes())
    b[16:24] = struct.pack(">II", width, height)
    b[29:33] = struct.pack(">I", zlib.crc32(bytes(b[12:29])))
    return bytes(b)


def _jpeg_claiming(width: int, height: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))
    assert ok
    b = bytearray(buf.tobytes())
    i = b.index(b"\xff\xc0")
    b[i + 5: i + 9] = struct.pack(">HH", height, width)
    return bytes(b)


def test_compressed_image_size_checked_before_decoding() -> None:
    for blob, name in ((_png_claiming(60000, 60000), "png"),
                       (_jpeg_claiming(60000, 60000), "jpeg")):
        assert dec.encoded_size(blob) == (60000, 60000)
        msg = NS(header=NS(stamp=NS(sec=3, nanosec=0), frame_id="c"), format=name,
                 data=np.frombuffer(blob, np.uint8))
        with pytest.raises(MessageError, match=r"image at stamp 3000000000 ns: its header says "
                           r"60000 x 60000 pixels"):
            dec.image_rgb(msg, "sensor_msgs/msg/CompressedImage")
    _ok, buf = cv2.imencode(".jpg", np.full((6, 10, 3), 128, np.uint8))
    assert dec.encoded_size(buf.tobytes()) == (10, 6)
    # fill bytes before a marker, and a large segment before the frame header
    raw = buf.tobytes()
    app = b"\xff\xe1" + (65000).to_bytes(2, "big") + bytes(64998)
    assert dec.encoded_size(raw[:2] + b"\xff\xff" + app + raw[2:]) == (10, 6)
    assert dec.encoded_size(b"GIF89a....") is None
    msg = NS(header=NS(stamp=NS(sec=3, nanosec=0), frame_id="c"), format="jpeg",
             data=buf.reshape(-1))
    assert dec.image_rgb(msg, "sensor_msgs/msg/CompressedImage").shape == (6, 10, 3)


@pytest.mark.parametrize(("over", "match"), [
    (dict(width=0), r"is 0 x 4 pixels"),
    (dict(width=100_000, height=100_000), r"is 100000 x 100000 pixels"),
    (dict(step=5), r"step=5 is less than width x channels = 4 x 3 \(rgb8\)"),
    (dict(data=np.zeros(10, np.uint8)), r"data shorter than step\*height"),
])
def test_raw_image_layout_refused(over: dict[str, object], match: str) -> None:
    msg = dict(header=NS(stamp=NS(sec=2, nanosec=0), frame_id="c"), height=4, width=4,
               encoding="rgb8", step=12, data=np.zeros(48, np.uint8))
    msg.update(over)
    with pytest.raises(MessageError, match=r"image at stamp 2000000000 ns.*" + match):
        dec.image_rgb(NS(**msg), "sensor_msgs/msg/Image")


def _odd_reference(xyz: np.ndarray) -> bool:
    """The byte-order rule written plainly: more than half of the finite points have a
    coordinate in (0, 1e-30) or above 1e30 in magnitude (or no point is finite)."""
    a = np.abs(xyz[np.isfinite(xyz).all(axis=1)])
    odd = ((a > 0) & (a < np.float32(1e-30))) | (a > np.float32(1e30))
    return len(a) == 0 or bool(odd.any(axis=1).mean() > 0.5)


def test_byte_order_check_on_float_bits_is_the_plain_rule() -> None:
    """The check compares float bits as integers; on values at and around both thresholds,
    zeros of either sign, subnormals, inf and NaN it decides as the plain rule does."""
    f = np.float32
    vals = np.array([0.0, -0.0, 1e-31, -1e-31, f(1e-30), np.nextafter(f(1e-30), f(0)),
                     np.nextafter(f(1e-30), f(1)), f(1e30), np.nextafter(f(1e30), f(np.inf)),
                     np.nextafter(f(1e30), f(0)), np.inf, -np.inf, np.nan, 1.0, -2.5, 1e-45,
                     3e38], np.float32)
    rng = np.random.default_rng(0)
    pts = np.zeros(1, dtype=[("x", "<f4")])
    msg = NS(is_bigendian=False, header=NS(frame_id="cam"))
    seen = set()
    for _ in range(2000):
        xyz = vals[rng.integers(0, len(vals), (int(rng.integers(1, 12)), 3))]
        finite = np.isfinite(xyz).all(axis=1)
        if not finite.any():
            continue
        want = _odd_reference(xyz)
        try:
            dec._check_byte_order(xyz, pts, msg, STAMP, finite)
            got = False
        except MessageError:
            got = True
        assert got == want, xyz
        seen.add(want)
    assert seen == {True, False}


@pytest.mark.parametrize("layout", ["xyz-rgb", "xyz-padded", "float64", "shifted", "big"])
def test_fast_xyz_path_is_the_field_by_field_copy(layout: str) -> None:
    """x, y, z as three native float32 side by side are copied as one strided block; any other
    layout goes field by field. Both give the same values."""
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    xyz[3, 1] = np.nan
    if layout == "xyz-rgb":
        msg = cloud_msg(xyz)
    elif layout == "xyz-padded":
        msg = cloud_msg(xyz, step=32, rgb=False)
    elif layout == "big":
        msg = cloud_msg(xyz, big=True)
    else:
        n = len(xyz)
        if layout == "float64":
            dt = np.dtype({"names": list("xyz"), "formats": ["<f8"] * 3,
                           "offsets": [0, 8, 16], "itemsize": 24})
            fields = [NS(name=c, offset=8 * k, datatype=8, count=1) for k, c in enumerate("xyz")]
        else:  # x, y, z after a 4-byte field
            dt = np.dtype({"names": list("xyz"), "formats": ["<f4"] * 3,
                           "offsets": [4, 8, 12], "itemsize": 16})
            fields = [NS(name=c, offset=4 + 4 * k, datatype=7, count=1)
                      for k, c in enumerate("xyz")]
        rec = np.zeros(n, dt)
        for k, c in enumerate("xyz"):
            rec[c] = xyz[:, k]
        msg = cloud_msg(xyz, fields=fields, point_step=dt.itemsize, row_step=dt.itemsize * n,
                        data=np.frombuffer(rec.tobytes(), np.uint8))
    cloud = dec.pointcloud2(msg)
    want = np.delete(xyz, 3, axis=0)
    np.testing.assert_array_equal(cloud.xyz, want)
    assert cloud.xyz.dtype == np.float32
    assert cloud.xyz.flags.c_contiguous
    assert cloud.n_nonfinite == 1
