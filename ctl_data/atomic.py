"""Atomic writes: a reader sees the old file (or folder) or the new one, never half of one.

Every writer of ``ctl`` goes through here: a temporary sibling in the same folder (so the final
rename stays on one file system and is atomic), removed again on any failure, Ctrl-C included.

- :func:`atomic_path`: the temporary path for a writer that wants a file name (Parquet,
  safetensors); :func:`atomic_write_bytes`, :func:`atomic_write_text`, :func:`atomic_write_json`
  on top of it.
- :func:`atomic_folder`: a temporary folder, renamed into place as a whole (datasets, encoders);
  an existing folder is exchanged with the new one in one step (Linux ``renameat2``
  ``RENAME_EXCHANGE``), so the path always holds one of the two, and the old one is removed
  after.

Durability: the written file is fsynced before its rename, and its folder after it (a crash,
power loss included, leaves the old content or the new one, not an empty file). Permissions: a
file or folder is created with mode 0666 / 0777 less the umask, as ``open`` would make it.

Temporaries are named ``.<name>.ctl-tmp-<pid>-<hex>`` (:data:`TMP_TAG`); one left by a killed
run is removed by :func:`remove_stale` (called when a run takes its output lock,
:mod:`ctl_data.locks`).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import hashlib
import json
import logging
import os
import re
import secrets
import shutil
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ctl_data.errors import OutputError

log = logging.getLogger(__name__)

#: In the name of every temporary file or folder of ``ctl``: ``.<name>.ctl-tmp-<pid>-<hex>``.
TMP_TAG = ".ctl-tmp-"
#: An old folder moved aside where the one-step exchange is not available (then two renames).
OLD_TAG = ".ctl-old-"
_TEMP_RE = re.compile(r"^\.(?P<name>.+)(?P<tag>\.ctl-(?:tmp|old)-)(?P<pid>\d+)-[0-9a-f]+$")
#: A temporary older than this is stale even where its process id is in use again.
STALE_AFTER_S = 24 * 3600.0


def no_space(err: BaseException) -> bool:
    """Whether ``err`` says the disk (or the quota) is full: ENOSPC or EDQUOT, or pyarrow's
    message for them (its I/O errors carry no errno)."""
    return isinstance(err, OSError) and (err.errno in (errno.ENOSPC, errno.EDQUOT)
                                         or "No space left on device" in str(err)
                                         or "Disk quota exceeded" in str(err))


def file_sha256(path: str | Path) -> str:
    """sha256 (hex) of a file's bytes, read in blocks (the content hashes of manifests and
    checkpoints)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(1 << 20):
            h.update(block)
    return h.hexdigest()


def temp_sibling(path: Path, tag: str = TMP_TAG) -> Path:
    """A fresh temporary name beside ``path`` (not created)."""
    return path.parent / f".{path.name}{tag}{os.getpid()}-{secrets.token_hex(4)}"


def _fsync(path: Path, directory: bool = False) -> None:
    """fsync a file or folder; a folder's fsync where the file system refuses it is skipped."""
    flags = os.O_RDONLY | (os.O_DIRECTORY if directory else 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        if directory:
            return
        raise
    try:
        os.fsync(fd)
    except OSError as err:
        if not directory or err.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise
    finally:
        os.close(fd)


def _fsync_tree(root: Path) -> None:
    for folder, _dirs, files in os.walk(root):
        for f in files:
            _fsync(Path(folder) / f)
        _fsync(Path(folder), directory=True)


def _mkdir_parent(path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as err:
        raise OutputError(f"{path}: cannot create its folder {path.parent}: a file is in the "
                          f"way ({err.strerror})") from err
    except PermissionError as err:
        raise OutputError(f"{path}: cannot create its folder {path.parent}: permission "
                          "denied") from err


def _publish(tmp: Path, path: Path) -> None:
    try:
        os.replace(tmp, path)
    except IsADirectoryError as err:
        raise OutputError(f"{path}: is a folder; give a file path") from err
    except OSError as err:
        raise OutputError(f"{path}: cannot write: {err.strerror or err}") from err


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (an empty file, mode from the umask); on success
    it is fsynced and replaces ``path``, and the folder is fsynced."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; give a file path")
    _mkdir_parent(path)
    tmp = temp_sibling(path)
    try:
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666))
    except OSError as err:
        raise OutputError(f"{path}: cannot write in {path.parent}: {err.strerror or err}"
                          ) from err
    try:
        yield tmp
        _fsync(tmp)
        _publish(tmp, path)
        _fsync(path.parent, directory=True)
    except OSError as err:
        if no_space(err):  # one line naming the file; the old file is kept
            raise OutputError(f"{path}: cannot write: no space left on the device (free some, "
                              "or write elsewhere; the file there before is kept)") from err
        raise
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


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap the paths ``a`` and ``b`` in one step; False where the system cannot."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    res = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if res == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OutputError(f"{b}: cannot replace it: {os.strerror(err)}")


