"""What wrote a bag: ``ctl-data simulate``, or a robot.

``ctl-data simulate`` writes an MCAP metadata record named :data:`SIMULATE_METADATA` (its
environment, seed and duration) into every bag; ``ctl-data extract BAG`` with no ``--pipeline``
reads it (:func:`simulated`) to pick the simulator's pipeline for such a bag and the one
``init-pipeline`` would write for any other. Bags simulated before the record existed are known
by the writer's library string together with the ground-truth sidecar ``<bag>.truth.npz`` that
only ``simulate`` writes beside them.
"""

from __future__ import annotations

from pathlib import Path

from ctl_data.bags.writer import LIBRARY

#: The MCAP metadata record of a bag written by ``ctl-data simulate``.
SIMULATE_METADATA = "ctl_simulate"


def simulated(path: str | Path) -> dict[str, str] | None:
    """The ``simulate`` record of an MCAP bag (environment, seed, duration), None for any other
    bag (a rosbag2 folder, a ROS 1 bag, an MCAP of a robot, or one that cannot be read)."""
    p = Path(path)
    if not p.is_file() or p.suffix != ".mcap":
        return None
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        with open(p, "rb") as fh:
            reader = make_reader(fh)
            library = reader.get_header().library
            for record in reader.iter_metadata():
                if record.name == SIMULATE_METADATA:
                    return dict(record.metadata)
    except (OSError, McapError, ValueError, EOFError):
        return None
    if library == LIBRARY and p.with_name(p.name + ".truth.npz").exists():
        return {"env": "?", "seed": "?", "source": "an older simulated bag: writer and sidecar"}
    return None
