"""Coordinate frames: the static transform tree and the odometry pose track.

- :class:`StaticTransforms` resolves ``base -> frame`` from tf_static messages, falling back to
  the pipeline's ``extrinsics`` section; a frame it cannot reach is an error naming the frame.
- :class:`PoseTrack` holds the odometry poses (``odom_T_base``) read so far and interpolates
  them at any stamp inside its span (position linearly, orientation by slerp).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ctl_data.bags.decode import quaternion_to_matrix
from ctl_data.config import Transform
from ctl_data.errors import StageError


def transform_matrix(translation: Iterable[float], quaternion: Iterable[float]) -> np.ndarray:
    """4x4 homogeneous matrix from a translation and an (x, y, z, w) quaternion."""
    m = np.eye(4)
    m[:3, :3] = quaternion_to_matrix(np.asarray(list(quaternion), dtype=float))
    m[:3, 3] = list(translation)
    return m


def apply(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    return pts @ m[:3, :3].T + m[:3, 3]


class StaticTransforms:
    """A tree of static transforms; ``lookup(parent, child)`` composes along the tree."""

    def __init__(self, source: str = "") -> None:
        self.source = source
        self._edges: dict[str, tuple[str, np.ndarray]] = {}  # child -> (parent, parent_T_child)

    def add(self, parent: str, child: str, parent_T_child: np.ndarray) -> None:
        self._edges[child.lstrip("/")] = (parent.lstrip("/"), parent_T_child)

    def add_extrinsics(self, base: str, extrinsics: dict[str, Transform]) -> None:
        """Pipeline extrinsics (base -> child) for frames the bag's tf_static does not give."""
        for child, t in extrinsics.items():
            if child not in self._edges:
                self.add(base, child, transform_matrix(t.translation, t.rotation))

    @property
    def frames(self) -> list[str]:
        names = set(self._edges)
        names.update(p for p, _ in self._edges.values())
        return sorted(names)

    def _to_root(self, frame: str) -> list[tuple[str, np.ndarray]]:
        chain = []
        seen = set()
        while frame in self._edges and frame not in seen:
            seen.add(frame)
            parent, m = self._edges[frame]
            chain.append((parent, m))
            frame = parent
        return chain

    def lookup(self, parent: str, child: str) -> np.ndarray:
        """``parent_T_child``, composing static edges; StageError naming the frames if absent."""
        parent, child = parent.lstrip("/"), child.lstrip("/")
        if parent == child:
            return np.eye(4)
        # root_T_x for every ancestor of child and of parent
        def ancestors(f: str) -> dict[str, np.ndarray]:
            out = {f: np.eye(4)}
            acc = np.eye(4)
            for p, m in self._to_root(f):
                acc = m @ acc
                out[p] = acc.copy()
            return out

        a_child = ancestors(child)  # frame -> frame_T_child
        a_parent = ancestors(parent)  # frame -> frame_T_parent
        common = [f for f in a_child if f in a_parent]
        if not common:
            known = ", ".join(self.frames) or "none"
            where = f"{self.source}: " if self.source else ""
            raise StageError(
                f"{where}no transform from frame {parent!r} to {child!r} (tf_static has: "
                f"{known}); add it under 'extrinsics.{child}' in the pipeline"
            )
        f = common[0]
        return np.linalg.inv(a_parent[f]) @ a_child[f]


def _slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Row-wise slerp between unit quaternions (N, 4) at fractions s (N,)."""
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6
    sin_t = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / sin_t)
    w1 = np.where(small, s, np.sin(s * theta) / sin_t)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


class PoseTrack:
    """Odometry poses appended in time order; interpolated ``odom_T_base`` at a stamp.

    Stored in arrays that double in capacity, so appending and looking up stay O(1) / O(log n)
    over a long bag.
    """

    def __init__(self, capacity: int = 1024) -> None:
        self._ns = np.zeros(capacity, dtype=np.int64)
        self._pose = np.zeros((capacity, 7), dtype=np.float64)  # x, y, z, qx, qy, qz, qw
        self._n = 0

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
        return int(self._ns[0])

    @property
    def last_ns(self) -> int:
        return int(self._ns[self._n - 1])

    def covers(self, ns: int) -> bool:
        return self._n > 0 and self.first_ns <= ns <= self.last_ns

    def at(self, ns: int) -> np.ndarray:
        """4x4 ``odom_T_base`` at ``ns``, clamped to the track's span."""
        if self._n == 0:
            raise StageError("no odometry pose yet")
        if self._n == 1:
            return transform_matrix(self._pose[0, :3], self._pose[0, 3:])
        stamps = self._ns[: self._n]
        i = int(np.clip(np.searchsorted(stamps, ns), 1, self._n - 1))
        t0, t1 = stamps[i - 1], stamps[i]
        s = float(np.clip((ns - t0) / max(1, t1 - t0), 0.0, 1.0))
        p = (1 - s) * self._pose[i - 1, :3] + s * self._pose[i, :3]
        q = _slerp(self._pose[i - 1 : i, 3:], self._pose[i : i + 1, 3:], np.array([s]))[0]
        return transform_matrix(p, q)
