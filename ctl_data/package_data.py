"""Files shipped inside the package: the pipelines (``ctl_data/pipelines/*.yaml``) and the table
schemas (``ctl_data/schemas/*.json``).

They are read through :mod:`importlib.resources`, so an installed wheel finds them as a
checkout does; nothing is looked up relative to the repository.
"""

from __future__ import annotations

import sys
from importlib import resources

if sys.version_info >= (3, 11):
    from importlib.resources.abc import Traversable
else:  # pragma: no cover - Python 3.10
    from importlib.abc import Traversable

__all__ = ["PIPELINES_DIR", "SCHEMAS_DIR", "Traversable"]

#: The shipped pipelines: ``--pipeline NAME`` reads ``PIPELINES_DIR / "NAME.yaml"``.
PIPELINES_DIR: Traversable = resources.files("ctl_data") / "pipelines"
#: The versioned Arrow schemas of every table ``ctl`` writes: ``SCHEMAS_DIR / "NAME.json"``.
SCHEMAS_DIR: Traversable = resources.files("ctl_data") / "schemas"
