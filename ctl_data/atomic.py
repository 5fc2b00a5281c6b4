"""Atomic writes: a reader sees the old file (or folder) or the new one, never half of one.

Every writer of ``ctl`` goes through here: a temporary sibling in the same folder (so the final
``os.replace`` stays on one file system and is atomic), removed again on any failure, Ctrl-C
included.

- :func:`atomic_path`: the temporary path for a writer that wants a file name (Parquet,
  safetensors); :func:`atomic_write_bytes`, :func:`atomic_write_text`, :func:`atomic_write_json`
  on top of it.
- :func:`atomic_folder`: a temporary folder, renamed into place as a whole (datasets, encoders);
  an existing folder is swapped out and removed only after the new one is in place.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def atomic_write_json(path: str | Path, obj: Any, *, sort_keys: bool = True,
                      final_newline: bool = True) -> Path:
    """JSON with indent 2. The defaults are the pipeline side's (manifests, cards, encoders);
    run and checkpoint files are written unsorted without a final newline, and stay so, so that
    their bytes do not change between versions."""
    text = json.dumps(obj, indent=2, sort_keys=sort_keys)
    return atomic_write_text(path, text + "\n" if final_newline else text)


@contextmanager
def atomic_folder(folder: str | Path) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``folder``; on success it takes ``folder``'s place
    (an existing one is moved aside first and removed after), on failure it is removed."""
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    # mkdir rather than mkdtemp: the published folder gets the usual (umask) permissions
    tmp = folder.parent / f".{folder.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        yield tmp
        old = None
        if folder.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{folder.name}.old-", dir=folder.parent))
            os.replace(folder, old / folder.name)
        os.replace(tmp, folder)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:  # Ctrl-C included: leave no temporary folder behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise
