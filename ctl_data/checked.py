"""The one checked reader of files a command takes from a run or a dataset.

Every file read back (a card, a pipeline, a stage's ``meta.json``, a tensor file, a Parquet part)
is checked before its bytes are used:

- a **regular file**: a FIFO, a device, a socket or a folder is refused (a FIFO would make the
  reader wait forever, ``/dev/zero`` would be read until memory runs out). The file is opened
  without blocking and checked on the open descriptor, so a file swapped after the check is not
  read either.
- **inside its folder** (``root``): a path whose real location leaves the folder (a symlink to
  another dataset's partition) is refused, naming where it leads.
- a **size limit** for text (JSON, YAML): :data:`MAX_TEXT_BYTES`.
- its **sha256**, where one was recorded: a folder's manifest (:func:`write_manifest`,
  :func:`read_manifest`) records the sha256 of each file a later command trusts (a dataset's
  card, pipeline and parts; a stage's ``meta.json``, which records its tensor files' own).

A folder written before manifests existed has none: it is read with a warning that says how to
have it checked (rebuild the dataset, retrain the stage). A manifest does not stop a deliberate
edit (its sha256 can be rewritten too); it catches damage and edits by hand, which are what was
seen (an edited ``normalisation.y_mean`` silently changed evaluate's NLL).
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import stat
from pathlib import Path
from typing import Any

from ctl_data.atomic import atomic_write_json
from ctl_data.errors import CtlError

log = logging.getLogger(__name__)

#: The most bytes a JSON or YAML file of a run or a dataset may have (cards, meta.json, pipelines).
MAX_TEXT_BYTES = 16 * 1024 * 1024
#: The manifest of a folder: the sha256 of each file in it a later command trusts.
MANIFEST_FILE = "_manifest.json"
MANIFEST_FORMAT = "ctl-manifest"
_BLOCK = 1 << 20


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "not a regular file"


def inside(path: str | Path, root: str | Path | None, what: str,
           error: type[CtlError] = CtlError) -> Path:
    """``path``, refused where its real location (links followed) is not inside ``root``."""
    path = Path(path)
    if root is None:
        return path
    real, top = path.resolve(), Path(root).resolve()
    if real != top and top not in real.parents:
        raise error(f"{path}: {what} leads outside {root} (to {real}); a link out of the "
                    "folder is not read: copy the file in, or rebuild the folder")
    return path


def _open_regular(path: Path, what: str, error: type[CtlError]) -> int:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise error(f"{path}: missing ({what})") from None
    except IsADirectoryError:
        raise error(f"{path}: cannot read {what}: is a folder, not a file") from None
    except OSError as err:
        if err.errno == errno.ENXIO:  # a socket, or a FIFO no one writes to
            raise error(f"{path}: cannot read {what}: not a regular file") from None
        raise error(f"{path}: cannot read {what}: {err.strerror or err}") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise error(f"{path}: cannot read {what}: {_kind(mode)}, not a regular file")
    os.set_blocking(fd, True)
    return fd


def check_regular(path: str | Path, what: str, error: type[CtlError] = CtlError,
                  root: str | Path | None = None) -> Path:
    """``path`` if it is a regular file (inside ``root`` where given), else ``error``."""
    path = inside(path, root, what, error)
    os.close(_open_regular(path, what, error))
    return path


def read_bytes(path: str | Path, what: str, error: type[CtlError] = CtlError, *,
               root: str | Path | None = None, limit: int | None = None,
               sha256: str | None = None) -> bytes:
    """The bytes of the regular file ``path``, checked: inside ``root``, at most ``limit``
    bytes (-1: :data:`MAX_TEXT_BYTES`), and of the recorded ``sha256`` (where given)."""
    if limit == -1:
        limit = MAX_TEXT_BYTES
    path = inside(path, root, what, error)
    fd = _open_regular(path, what, error)
    chunks: list[bytes] = []
    size = 0
    try:
        while block := os.read(fd, _BLOCK):
            size += len(block)
            if limit is not None and size > limit:
                raise error(f"{path}: {what} is larger than {limit} bytes: not read (is it the "
                            "right file?)")
            chunks.append(block)
    except OSError as err:
        raise error(f"{path}: cannot read {what}: {err.strerror or err}") from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if sha256 is not None:
        _compare(path, hashlib.sha256(data).hexdigest(), sha256, what, error)
    return data


def read_text(path: str | Path, what: str, error: type[CtlError] = CtlError, *,
              root: str | Path | None = None, limit: int | None = -1,
              sha256: str | None = None) -> str:
    """As :func:`read_bytes`, decoded as UTF-8 (size-limited by default)."""
    data = read_bytes(path, what, error, root=root, limit=limit, sha256=sha256)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise error(f"{path}: cannot read {what}: not UTF-8 text (byte {err.start})") from None


def read_json(path: str | Path, what: str, error: type[CtlError] = CtlError, *,
              root: str | Path | None = None, limit: int | None = -1,
              sha256: str | None = None, finite: bool = False) -> Any:
    """As :func:`read_text`, parsed as JSON (``finite``: NaN and Infinity refused)."""
    text = read_text(path, what, error, root=root, limit=limit, sha256=sha256)
    try:
        return json.loads(text, parse_constant=_no_constant) if finite else json.loads(text)
    except json.JSONDecodeError as err:
        raise error(f"{path}: cannot read {what}: not valid JSON ({err.msg}, line "
                    f"{err.lineno} column {err.colno})") from None
    except ValueError as err:
        raise error(f"{path}: cannot read {what}: {err}") from None
    except RecursionError:
        raise error(f"{path}: cannot read {what}: nested too deeply") from None


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def sha256_of(path: str | Path, what: str, error: type[CtlError] = CtlError, *,
              root: str | Path | None = None) -> str:
    """The sha256 of the regular file ``path`` (inside ``root``), read in blocks."""
    path = inside(path, root, what, error)
    fd = _open_regular(path, what, error)
    h = hashlib.sha256()
    try:
        while block := os.read(fd, _BLOCK):
            h.update(block)
    except OSError as err:
        raise error(f"{path}: cannot read {what}: {err.strerror or err}") from None
    finally:
        os.close(fd)
    return h.hexdigest()


def verify(path: str | Path, sha256: str | None, what: str, error: type[CtlError] = CtlError,
           *, root: str | Path | None = None, fix: str = "", record: str = "") -> Path:
    """``path`` once checked (a regular file inside ``root``, of the recorded ``sha256`` where
    given), for a reader that opens it itself (Parquet, safetensors)."""
    if sha256 is None:
        return check_regular(path, what, error, root)
    _compare(Path(path), sha256_of(path, what, error, root=root), sha256, what, error, fix,
             record)
    return Path(path)


def check_sha256(path: str | Path, data: bytes, sha256: str | None, what: str,
                 error: type[CtlError] = CtlError, fix: str = "") -> None:
    """Refuse ``data`` (read from ``path``) whose sha256 is not the recorded one (if any)."""
    if sha256 is not None:
        _compare(Path(path), hashlib.sha256(data).hexdigest(), sha256, what, error, fix)


def _compare(path: Path, found: str, want: str, what: str, error: type[CtlError],
             fix: str = "", record: str = "") -> None:
    if found != want:
        raise error(f"{path}: corrupt: its sha256 is {found[:16]}..., "
                    f"{record or 'the ' + MANIFEST_FILE} records {str(want)[:16]}... (changed "
                    f"or damaged since it was written: {what}); "
                    f"{fix or 'rewrite it with the command that made it'}")


# ---------------------------------------------------------------- manifests

def write_manifest(folder: str | Path, files: dict[str, str] | list[str] | None = None
                   ) -> Path:
    """Record the sha256 of files in ``folder`` in its manifest: ``files`` (name relative to
    the folder -> sha256, or names whose sha256 is taken now), or every regular file below the
    folder (the manifest and hidden names left out)."""
    folder = Path(folder)
    if isinstance(files, list):
        files = {n: sha256_of(folder / n, "a file") for n in files}
    if files is None:
        files = {}
        for here, dirs, names in os.walk(folder):
            dirs[:] = sorted(d for d in dirs if not d.startswith("."))
            for n in sorted(names):
                p = Path(here) / n
                rel = p.relative_to(folder).as_posix()
                if rel != MANIFEST_FILE and not n.startswith(".") and p.is_file():
                    files[rel] = sha256_of(p, "a file")
    return atomic_write_json(folder / MANIFEST_FILE,
                             {"format": MANIFEST_FORMAT, "files": dict(sorted(files.items()))})


def read_manifest(folder: str | Path, error: type[CtlError] = CtlError,
                  fix: str = "") -> dict[str, str] | None:
    """The sha256 by file name that ``folder``'s manifest records; None (with a warning) where
    the folder has no manifest (written before ctl recorded one)."""
    folder = Path(folder)
    path = folder / MANIFEST_FILE
    if not os.path.lexists(path):
        log.warning("%s: no %s (written by an older ctl): its files are not checked against "
                    "a recorded sha256%s", folder, MANIFEST_FILE, f"; {fix}" if fix else "")
        return None
    data = read_json(path, "the folder's manifest", error, root=folder)
    files = data.get("files") if isinstance(data, dict) else None
    if (not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT
            or not isinstance(files, dict)
            or not all(isinstance(k, str) and isinstance(v, str) for k, v in files.items())):
        raise error(f"{path}: not a ctl manifest (expected format {MANIFEST_FORMAT!r} and "
                    "files: name -> sha256)")
    return dict(files)


def recorded(manifest: dict[str, str] | None, folder: str | Path, name: str,
             error: type[CtlError] = CtlError) -> str | None:
    """The sha256 ``manifest`` records for ``name`` (None without a manifest); a manifest that
    does not list the file is ``error``."""
    if manifest is None:
        return None
    if name not in manifest:
        raise error(f"{Path(folder) / name}: not in the folder's {MANIFEST_FILE} (added after "
                    "the folder was written?)")
    return manifest[name]