@contextmanager
def atomic_folder(folder: str | Path) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``folder``; on success it takes ``folder``'s place
    (an existing one is exchanged with it in one step and removed after), on failure it is
    removed. Where the exchange is not available the old folder is renamed aside first; a crash
    between the two renames leaves it as ``.<name>.ctl-old-*``, put back by
    :func:`remove_stale`."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"{folder}: exists and is not a folder")
    _mkdir_parent(folder)
    tmp = temp_sibling(folder)
    tmp.mkdir()  # mkdir, not mkdtemp: the published folder gets the usual (umask) permissions
    try:
        try:
            yield tmp
        except OSError as err:
            if no_space(err):
                raise OutputError(f"{folder}: cannot write: no space left on the device (free "
                                  "some, or write elsewhere; the folder there before is kept)"
                                  ) from err
            raise
        _fsync_tree(tmp)
        if not folder.exists():
            _publish(tmp, folder)
        elif _exchange(tmp, folder):
            shutil.rmtree(tmp, ignore_errors=True)  # tmp now holds the old folder
        else:
            old = temp_sibling(folder, OLD_TAG)
            os.replace(folder, old)
            os.replace(tmp, folder)
            shutil.rmtree(old, ignore_errors=True)
        _fsync(folder.parent, directory=True)
    except BaseException:  # Ctrl-C included: leave no temporary folder behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _stale(entry: Path, pid: int) -> bool:
    try:
        age = time.time() - entry.lstat().st_mtime
    except FileNotFoundError:
        return False
    return not _alive(pid) or age > STALE_AFTER_S


def remove_stale(folder: str | Path, name: str | None = None, recursive: bool = True) -> list[Path]:
    """Remove the temporaries of ``ctl`` in ``folder`` (and below it, if ``recursive``) that
    were left by a process no longer running (or are older than :data:`STALE_AFTER_S`);
    with ``name``, only those of that file or folder. An old folder moved aside by
    :func:`atomic_folder` whose replacement never arrived is put back. Returns what was
    removed."""
    root = Path(folder)
    if not root.is_dir():
        return []
    walk = os.walk(root) if recursive else [(str(root), [], [])]
    removed: list[Path] = []
    for here, dirs, _files in walk:
        entries = os.listdir(here)
        for entry in sorted(entries):
            m = _TEMP_RE.match(entry)
            if m is None or (name is not None and m["name"] != name):
                continue
            p = Path(here) / entry
            if not _stale(p, int(m["pid"])):
                continue
            target = Path(here) / m["name"]
            if m["tag"] == OLD_TAG and not target.exists():
                with contextlib.suppress(OSError):
                    os.replace(p, target)
                    log.warning("%s: put back the old folder a killed run had moved aside",
                                target)
                    continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p)
            log.debug("%s: removed a stale temporary", p)
        dirs[:] = [d for d in dirs if _TEMP_RE.match(d) is None]
    return removed
