"""tf as robots record it: a transform buffer over ``/tf`` and ``/tf_static`` (tf2's semantics).

:class:`TransformBuffer` holds a tree of frames: each frame has at most one parent, reached by
one edge ``parent_T_child`` that is either *static* (one transform, valid at all times: tf_static,
or a pipeline extrinsic) or *dynamic* (time-stamped samples: ``/tf``, or the odometry). A lookup
``target_T_source`` at a stamp walks both frames up to their lowest common ancestor through any
number of edges and composes them; a dynamic edge is interpolated between the two samples around
the stamp (translation linearly, rotation by slerp), exactly as tf2's ``lookupTransform``.

- **Vectorised**: :meth:`TransformBuffer.lookup` takes one stamp (-> ``(4, 4)``) or an array of
  stamps (-> ``(N, 4, 4)``), e.g. the stamps of every cloud of a bag or of a states table; the
  work per edge is a few numpy operations over the array, never a Python call per stamp.
- **Errors** (:class:`~ctl_data.errors.TransformError`, one line each): two frames with no path
  between them (naming both, and the trees the buffer has, and the pipeline key that adds an
  edge); a stamp outside a dynamic edge's samples (naming the two frames, the stamp, the edge and
  its nearest samples; tf2 does not extrapolate, neither does this); a frame given two parents; a
  loop; a zero-norm quaternion (naming the file, topic, frames and stamp).
- **Streaming**: samples may be appended while a bag is read (the arrays double in capacity);
  :meth:`TransformBuffer.latest` says up to which stamp a chain can be answered, so a consumer
  holds data until the tree has caught up with it, and :meth:`TransformBuffer.forget_before`
  drops what no later lookup needs (a long bag's edges stop growing).
- **Owned edges**: :meth:`TransformBuffer.own` gives one source (e.g. the odometry topic) the
  edge of a frame; samples of that frame from elsewhere (its ``/tf`` copy) are counted and
  dropped, so the tree has one parent per frame and one account of how it moved.

Frame names are compared without a leading ``/`` (ROS 1 style ``/base_link`` == ``base_link``).
A static chain is folded once and cached; its result is bit-for-bit what the composition of its
matrices gives (``inv(common_T_target) @ common_T_source``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ctl_data.bags.decode import TF_TYPES, quaternion_to_matrix, stamp_ns
from ctl_data.errors import MessageError, TopicError, TransformError
from ctl_data.rotations import quaternion_matrices, rigid_inverse, slerp

__all__ = ["TransformBuffer", "quaternion_matrices", "rigid_inverse", "slerp", "tf_topics"]

NS = 1_000_000_000
_ZERO_NORM = 1e-12
# tf2's message, and ROS 1 tf's older one of the same layout (rosbags names it so)
MESSAGE_TYPES = (*TF_TYPES, "tf/msg/tfMessage")


def tf_topics(tf_static: str | None, bag_topics: Mapping[str, Any], source: str = ""
              ) -> tuple[str | None, str | None]:
    """The (static, dynamic) tf topics to read from a bag whose topics are ``bag_topics``
    (name -> :class:`~ctl_data.bags.reader.TopicInfo`): ``topics.tf_static`` where the bag has
    it, and the dynamic tree beside it, named as tf2 names them (``/tf_static`` -> ``/tf``,
    ``/robot1/tf_static`` -> ``/robot1/tf``) where the bag has that. ``tf_static: null``: the
    bag's tree is not read at all. A present topic of another type is a TopicError."""
    if tf_static is None:
        return None, None
    dynamic = tf_static[: -len("_static")] if tf_static.endswith("_static") else None
    out: list[str | None] = []
    for topic, key in ((tf_static, "topics.tf_static"), (dynamic, f"{tf_static} without _static")):
        info = bag_topics.get(topic) if topic is not None else None
        if info is not None and info.msgtype not in MESSAGE_TYPES:
            raise TopicError(f"{source + ': ' if source else ''}topic {topic} ({key}) has type "
                             f"{info.msgtype}, expected {', '.join(MESSAGE_TYPES)}")
        out.append(topic if info is not None else None)
    return out[0], out[1]


def _stamps(stamps: int | Iterable[int] | np.ndarray) -> np.ndarray:
    if isinstance(stamps, (int, np.integer, np.ndarray)):
        return np.asarray(stamps, dtype=np.int64).reshape(-1)
    return np.fromiter((int(s) for s in stamps), dtype=np.int64)


def _clean(frame: str) -> str:
    return frame.lstrip("/")


