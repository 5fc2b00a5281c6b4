"""Rigid transforms and the odometry pose track.

- :func:`transform_matrix` / :func:`apply`: 4x4 matrices from a translation and a quaternion,
  applied to (N, 3) points.
- :class:`PoseTrack` holds the odometry poses (``odom_T_base``) read so far and interpolates
  them at any stamp inside its span (position linearly, orientation by slerp).

The tree of frames a bag records (``/tf``, ``/tf_static``, the pipeline's extrinsics) is
:class:`ctl_data.tf.TransformBuffer`.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ctl_data.bags.decode import quaternion_to_matrix
from ctl_data.errors import StageError
from ctl_data.rotations import slerp as _slerp


def transform_matrix(translation: Iterable[float], quaternion: Iterable[float]) -> np.ndarray:
    """4x4 homogeneous matrix from a translation and an (x, y, z, w) quaternion."""
    m = np.eye(4)
    m[:3, :3] = quaternion_to_matrix(np.asarray(list(quaternion), dtype=float))
    m[:3, 3] = list(translation)
    return m


def apply(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    return pts @ m[:3, :3].T + m[:3, 3]


class PoseTrack:
    """Odometry poses appended in time order; interpolated ``odom_T_base`` at a stamp.

    Stored in arrays that double in capacity, so appending and looking up stay O(1) / O(log n)
    over a long bag.
    """

    def __init__(self, capacity: int = 1024) -> None:
        self._ns = np.zeros(capacity, dtype=np.int64)
        self._pose = np.zeros((capacity, 7), dtype=np.float64)  # x, y, z, qx, qy, qz, qw
        self._n = 0
        self._first: int | None = None  # the first pose's stamp, once some are forgotten
        self._kept_ns: int | None = None  # the first pose kept then

    def forget_before(self, ns: int, least: int = 4096) -> None:
        """Drop the poses before the last one at or before ``ns``, once at least ``least`` can
        go, so that the arrays stop growing over a long bag; :meth:`at` is unchanged from
        ``ns`` on and refuses the stamps before (:attr:`first_ns` stays the first pose's)."""
        if self._n < 2:
            return
        i = int(np.searchsorted(self._ns[: self._n], ns, side="right")) - 1
        if i < max(1, least):
            return
        if self._first is None:
            self._first = int(self._ns[0])
        k = self._n - i
        self._ns[:k] = self._ns[i : self._n].copy()
        self._pose[:k] = self._pose[i : self._n].copy()
        self._n = k
        self._kept_ns = int(self._ns[0])

    def append(self, ns: int, pose: tuple[float, ...]) -> None:
        if self._n and ns <= self._ns[self._n - 1]:
            return  # out-of-order or duplicate odometry: the traction stage reports those
        if self._n == len(self._ns):
            self._ns = np.concatenate([self._ns, np.zeros_like(self._ns)])
            self._pose = np.concatenate([self._pose, np.zeros_like(self._pose)])
        self._ns[self._n] = ns
        self._pose[self._n] = pose
        self._n += 1

    def __len__(self) -> int:
        return self._n

    @property
    def first_ns(self) -> int:
        return int(self._ns[0]) if self._first is None else self._first

    @property
    def last_ns(self) -> int:
        return int(self._ns[self._n - 1])

    def covers(self, ns: int) -> bool:
        return self._n > 0 and self.first_ns <= ns <= self.last_ns

    def at(self, ns: int) -> np.ndarray:
        """4x4 ``odom_T_base`` at ``ns``, clamped to the track's span."""
        if self._n == 0:
            raise StageError("no odometry pose yet")
        if self._kept_ns is not None and ns < self._kept_ns:
            raise StageError(f"the odometry pose at {ns} ns was forgotten (poses are kept from "
                             f"{self._kept_ns} ns)")
        if self._n == 1:
            return transform_matrix(self._pose[0, :3], self._pose[0, 3:])
        stamps = self._ns[: self._n]
        i = int(np.clip(np.searchsorted(stamps, ns), 1, self._n - 1))
        t0, t1 = stamps[i - 1], stamps[i]
        s = float(np.clip((ns - t0) / max(1, t1 - t0), 0.0, 1.0))
        p = (1 - s) * self._pose[i - 1, :3] + s * self._pose[i, :3]
        q = _slerp(self._pose[i - 1 : i, 3:], self._pose[i : i + 1, 3:], np.array([s]))[0]
        return transform_matrix(p, q)
