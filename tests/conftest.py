"""Shared fixtures. Bags are written at run time; nothing binary is committed."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared"
HUSKY_BAG = SHARED / "realdata" / "husky_outdoor_2015.bag"


@pytest.fixture()
def husky_bag() -> Path:
    """The real ROS 1 (bz2) Husky recording shipped beside the checkout."""
    if not HUSKY_BAG.exists():
        pytest.skip(f"real bag not found at {HUSKY_BAG}")
    return HUSKY_BAG
