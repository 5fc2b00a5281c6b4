"""Open any bag, list its topics, iterate its messages in time order.

Every failure is a :class:`~ctl_data.errors.BagError` (or :class:`TopicError`) whose message
names the file, and where it applies the topic and stamp, so the CLI can print one line.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from ctl_data.errors import BagError, MessageError, TopicError

_BAG_SUFFIXES = {".mcap", ".db3", ".bag"}


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag."""

    name: str
    msgtype: str
    count: int
    rate_hz: float


@dataclass(frozen=True)
class BagInfo:
    """What ``ctl-data info`` prints."""

    path: str
    storage: str
    start_ns: int
    end_ns: int
    message_count: int
    topics: list[TopicInfo] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) / 1e9


def _storage_of(path: Path) -> str:
    if path.is_dir():
        if any(path.glob("*.mcap")):
            return "rosbag2 (mcap)"
        if any(path.glob("*.db3")):
            return "rosbag2 (sqlite3)"
        return "rosbag2"
    return {".mcap": "mcap", ".bag": "rosbag1", ".db3": "rosbag2 (sqlite3)"}.get(
        path.suffix, path.suffix or "unknown"
    )


class Bag:
    """An open bag. Use as a context manager: ``with open_bag(p) as bag: ...``."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f"{self.path}: no such file or folder")
        if self.path.is_file() and self.path.suffix not in _BAG_SUFFIXES:
            raise BagError(
                f"{self.path}: unknown bag format {self.path.suffix!r} "
                "(expected .mcap, .bag, .db3 or a rosbag2 folder)"
            )
        if self.path.is_dir() and not (self.path / "metadata.yaml").is_file():
            inside = sorted(p.name for p in self.path.iterdir() if p.suffix in _BAG_SUFFIXES)
            hint = (f"; it holds {', '.join(inside[:3])}{' ...' if len(inside) > 3 else ''}: "
                    f"give {'that file' if len(inside) == 1 else 'one of those files'}"
                    if inside else " (the folder holds no bag file)")
            raise BagError(f"{self.path}: folder without metadata.yaml is not a rosbag2 bag"
                           f"{hint}")
        self.storage = _storage_of(self.path)
        try:  # rosbags raises many types for unreadable paths, some already here
            self._reader = AnyReader(
                [self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)
            )
        except Exception as err:
            raise BagError(
                f"{self.path}: cannot read bag ({self.storage}): {_reason(err)}"
            ) from err

    def __enter__(self) -> Bag:
        try:
            self._reader.open()
        except Exception as err:  # rosbags raises many types for broken files
            raise BagError(
                f"{self.path}: cannot read bag ({self.storage}): {_reason(err)}"
            ) from err
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        # closing a broken reader must not mask the original error
        with contextlib.suppress(Exception):
            self._reader.close()

    # -- topics ------------------------------------------------------------------------------
    @property
    def topics(self) -> dict[str, TopicInfo]:
        """Topics by name, with type, message count and mean rate."""
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        for c in self._reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
            types[c.topic] = c.msgtype
        span = max(1, self._reader.end_time - self._reader.start_time) / 1e9
        return {
            t: TopicInfo(t, types[t], n, (n - 1) / span if n > 1 else 0.0)
            for t, n in sorted(counts.items())
        }

    @property
    def start_ns(self) -> int:
        return int(self._reader.start_time)

    @property
    def end_ns(self) -> int:
        return int(self._reader.end_time)

    def require(self, topic: str | None, key: str, types: Iterable[str]) -> str:
        """Check that ``topic`` exists with one of ``types``; return its message type.

        ``key`` is the pipeline key (e.g. ``topics.odom``) named in the error so the user knows
        which ``--set`` to use.
        """
        allowed = sorted(types)
        have = self.topics
        if topic is None or topic not in have:
            listing = ", ".join(f"{t} [{i.msgtype}]" for t, i in have.items()) or "(none)"
            which = "is not set" if topic is None else f"{topic!r} is not in the bag"
            raise TopicError(
                f"{self.path}: {key} {which}; the bag has: {listing}. "
                f"Use --set {key}=/your/topic"
            )
        msgtype = have[topic].msgtype
        if msgtype not in allowed:
            raise TopicError(
                f"{self.path}: topic {topic} ({key}) has type {msgtype}, expected one of "
                f"{', '.join(allowed)}"
            )
        return msgtype

    # -- messages ----------------------------------------------------------------------------
    def messages(self, topics: Iterable[str]) -> Iterator[tuple[str, str, int, Any]]:
        """Yield ``(topic, msgtype, log_time_ns, message)`` in time order for ``topics``."""
        wanted = set(topics)
        conns = [c for c in self._reader.connections if c.topic in wanted]
        if not conns:
            return
        it = self._reader.messages(connections=conns)
        last_ns = self.start_ns
        while True:
            try:
                conn, stamp, raw = next(it)
            except StopIteration:
                return
            except Exception as err:
                raise BagError(
                    f"{self.path}: bag is truncated or corrupt after t={last_ns} ns: {_reason(err)}"
                ) from err
            last_ns = stamp
            try:
                msg = self._reader.deserialize(raw, conn.msgtype)
            except Exception as err:
                raise MessageError(
                    f"{self.path}: topic {conn.topic} at stamp {stamp} ns: cannot decode "
                    f"{conn.msgtype}: {_reason(err)}"
                ) from err
            yield conn.topic, conn.msgtype, int(stamp), msg


def _reason(err: BaseException) -> str:
    text = " ".join(str(a) for a in err.args) if err.args else type(err).__name__
    return text.splitlines()[0] if text else type(err).__name__


def open_bag(path: str | Path) -> Bag:
    """Open a bag for reading (use the result as a context manager).

    Args:
        path: an MCAP file, a rosbag2 folder (``metadata.yaml`` and its storage files) or a
            ROS 1 ``.bag``.

    Raises:
        BagError: missing, truncated, not a bag, or of an unsupported format.
    """
    return Bag(path)


def bag_info(path: str | Path) -> BagInfo:
    """Summarise a bag: storage, time span and per-topic type, count and rate.

    Raises:
        BagError: as :func:`open_bag`.
    """
    with open_bag(path) as bag:
        topics = list(bag.topics.values())
        return BagInfo(
            path=str(path),
            storage=bag.storage,
            start_ns=bag.start_ns,
            end_ns=bag.end_ns,
            message_count=sum(t.count for t in topics),
            topics=topics,
        )
