"""Shared fixtures. Bags are written at run time; nothing binary is committed.

The test folders mirror the package (``tests/maps`` tests ``ctl_data/maps``, ...). Simulated
bags come from one session-scoped factory, so a bag that several test modules need is
simulated once per run.
"""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared"
HUSKY_BAG = SHARED / "realdata" / "husky_outdoor_2015.bag"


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
        from ctl_data.config import load_pipeline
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


@pytest.fixture(scope="session")
def sim_bags(tmp_path_factory: pytest.TempPathFactory) -> SimBags:
    """The session's simulated-bag factory (see :class:`SimBags`)."""
    return SimBags(tmp_path_factory.mktemp("sim-bags"))
