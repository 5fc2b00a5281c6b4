"""Shared fixtures. Bags are written at run time; nothing binary is committed.

The test folders mirror the package (``tests/maps`` tests ``ctl_data/maps``, ...). Simulated
bags come from one session-scoped factory, so a bag that several test modules need is
simulated once per run.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import pytest

from ctl_data.config import PipelineConfig, digest

SHARED = Path(__file__).resolve().parents[2] / "shared"
HUSKY_BAG = SHARED / "realdata" / "husky_outdoor_2015.bag"


@pytest.fixture(scope="module")
def one_thread() -> Iterator[None]:
    """One torch thread for a module (``pytestmark = pytest.mark.usefixtures("one_thread")``),
    as every trainer worker and the navigation controller run: on a 2-core machine more intra-op
    threads only contend. The number of threads before is restored after the module."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def husky_bag() -> Path:
    """The real ROS 1 (bz2) Husky recording shipped beside the checkout."""
    if not HUSKY_BAG.exists():
        pytest.skip(f"real bag not found at {HUSKY_BAG}")
    return HUSKY_BAG


class SimBags:
    """Simulated bags of the shipped ``sim`` pipeline, written once per session.

    ``get(env, seconds, seed)`` returns ``<folder>/<name>.mcap`` (its ``.truth.npz`` beside
    it), each bag alone in its folder so that a glob over the folder finds only it. The bags
    are shared between tests: read them, never write beside them.
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        self._made: dict[tuple[str, str, float, int], Path] = {}

    def get(self, env: str, seconds: float, seed: int, name: str | None = None) -> Path:
        from ctl_data.pipeline_file import load_pipeline
        from ctl_data.sim import SimOptions, options_from_pipeline, record

        name = name or env
        key = (name, env, float(seconds), seed)
        if key not in self._made:
            folder = self.root / f"{name}-{env}-{seconds:g}s-seed{seed}"
            folder.mkdir(parents=True)
            # what `ctl-data simulate --workers 1` writes
            opts, topics = options_from_pipeline(load_pipeline("sim"), SimOptions(workers=1))
            self._made[key] = record(env, folder / f"{name}.mcap", seconds, seed, False, opts,
                                     topics)
        return self._made[key]

    def without(self, bag: Path, *topics: str) -> Path:
        """``bag`` less ``topics`` (a robot without that sensor), written once per session
        beside the others, message bytes copied as they are."""
        from mcap.reader import make_reader

        from ctl_data.bags.writer import McapBagWriter

        name = "-".join(t.strip("/").replace("/", "_") for t in sorted(topics))
        out = self.root / f"{bag.parent.name}-without-{name}" / bag.name
        if not out.exists():
            dropped = set(topics)
            with open(bag, "rb") as fh, McapBagWriter(out, compression="lz4") as w:
                for record in make_reader(fh).iter_metadata():  # e.g. what wrote the bag
                    w.add_metadata(record.name, dict(record.metadata))
                fh.seek(0)
                for schema, channel, msg in make_reader(fh).iter_messages(log_time_order=True):
                    if channel.topic in dropped or schema is None:
                        continue
                    w.add_topic(channel.topic, schema.name,
                                latched="offered_qos_profiles" in channel.metadata)
                    w.write_raw(channel.topic, msg.log_time, msg.data)
        return out


@pytest.fixture(scope="session")
def sim_bags(tmp_path_factory: pytest.TempPathFactory) -> SimBags:
    """The session's simulated-bag factory (see :class:`SimBags`)."""
    return SimBags(tmp_path_factory.mktemp("sim-bags"))


def section_hash(cfg: PipelineConfig, sections: Iterable[str]) -> str:
    """Hash of the named top-level sections only, as a product handed exactly those (plain)
    sections hashes them: the reference the tests hold the products' provenance hashes to."""
    d = cfg.to_dict()
    return digest({s: d[s] for s in sorted(sections)})
