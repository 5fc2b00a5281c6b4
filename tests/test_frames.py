from __future__ import annotations

import numpy as np
import pytest

from ctl_data.frames import PoseTrack, apply


def _yaw_q(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2)))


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
