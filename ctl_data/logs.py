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
from typing import TextIO

#: Loggers of this project (``cli`` is the command-line module at the repository root).
PROJECT_LOGGERS = ("ctl_data", "cli", "bench")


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

    @property
    def progress(self) -> bool:
        """Whether progress bars are shown."""
        return not self.quiet


class _Stderr(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time of the record (a test runner swaps it)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, _value: TextIO) -> None:
        pass


_current = Verbosity()


def configure(verbosity: Verbosity) -> None:
    """Install the one stderr handler (idempotent) and set the levels; also the initializer
    of spawned worker processes, which start with logging unconfigured."""
    global _current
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


def current() -> Verbosity:
    """The verbosity last configured in this process."""
    return _current

