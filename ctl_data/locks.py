"""One run per output folder: an OS file lock held for the run.

``extract`` (per bag folder), ``build-dataset`` (the dataset), ``continual`` (the run folder)
and ``simulate --all`` (its folder) hold :func:`output_lock` while they write. The lock is an
exclusive ``fcntl.flock`` on ``<parent>/.<name>.ctl-lock``, a sibling of the folder rather than a
file in it: datasets and encoders are replaced as a whole folder (:func:`ctl_data.atomic.
atomic_folder`), which would carry a lock file inside away with the old folder. The lock file
holds who took it (pid, command line, start time, host), which a second run names in its
error; it is removed when the run ends. The kernel drops the lock of a killed process (kill -9
included), so a rerun takes it over at once; taking it also removes the stale temporaries of
killed runs in the folder (:func:`ctl_data.atomic.remove_stale`).

``flock`` locks are per open file: one process taking the same folder's lock twice is refused
too, as two processes are.
"""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import socket
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ctl_data.atomic import remove_stale
from ctl_data.errors import OutputError

log = logging.getLogger(__name__)

LOCK_SUFFIX = ".ctl-lock"
#: Seconds between a waiting run's tries of a lock.
WAIT_POLL_S = 0.5


def lock_path(folder: str | Path) -> Path:
    """The lock file of output folder ``folder``."""
    f = Path(folder).absolute()
    return f.parent / f".{f.name}{LOCK_SUFFIX}"


def _command_line() -> str:
    argv = [Path(sys.argv[0]).name if sys.argv else "python", *sys.argv[1:]]
    text = " ".join(argv)
    return text if len(text) <= 300 else text[:297] + "..."


def _holder(fd: int) -> str:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        info = json.loads(os.read(fd, 8192).decode() or "{}")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        info = {}
    if not isinstance(info, dict) or "pid" not in info:
        return "another process (it has not written its name yet)"
    return (f"pid {info.get('pid')} on {info.get('host', '?')}, running "
            f"`{info.get('command', '?')}` since {info.get('started', '?')}")


@contextmanager
def output_lock(folder: str | Path, what: str, wait_s: float = 0.0) -> Iterator[Path]:
    """Hold the lock of output folder ``folder`` for the ``with`` block; a folder locked by
    another run is an :class:`~ctl_data.errors.OutputError` naming who holds it, or, with
    ``wait_s``, is waited for (a warning names who holds it) that long before the error.
    ``what`` names this use in messages (``extract``, ``build-dataset``, ...). Yields the lock
    file."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"{what}: output {folder} exists and is not a folder")
    path = lock_path(folder)
    made = [p for p in [path.parent, *path.parent.parents] if not p.exists()]
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f"{what}: cannot create {path.parent}: {err.strerror or err}") from err
    deadline = time.monotonic() + wait_s
    told = False
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        except OSError as err:
            raise OutputError(f"{what}: cannot create the lock file {path}: "
                              f"{err.strerror or err}") from err
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            if time.monotonic() < deadline:
                if not told:
                    log.warning("%s: %s is in use by another run (%s): waiting for it (at most "
                                "%.0f s)", what, folder, holder, wait_s)
                    told = True
                time.sleep(WAIT_POLL_S)
                continue
            raise OutputError(f"{what}: {folder} is in use by another run ({holder}; lock "
                              f"{path}); wait for it to finish or choose another output"
                              ) from None
        except OSError as err:  # a file system without locks (some network mounts)
            if err.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.EINVAL):
                os.close(fd)
                raise OutputError(f"{what}: cannot lock {path}: {err.strerror or err}"
                                  ) from None
            log.warning("%s: %s cannot be locked on this file system (%s): running without "
                        "the one-run-per-folder check", what, path, err.strerror)
        # the previous holder removes the file when it ends: make sure ours is still the one
        # at the path, else another run may lock a new file there at the same time
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(path))
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        info = {"pid": os.getpid(), "host": socket.gethostname(), "command": _command_line(),
                "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
                "what": what}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        # stale temporaries of killed runs: the folder's own (inside it and beside it)
        here = folder.absolute()
        remove_stale(here)
        remove_stale(here.parent, name=here.name, recursive=False)
        yield path
    finally:
        path.unlink(missing_ok=True)  # before the unlock: see the check above
        os.close(fd)
        for p in made:  # folders made for the lock file alone, if still empty: no trace left
            try:
                p.rmdir()
            except OSError:
                break
