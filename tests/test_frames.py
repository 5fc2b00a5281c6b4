from __future__ import annotations

import numpy as np
import pytest

from ctl_data.errors import StageError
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


def test_forgotten_poses_leave_later_lookups_unchanged_and_refuse_earlier() -> None:
    full, kept = PoseTrack(capacity=4), PoseTrack(capacity=4)
    stamps = np.arange(0, 50_000, 10)
    rng = np.random.default_rng(0)
    xy = np.cumsum(rng.normal(size=(len(stamps), 2)), axis=0)
    for i, ns in enumerate(stamps):
        pose = (float(xy[i, 0]), float(xy[i, 1]), 0.0, *_yaw_q(0.01 * i))
        full.append(int(ns), pose)
        kept.append(int(ns), pose)
        if i % 64 == 63:  # as the extraction's pass does: keep the last 1000 ns
            kept.forget_before(int(ns) - 1000, least=32)
    assert len(kept) < 200 < len(full)  # the track stopped growing
    assert kept.first_ns == full.first_ns == 0  # the first pose's stamp is still known
    assert kept.last_ns == full.last_ns
    cut = int(stamps[max(i for i in range(len(stamps)) if i % 64 == 63)]) - 1000  # the last
    for ns in (cut, cut + 5, int(stamps[-1]) - 3, int(stamps[-1]), 10**9):
        np.testing.assert_array_equal(kept.at(ns), full.at(ns))  # the same bits
    with pytest.raises(StageError, match=r"the odometry pose at \d+ ns was forgotten"):
        kept.at(cut - 11)
    # fewer than `least` to drop, or one pose: nothing goes
    small = PoseTrack()
    small.append(0, (0.0, 0, 0, 0, 0, 0, 1))
    small.forget_before(10**9, least=1)
    assert len(small) == 1
