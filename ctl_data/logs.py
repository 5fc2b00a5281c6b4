"""Where the project's log records go: one handler to stderr, its level set by ``-v``/``-q``.

Modules log to ``logging.getLogger(__name__)`` and never configure logging; the command line
(and each worker process it spawns) calls :func:`configure` once. Records print as their bare
message, the text the commands printed before they logged. Default INFO; ``-v`` shows the
project's DEBUG records, ``-vv`` other libraries' too; ``-q`` keeps warnings and errors only and
switches progress bars off.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING, TextIO

if TYPE_CHECKING:
    _StreamHandler = logging.StreamHandler[TextIO]
else:  # not subscriptable at run time before Python 3.11
    _StreamHandler = logging.StreamHandler

#: Loggers of this project (``cli`` is the command-line module at the repository root).
PROJECT_LOGGERS = ("ctl_data", "cli")


@dataclass(frozen=True)
class Verbosity:
    """The ``-v`` count and ``-q`` flag of one command line."""

    verbose: int = 0
    quiet: bool = False

    @property
    def level(self) -> int:
        if self.quiet:
            return logging.WARNING
        return logging.DEBUG if self.verbose > 0 else logging.INFO


class _Stderr(_StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time of the record (a test runner swaps it)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, _value: TextIO) -> None:
        pass

    def emit(self, record: logging.LogRecord) -> None:
        # a line printed under live progress bars goes through tqdm, which redraws them below
        # it instead of cutting one in half
        if "tqdm" not in sys.modules:
            super().emit(record)
            return
        from tqdm import tqdm

        try:
            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:
            self.handleError(record)


_current = Verbosity()
#: Levels of the root and project loggers before the first :func:`configure`.
_saved: dict[str, int] | None = None


def _loggers() -> list[logging.Logger]:
    return [logging.getLogger(), *(logging.getLogger(n) for n in PROJECT_LOGGERS)]


def configure(verbosity: Verbosity) -> None:
    """Install the one stderr handler (idempotent) and set the levels; also the initializer
    of spawned worker processes, which start with logging unconfigured."""
    global _current, _saved
    if _saved is None:
        _saved = {lg.name: lg.level for lg in _loggers()}
    _current = verbosity
    root = logging.getLogger()
    if not any(isinstance(h, _Stderr) for h in root.handlers):
        handler = _Stderr()
        handler.setFormatter(logging.Formatter("%(message)s"))
        root.addHandler(handler)
    root.setLevel(logging.DEBUG if verbosity.verbose > 1 and not verbosity.quiet
                  else logging.WARNING)
    for name in PROJECT_LOGGERS:
        logging.getLogger(name).setLevel(verbosity.level)


def reset() -> None:
    """Undo :func:`configure` (a command run in-process, as the tests do, leaves no trace)."""
    global _current, _saved
    root = logging.getLogger()
    for h in [h for h in root.handlers if isinstance(h, _Stderr)]:
        root.removeHandler(h)
    for lg in _loggers():
        if _saved is not None and lg.name in _saved:
            lg.setLevel(_saved[lg.name])
    _current, _saved = Verbosity(), None


def current() -> Verbosity:
    """The verbosity last configured in this process."""
    return _current


def worker_verbosity() -> Verbosity | None:
    """What a spawned worker process should configure (:func:`init_worker`): this process's
    levels where a command line configured logging, None where a library caller did not (its
    workers then stay as quiet as it is)."""
    return None if _saved is None else _current


def init_worker(verbosity: Verbosity | None) -> None:
    """Initializer of spawned process pools: ``initargs=(worker_verbosity(),)``."""
    if verbosity is not None:
        configure(verbosity)
