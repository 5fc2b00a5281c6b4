"""Files shipped with the package: the pipelines (``pipelines/*.yaml``) and the table schemas
(``schemas/*.json``).

Their one source is the repository's top level. A wheel maps them into the package at build
time (``ctl_data/pipelines``, ``ctl_data/schemas``: pyproject.toml's ``package-dir``), where
:mod:`importlib.resources` finds them; a checkout (an editable install, or the source tree on
``sys.path``) has them beside the package.
"""

from __future__ import annotations

import sys
from importlib import resources
from pathlib import Path

if sys.version_info >= (3, 11):
    from importlib.resources.abc import Traversable
else:  # pragma: no cover - Python 3.10
    from importlib.abc import Traversable

__all__ = ["PIPELINES_DIR", "SCHEMAS_DIR", "Traversable"]


def _shipped(name: str) -> Traversable:
    """The folder ``name``: inside an installed wheel's package, else beside the package."""
    inside = resources.files("ctl_data") / name
    if inside.is_dir():
        return inside
    return Path(__file__).resolve().parent.parent / name


#: The shipped pipelines: ``--pipeline NAME`` reads ``PIPELINES_DIR / "NAME.yaml"``.
PIPELINES_DIR: Traversable = _shipped("pipelines")
#: The versioned Arrow schemas of every table ``ctl`` writes: ``SCHEMAS_DIR / "NAME.json"``.
SCHEMAS_DIR: Traversable = _shipped("schemas")
