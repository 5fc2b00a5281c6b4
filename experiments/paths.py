"""Paths as the results files record them: relative to the repository (or the working
folder), or under ``$TMPDIR``, never an absolute path of the machine that ran the check."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def shown(path: str | os.PathLike[str]) -> str:
    """``path`` for a results file: relative to the repository where it lies below it,
    ``$TMPDIR/...`` below the temporary folder, relative to the working folder below that, else
    its last part (an absolute path of another folder would name this machine's layout)."""
    p = Path(path).resolve()
    for base, prefix in ((REPO, ""), (Path(tempfile.gettempdir()).resolve(), "$TMPDIR/"),
                         (Path.cwd().resolve(), "")):
        if p.is_relative_to(base):
            rel = p.relative_to(base)
            return f"{prefix}{rel}" if str(rel) != "." else (prefix.rstrip("/") or ".")
    return Path(path).name if Path(path).is_absolute() else str(path)
