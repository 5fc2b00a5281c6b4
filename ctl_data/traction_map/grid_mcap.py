"""Traction maps as an MCAP of ``foxglove.Grid`` messages, for Foxglove over the bag.

One channel (default ``/ctl/traction_map``), protobuf-encoded ``foxglove.Grid`` (the schema
Foxglove made for multi-layer float grids; the message classes of the
``foxglove-schemas-protobuf`` package, its ``FileDescriptorSet`` as the MCAP schema), one
message per snapshot with log and publish time the snapshot's stamp, so Foxglove lines it up
with the bag when both are opened together. Frame: the extraction's odometry frame
(``frames.odom``). Every cell holds one float32 per layer (:func:`grid_layers`), NaN where empty;
the grid's origin is the snapshot's lower-left corner (cell (0, 0)), rows along +y, columns
along +x, as in the gridmaps layout. Colour a layer with Foxglove's 3D panel (the Grid's
"colour field").

The file is written under a temporary name and renamed when complete (:mod:`ctl_data.atomic`);
its bytes depend only on the maps (fixed chunk size and compression, no wall-clock time).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ctl_data.atomic import atomic_path
from ctl_data.errors import ConfigError

TOPIC = "/ctl/traction_map"
SCHEMA = "foxglove.Grid"
LIBRARY = "ctl-train predict-map"
CHUNK_SIZE = 1024 * 1024


def _grid_classes() -> tuple[Any, Any]:
    """The Grid and PackedElementField message classes (``foxglove-schemas-protobuf``)."""
    try:
        from foxglove_schemas_protobuf.Grid_pb2 import Grid
        from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    except ImportError as err:  # pragma: no cover - a dependency of the package
        raise ConfigError(f"predict-map: the MCAP needs foxglove-schemas-protobuf ({err}); "
                          "pip install 'foxglove-schemas-protobuf==0.4.0'") from err
    return Grid, PackedElementField


def file_descriptor_set(message_class: Any) -> bytes:
    """The serialised ``FileDescriptorSet`` of a protobuf message's file and every file it
    imports, dependencies first: what an MCAP ``protobuf`` schema holds."""
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet()
    done: set[str] = set()

    def add(fd: Any) -> None:
        if fd.name in done:
            return
        done.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        proto = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(proto)
        fds.file.append(proto)

    add(message_class.DESCRIPTOR.file)
    return bytes(fds.SerializeToString())


def grid_message(stamp_ns: int, frame: str, center: tuple[float, float], resolution: float,
                 rows: int, cols: int, layers: dict[str, np.ndarray]) -> Any:
    """A ``foxglove.Grid`` of one snapshot: ``layers`` (name -> (rows, cols)) as interleaved
    float32 fields of each cell."""
    grid_cls, field_cls = _grid_classes()
    names = list(layers)
    cells = np.stack([np.asarray(layers[n], np.float32).reshape(rows, cols) for n in names], -1)
    g = grid_cls()
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    g.timestamp.seconds, g.timestamp.nanos = sec, nsec
    g.frame_id = frame
    g.pose.position.x = float(center[0] - cols * resolution / 2)
    g.pose.position.y = float(center[1] - rows * resolution / 2)
    g.pose.position.z = 0.0
    g.pose.orientation.w = 1.0
    g.column_count = int(cols)
    g.cell_size.x = g.cell_size.y = float(resolution)
    g.cell_stride = 4 * len(names)
    g.row_stride = 4 * len(names) * int(cols)
    for i, n in enumerate(names):
        g.fields.append(field_cls(name=n, offset=4 * i, type=field_cls.FLOAT32))
    g.data = cells.astype("<f4").tobytes()
    return g


def write_grid_mcap(path: Path, frames: Iterable[tuple[int, Any]], topic: str = TOPIC) -> int:
    """Write ``(stamp_ns, Grid)`` messages to ``path`` atomically; returns how many."""
    from mcap.writer import CompressionType, Writer

    grid_cls, _ = _grid_classes()
    n = 0
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        w = Writer(fh, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        w.start(profile="", library=LIBRARY)
        sid = w.register_schema(name=SCHEMA, encoding="protobuf",
                                data=file_descriptor_set(grid_cls))
        cid = w.register_channel(topic=topic, message_encoding="protobuf", schema_id=sid)
        for stamp, msg in frames:
            w.add_message(channel_id=cid, log_time=int(stamp), publish_time=int(stamp),
                          data=msg.SerializeToString(), sequence=n)
            n += 1
        w.finish()
    return n


def grid_layers(layer_names: Sequence[str]) -> list[str]:
    """The layers a traction map's Grid carries: every layer but the visual latents."""
    return [n for n in layer_names if not n.startswith("feat_")]