@dataclass
class _Samples:
    """A dynamic edge's samples in arrival order (doubling arrays); sorted on demand."""

    parent: str
    origin: str  # where they come from, for messages: "/tf", "odometry /odom"
    ns: np.ndarray = field(default_factory=lambda: np.zeros(64, np.int64))
    t: np.ndarray = field(default_factory=lambda: np.zeros((64, 3)))
    q: np.ndarray = field(default_factory=lambda: np.zeros((64, 4)))
    n: int = 0
    in_order: bool = True
    _sorted: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    forgotten: int = 0  # samples dropped from the front by forget_before (named in messages)
    first_ever: int | None = None  # the first sample's stamp, once some are forgotten

    def append(self, ns: np.ndarray, t: np.ndarray, q: np.ndarray) -> None:
        if self.in_order and len(ns):  # the usual case: drop repeats here, sort never
            prev = np.r_[self.ns[self.n - 1] if self.n else ns[0] - 1, ns[:-1]]
            if np.any(ns < prev):
                self.in_order = False
            elif np.any(ns == prev):
                keep = ns != prev
                ns, t, q = ns[keep], t[keep], q[keep]
        k = len(ns)
        if not k:
            return
        while self.n + k > len(self.ns):
            self.ns = np.concatenate([self.ns, np.zeros_like(self.ns)])
            self.t = np.concatenate([self.t, np.zeros_like(self.t)])
            self.q = np.concatenate([self.q, np.zeros_like(self.q)])
        self.ns[self.n : self.n + k] = ns
        self.t[self.n : self.n + k] = t
        self.q[self.n : self.n + k] = q / np.linalg.norm(q, axis=1, keepdims=True)
        self.n += k
        self._sorted = None

    def forget_before(self, ns: int, least: int) -> None:
        """Drop the samples before the last one at or before ``ns``, so that a lookup at ``ns``
        or later interpolates exactly as before, once at least ``least`` of them can go (the
        arrays keep their capacity: a long recording's edge stops growing). Samples that
        arrived out of order are kept (they are sorted on demand)."""
        if not self.in_order or self.n < 2:
            return
        i = int(np.searchsorted(self.ns[: self.n], ns, side="right")) - 1
        if i < max(1, least):
            return
        if self.first_ever is None:
            self.first_ever = int(self.ns[0])
        k = self.n - i
        self.ns[:k] = self.ns[i : self.n].copy()
        self.t[:k] = self.t[i : self.n].copy()
        self.q[:k] = self.q[i : self.n].copy()
        self.n, self.forgotten, self._sorted = k, self.forgotten + i, None

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Samples by stamp (a repeated stamp keeps its first sample)."""
        if self._sorted is None:
            ns, t, q = self.ns[: self.n], self.t[: self.n], self.q[: self.n]
            if not self.in_order:
                order = np.argsort(ns, kind="stable")
                ns, t, q = ns[order], t[order], q[order]
                keep = np.r_[True, ns[1:] != ns[:-1]]
                ns, t, q = ns[keep], t[keep], q[keep]
            self._sorted = (ns, t, q)
        return self._sorted

    @property
    def first_ns(self) -> int:
        return int(self.arrays()[0][0])

    @property
    def last_ns(self) -> int:
        return int(self.arrays()[0][-1])

    def at(self, stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interpolated (N, 4, 4) at ``stamps`` (all inside the span) and nothing else."""
        ns, t, q = self.arrays()
        if len(ns) == 1:
            m = np.eye(4)
            m[:3, :3] = quaternion_matrices(q)[0]
            m[:3, 3] = t[0]
            return np.broadcast_to(m, (len(stamps), 4, 4)).copy(), np.zeros(len(stamps))
        i = np.clip(np.searchsorted(ns, stamps), 1, len(ns) - 1)
        t0, t1 = ns[i - 1], ns[i]
        s = np.clip((stamps - t0) / (t1 - t0), 0.0, 1.0)
        out = np.zeros((len(stamps), 4, 4))
        out[:, :3, :3] = quaternion_matrices(slerp(q[i - 1], q[i], s))
        out[:, :3, 3] = (1 - s)[:, None] * t[i - 1] + s[:, None] * t[i]
        out[:, 3, 3] = 1.0
        return out, s


@dataclass(frozen=True)
class _Static:
    parent: str
    m: np.ndarray  # (4, 4) parent_T_child
    origin: str


Edge = _Static | _Samples


