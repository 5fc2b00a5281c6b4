from __future__ import annotations

import numpy as np
import pytest

from ctl_data.config import Transform
from ctl_data.errors import StageError
from ctl_data.frames import PoseTrack, StaticTransforms, apply, transform_matrix


def _yaw_q(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2)))


def test_static_chain_and_inverse() -> None:
    tf = StaticTransforms()
    a = transform_matrix((1, 0, 0), _yaw_q(np.pi / 2))
    b = transform_matrix((0, 2, 0.5), _yaw_q(0.3))
    tf.add("base_link", "camera_link", a)
    tf.add("camera_link", "camera_optical", b)
    np.testing.assert_allclose(tf.lookup("base_link", "camera_optical"), a @ b, atol=1e-12)
    np.testing.assert_allclose(tf.lookup("camera_optical", "base_link"),
                               np.linalg.inv(a @ b), atol=1e-12)
    np.testing.assert_allclose(tf.lookup("camera_link", "camera_link"), np.eye(4))


def test_missing_frame_names_it_and_the_key() -> None:
    tf = StaticTransforms("bag.mcap")
    with pytest.raises(StageError, match=r"bag\.mcap: no transform from frame 'base_link' to "
                       r"'lidar'.*extrinsics\.lidar"):
        tf.lookup("base_link", "lidar")


def test_extrinsics_fill_in_but_do_not_override() -> None:
    tf = StaticTransforms()
    tf.add("base_link", "cam", transform_matrix((1, 0, 0), (0, 0, 0, 1)))
    tf.add_extrinsics("base_link", {"cam": Transform(translation=(9, 9, 9)),
                                    "lidar": Transform(translation=(0, 0, 1))})
    assert tf.lookup("base_link", "cam")[0, 3] == 1.0
    assert tf.lookup("base_link", "lidar")[2, 3] == 1.0


def test_pose_track_interpolates_position_and_yaw() -> None:
    track = PoseTrack(capacity=2)  # forces growth
    for i in range(5):
        track.append(i * 100, (float(i), 0.0, 0.0, *_yaw_q(0.1 * i)))
    m = track.at(250)
    np.testing.assert_allclose(m[:3, 3], [2.5, 0, 0], atol=1e-12)
    yaw = np.arctan2(m[1, 0], m[0, 0])
    assert yaw == pytest.approx(0.25, abs=1e-9)
    # clamps outside the span; ignores out-of-order samples
    track.append(150, (100.0, 0, 0, 0, 0, 0, 1))
    assert len(track) == 5
    np.testing.assert_allclose(track.at(10_000)[:3, 3], [4, 0, 0])
    pts = np.array([[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(apply(track.at(0), pts), pts)
