"""Write bare MCAP files of real ROS 2 Humble messages (CDR + ``ros2msg`` definitions).

The messages are rosbags typestore objects (``writer.types['nav_msgs/msg/Odometry'](...)``),
serialised with ``typestore.serialize_cdr``; each schema carries the full message definition from
``typestore.generate_msgdef`` so rosbags' AnyReader, the mcap library's readers and Foxglove all
decode them without a ROS install.

Safety: an existing output is never overwritten unless asked; the file is written under a
temporary name in the same folder and renamed on a clean close, so a half-written bag is never
mistaken for a whole one (an error or Ctrl-C removes the temporary file). Output bytes depend only
on what is written: fixed chunk size, compression and library string, no wall-clock time.
"""

from __future__ import annotations

import os
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

from mcap.writer import CompressionType, Writer
from rosbags.typesys import Stores, get_typestore

from ctl_data.errors import BagError

LIBRARY = "ctl-data bag writer"
CHUNK_SIZE = 4 * 1024 * 1024

# Latched QoS (what tf_static publishers offer), as rosbag2 stores it.
LATCHED_QOS = (
    "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 1\n"
    "  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  liveliness: 1\n  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  avoid_ros_namespace_conventions: false\n"
)


def partial_path(path: Path) -> Path:
    """The temporary name a bag is written under before it is complete."""
    return path.with_name(f".{path.name}.partial")


def check_output(path: str | Path, overwrite: bool) -> Path:
    """Refuse an existing output unless ``overwrite``; refuse a missing parent folder name."""
    p = Path(path)
    if p.suffix != ".mcap":
        raise BagError(f"{p}: output bag must end in .mcap")
    if p.is_dir():
        raise BagError(f"{p}: is a folder, expected a .mcap file name")
    if p.exists() and not overwrite:
        raise BagError(f"{p}: already exists (use --overwrite to replace it)")
    return p


class McapBagWriter:
    """Context manager writing one bare ``.mcap`` file.

    >>> with McapBagWriter("out.mcap") as bag:              # doctest: +SKIP
    ...     bag.add_topic("/odom", "nav_msgs/msg/Odometry")
    ...     bag.write("/odom", stamp_ns, msg)
    """

    def __init__(
        self,
        path: str | Path,
        overwrite: bool = False,
        compression: str = "zstd",
        chunk_size: int = CHUNK_SIZE,
    ) -> None:
        self.path = check_output(path, overwrite)
        self.tmp = partial_path(self.path)
        self.typestore = get_typestore(Stores.ROS2_HUMBLE)
        self.types = self.typestore.types
        try:
            self._compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                                 "none": CompressionType.NONE}[compression]
        except KeyError:
            raise BagError(f"{self.path}: unknown compression {compression!r} "
                           "(zstd, lz4, none)") from None
        self._chunk_size = chunk_size
        self._fh: BinaryIO | None = None
        self._writer: Writer | None = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._seq: dict[str, int] = {}
        self.message_count = 0

    # -- lifecycle ------------------------------------------------------------------------------
    def __enter__(self) -> McapBagWriter:
        parent = self.path.parent
        if not parent.exists():
            parent.mkdir(parents=True, exist_ok=True)
        try:
            self._fh = open(self.tmp, "wb")
        except OSError as err:
            raise BagError(f"{self.path}: cannot write: {err.strerror or err}") from err
        self._writer = Writer(self._fh, chunk_size=self._chunk_size,
                              compression=self._compression)
        self._writer.start(profile="ros2", library=LIBRARY)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        fh, writer = self._fh, self._writer
        self._fh = self._writer = None
        ok = exc_type is None
        try:
            if ok and writer is not None:
                writer.finish()
        except Exception:
            ok = False
            raise
        finally:
            if fh is not None:
                fh.close()
            if ok:
                os.replace(self.tmp, self.path)
            else:
                self.tmp.unlink(missing_ok=True)

    # -- topics and messages --------------------------------------------------------------------
    def add_topic(self, topic: str, msgtype: str, latched: bool = False) -> None:
        """Register ``topic`` with ROS 2 type ``msgtype`` (e.g. ``sensor_msgs/msg/Image``)."""
        w = self._require_open()
        if topic in self._channels:
            if self._channels[topic][1] != msgtype:
                raise BagError(f"{self.path}: topic {topic} already registered as "
                               f"{self._channels[topic][1]}, not {msgtype}")
            return
        if msgtype not in self.types:
            raise BagError(f"{self.path}: unknown ROS 2 Humble message type {msgtype!r}")
        sid = self._schemas.get(msgtype)
        if sid is None:
            text, _ = self.typestore.generate_msgdef(msgtype, ros_version=2)
            sid = w.register_schema(name=msgtype, encoding="ros2msg", data=text.encode())
            self._schemas[msgtype] = sid
        meta = {"offered_qos_profiles": LATCHED_QOS} if latched else {}
        cid = w.register_channel(topic=topic, message_encoding="cdr", schema_id=sid,
                                 metadata=meta)
        self._channels[topic] = (cid, msgtype)
        self._seq[topic] = 0

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """An MCAP metadata record (e.g. what wrote the bag: ``ctl-data simulate``)."""
        self._require_open().add_metadata(name, data)

    def register_type(self, msgtype: str, definition: str) -> None:
        """Add a message type of this project (``.msg`` text, e.g. the debug bag's labels) to
        the typestore; its full definition goes into the bag's schema like any other, so
        rosbags and Foxglove decode it by its field names."""
        from rosbags.typesys import get_types_from_msg

        if msgtype not in self.types:
            self.typestore.register(get_types_from_msg(definition, msgtype))
            self.types = self.typestore.types

    def write(self, topic: str, stamp_ns: int, msg: Any) -> None:
        """Serialise ``msg`` (a typestore object) and write it with log = publish time."""
        cid, msgtype = self._channel(topic)
        self.write_raw(topic, stamp_ns, bytes(self.typestore.serialize_cdr(msg, msgtype)), cid)

    def write_raw(self, topic: str, stamp_ns: int, data: bytes, cid: int | None = None) -> None:
        """Write already-serialised CDR bytes."""
        w = self._require_open()
        if cid is None:
            cid = self._channel(topic)[0]
        seq = self._seq[topic]
        self._seq[topic] = seq + 1
        w.add_message(channel_id=cid, log_time=int(stamp_ns), publish_time=int(stamp_ns),
                      data=data, sequence=seq)
        self.message_count += 1

    def _channel(self, topic: str) -> tuple[int, str]:
        try:
            return self._channels[topic]
        except KeyError:
            raise BagError(f"{self.path}: topic {topic} was not registered "
                           "(call add_topic first)") from None

    def _require_open(self) -> Writer:
        if self._writer is None:
            raise BagError(f"{self.path}: writer is not open (use it as a context manager)")
        return self._writer