class TransformBuffer:
    """The tree of frames of one recording (see the module doc). ``source`` (the bag path)
    prefixes every error message."""

    def __init__(self, source: str = "") -> None:
        self.source = source
        self._edges: dict[str, Edge] = {}  # child -> its edge to its parent
        self._owner: dict[str, str] = {}  # child -> the only origin whose samples it takes
        self.dropped: dict[str, int] = {}  # "origin child" -> samples dropped (owned edges)
        self._static_cache: dict[tuple[str, str], np.ndarray] = {}

    # -- building ---------------------------------------------------------------------------
    def _where(self) -> str:
        return f"{self.source}: " if self.source else ""

    def _check_parent(self, parent: str, child: str, origin: str) -> None:
        old = self._edges.get(child)
        if old is not None and old.parent != parent:
            raise TransformError(
                f"{self._where()}frame {child!r} has two parents: {old.parent!r} "
                f"({old.origin}) and {parent!r} ({origin}); a tf tree gives each frame one")
        if parent == child:
            raise TransformError(f"{self._where()}{origin}: frame {child!r} is its own parent")

    def set_static(self, parent: str, child: str, parent_T_child: np.ndarray,
                   origin: str = "tf_static", override: bool = False) -> None:
        """A static edge (valid at all times). ``override``: replace whatever edge ``child``
        had, whatever its parent (a pipeline extrinsic); else a second parent is an error."""
        parent, child = _clean(parent), _clean(child)
        if child in self._owner and not override:
            self.dropped[f"{origin} {child}"] = self.dropped.get(f"{origin} {child}", 0) + 1
            return
        if override:
            self._edges.pop(child, None)
            self._owner[child] = origin
        self._check_parent(parent, child, origin)
        if isinstance(self._edges.get(child), _Samples):
            raise TransformError(
                f"{self._where()}frame {child!r} is both static ({origin}) and dynamic "
                f"({self._edges[child].origin}) below {parent!r}")
        m = np.asarray(parent_T_child, dtype=np.float64)
        self._edges[child] = _Static(parent, m, origin)
        self._static_cache.clear()
        if override:
            self._check_loop(child)

    def add_samples(self, parent: str, child: str, stamps: np.ndarray, translations: np.ndarray,
                    quaternions: np.ndarray, origin: str = "/tf") -> None:
        """Time-stamped samples of the dynamic edge ``parent -> child``: stamps (N,) int ns,
        translations (N, 3), quaternions (N, 4) ``(x, y, z, w)``, non-zero (normalised here)."""
        parent, child = _clean(parent), _clean(child)
        owner = self._owner.get(child)
        if owner is not None and owner != origin:
            key = f"{origin} {child}"
            self.dropped[key] = self.dropped.get(key, 0) + len(stamps)
            return
        edge = self._edges.get(child)
        if edge is None:
            self._check_parent(parent, child, origin)
            edge = _Samples(parent, origin)
            self._edges[child] = edge
            self._static_cache.clear()
            self._check_loop(child)
        elif isinstance(edge, _Static):
            raise TransformError(
                f"{self._where()}frame {child!r} is both static ({edge.origin}) and dynamic "
                f"({origin}) below {parent!r}")
        else:
            self._check_parent(parent, child, origin)
        q = np.asarray(quaternions, dtype=np.float64).reshape(-1, 4)
        norms = np.einsum("ij,ij->i", q, q)
        if np.any(norms < _ZERO_NORM):
            i = int(np.argmax(norms < _ZERO_NORM))
            raise MessageError(
                f"{self._where()}{origin}: transform {parent} -> {child} at stamp "
                f"{int(stamps[i])} ns has a zero-norm quaternion")
        edge.append(np.asarray(stamps, dtype=np.int64).reshape(-1),
                    np.asarray(translations, dtype=np.float64).reshape(-1, 3), q)

    def own(self, child: str, origin: str) -> None:
        """Only ``origin`` gives the edge of ``child`` from now on (samples from elsewhere, and
        an edge already there from elsewhere, are dropped and counted)."""
        child = _clean(child)
        self._owner[child] = origin
        edge = self._edges.get(child)
        if edge is not None and edge.origin != origin:
            n = edge.n if isinstance(edge, _Samples) else 1
            key = f"{edge.origin} {child}"
            self.dropped[key] = self.dropped.get(key, 0) + n
            del self._edges[child]
            self._static_cache.clear()

    def add_message(self, msg: Any, topic: str, static: bool, log_ns: int = 0,
                    shift_ns: int | None = 0) -> None:
        """One tf2_msgs/TFMessage from ``topic`` (static: tf_static). A transform's stamp is its
        header stamp less ``shift_ns`` (its clock's offset, :mod:`ctl_data.bags.clocks`), or
        ``log_ns`` where that is zero or ``shift_ns`` is None (the topic on receive times)."""
        for tr in msg.transforms:
            parent, child = _clean(tr.header.frame_id), _clean(tr.child_frame_id)
            header = stamp_ns(tr.header.stamp)
            ns = header - shift_ns if header and shift_ns is not None else log_ns
            r, p = tr.transform.rotation, tr.transform.translation
            q = np.array([r.x, r.y, r.z, r.w], dtype=np.float64)
            if not parent or not child:
                raise MessageError(f"{self._where()}topic {topic}: a transform at stamp {ns} ns "
                                   f"has an empty frame name ({parent!r} -> {child!r})")
            if not np.all(np.isfinite(q)) or float(q @ q) < _ZERO_NORM:
                raise MessageError(
                    f"{self._where()}topic {topic}: transform {parent} -> {child} at stamp "
                    f"{ns} ns has a {'zero-norm' if np.all(np.isfinite(q)) else 'non-finite'} "
                    f"quaternion {tuple(float(v) for v in q)}")
            if static:
                m = np.eye(4)
                m[:3, :3] = quaternion_to_matrix(q)
                m[:3, 3] = (p.x, p.y, p.z)
                self.set_static(parent, child, m, origin=topic)
            else:
                self.add_samples(parent, child, np.array([ns]), np.array([[p.x, p.y, p.z]]),
                                 q[None, :], origin=topic)

    # -- the tree ---------------------------------------------------------------------------
    @property
    def frames(self) -> list[str]:
        names = set(self._edges)
        names.update(e.parent for e in self._edges.values())
        return sorted(names)

    def parent(self, frame: str) -> str | None:
        edge = self._edges.get(_clean(frame))
        return None if edge is None else edge.parent

    def __contains__(self, frame: object) -> bool:
        return isinstance(frame, str) and _clean(frame) in self.frames

    def _check_loop(self, frame: str) -> None:
        seen = [frame]
        f = frame
        while f in self._edges:
            f = self._edges[f].parent
            if f in seen:
                loop = " -> ".join([*seen[seen.index(f):], f])
                raise TransformError(f"{self._where()}the tf tree has a loop: {loop}")
            seen.append(f)

    def _ancestry(self, frame: str) -> list[str]:
        """``frame``, its parent, ..., its root."""
        out = [frame]
        while out[-1] in self._edges:
            out.append(self._edges[out[-1]].parent)
        return out

    def ancestors(self, frame: str) -> list[str]:
        """The frames above ``frame``: its parent, grandparent, ..., its tree's root."""
        return self._ancestry(_clean(frame))[1:]

    def roots(self) -> dict[str, list[str]]:
        """Each tree of the buffer: root -> its frames."""
        trees: dict[str, list[str]] = {}
        for f in self.frames:
            trees.setdefault(self._ancestry(f)[-1], []).append(f)
        return trees

    def describe(self) -> str:
        """The trees, for messages: ``odom: base_footprint, base_link, ...; map: ...``."""
        trees = self.roots()
        if not trees:
            return "no frames"
        return "; ".join(f"{root} -> {', '.join(f for f in fs if f != root) or '(nothing)'}"
                         for root, fs in sorted(trees.items()))

    def path(self, target: str, source: str, hint: str | None = None
             ) -> tuple[list[str], list[str]]:
        """Frames from ``source`` and from ``target`` up to (excluding) their lowest common
        ancestor; TransformError naming both when they are not connected. ``hint``: the fix to
        print (default: the pipeline's extrinsics key for ``source``)."""
        target, source = _clean(target), _clean(source)
        up_s, up_t = self._ancestry(source), self._ancestry(target)
        common = next((f for f in up_s if f in up_t), None)
        if common is None:
            fix = hint if hint is not None else (
                f"add it under 'extrinsics.{source}' in the pipeline")
            raise TransformError(
                f"{self._where()}no transform from frame {target!r} to {source!r}: they are "
                f"not connected (tf has: {self.describe()}); {fix}")
        return up_s[: up_s.index(common)], up_t[: up_t.index(common)]

    def dynamic_edges(self, target: str, source: str) -> list[str]:
        """Children of the dynamic edges between two frames (empty: a static chain)."""
        a, b = self.path(target, source)
        return [f for f in (*a, *b) if isinstance(self._edges[f], _Samples)]

    def span(self, target: str, source: str) -> tuple[int, int] | None:
        """The stamps ``[first, last]`` at which the chain can be looked up (None: static,
        valid at all times); first > last when its dynamic edges do not overlap."""
        dyn = [self._edges[f] for f in self.dynamic_edges(target, source)]
        samples = [e for e in dyn if isinstance(e, _Samples)]
        if not samples:
            return None
        return max(e.first_ns for e in samples), min(e.last_ns for e in samples)

    def latest(self, target: str, source: str) -> float:
        """The last stamp the chain can be looked up at (inf: a static chain)."""
        span = self.span(target, source)
        return float("inf") if span is None else float(span[1])

    def forget_before(self, ns: int, least: int = 4096) -> None:
        """Every dynamic edge drops its samples before the last one at or before ``ns`` (once
        ``least`` can go): lookups at ``ns`` or later are unchanged, earlier ones are refused
        as outside the samples. The extraction's pass calls it as it goes (issue 30: an hour
        of 50 Hz odometry is 180 000 samples)."""
        for edge in self._edges.values():
            if isinstance(edge, _Samples):
                edge.forget_before(ns, least)

    # -- lookups ----------------------------------------------------------------------------
    def _up(self, frames: list[str], stamps: np.ndarray | None) -> np.ndarray:
        """``ancestor_T_frames[0]`` along ``frames`` (a list from :meth:`path`), static: (4, 4)
        with the same products as before, dynamic: (N, 4, 4)."""
        acc: np.ndarray = np.eye(4)
        for i, f in enumerate(frames):
            edge = self._edges[f]
            if isinstance(edge, _Static):
                acc = edge.m @ acc
            else:
                assert stamps is not None
                m, _ = edge.at(stamps)
                acc = m if i == 0 else m @ acc  # (the product with the identity is skipped)
        return acc

    def lookup(self, target: str, source: str, stamps: int | Iterable[int] | np.ndarray = 0,
               hint: str | None = None) -> np.ndarray:
        """``target_T_source`` (maps points in ``source`` to ``target``) at ``stamps``: one
        stamp (int ns) -> (4, 4); an array -> (N, 4, 4). A static chain ignores the stamps."""
        target, source = _clean(target), _clean(source)
        scalar = isinstance(stamps, (int, np.integer)) or (
            isinstance(stamps, np.ndarray) and stamps.ndim == 0)
        ts = _stamps(stamps)
        if target == source:
            return np.eye(4) if scalar else np.broadcast_to(np.eye(4), (len(ts), 4, 4)).copy()
        up_s, up_t = self.path(target, source, hint)
        dynamic = [f for f in (*up_s, *up_t) if isinstance(self._edges[f], _Samples)]
        if not dynamic:
            key = (target, source)
            m = self._static_cache.get(key)
            if m is None:
                m = np.linalg.inv(self._up(up_t, None)) @ self._up(up_s, None)
                self._static_cache[key] = m
            return m.copy() if scalar else np.broadcast_to(m, (len(ts), 4, 4)).copy()
        for f in dynamic:
            self._check_span(target, source, f, ts)
        c_s, c_t = self._up(up_s, ts), self._up(up_t, ts)
        inv_t = rigid_inverse(c_t) if c_t.ndim == 3 else np.linalg.inv(c_t)
        out = np.matmul(inv_t, c_s)
        if out.ndim == 2:
            out = np.broadcast_to(out, (len(ts), 4, 4)).copy()
        return out[0] if scalar else out

    def _check_span(self, target: str, source: str, child: str, ts: np.ndarray) -> None:
        edge = self._edges[child]
        assert isinstance(edge, _Samples)
        ns = edge.arrays()[0]
        bad = (ts < ns[0]) | (ts > ns[-1])
        if len(ns) == 1:
            bad = ts != ns[0]
        if not bad.any():
            return
        t = int(ts[np.argmax(bad)])
        i = int(np.searchsorted(ns, t))
        before = f"{int(ns[i - 1])} ns" if i > 0 else "none"
        after = f"{int(ns[i])} ns" if i < len(ns) else "none"
        first = int(ns[0]) if edge.first_ever is None else edge.first_ever
        side = (f"{(first - t) / NS:.3f} s before the first" if t < first
                else f"{(ns[0] - t) / NS:.3f} s before the first kept" if t < ns[0]
                else f"{(t - ns[-1]) / NS:.3f} s after the last")
        many = f" ({int(bad.sum())} of {len(ts)} stamps are outside)" if len(ts) > 1 else ""
        raise TransformError(
            f"{self._where()}no transform from frame {target!r} to {source!r} at stamp {t} ns: "
            f"it is {side} sample of {edge.parent} -> {child} ({edge.origin}, "
            f"{len(ns) + edge.forgotten} samples {first}..{int(ns[-1])} ns; nearest before: "
            f"{before}, after: {after}); tf does not extrapolate{many}")

    def can_transform(self, target: str, source: str, stamp: int) -> bool:
        try:
            span = self.span(target, source)
        except TransformError:
            return False
        return span is None or span[0] <= stamp <= span[1]
