"""Worker processes that die with their parent.

A run's local workers (the executor's pool, the simulator's render workers) must not outlive
the command that started them: an orphan keeps writing into a folder whose lock is gone, holds
the caller's stdout open, and is named as the holder of a per-bag lock by the rerun. Two guards,
both set up by the worker itself as it starts (:func:`die_with_parent`):

- Linux: the parent-death signal (``prctl(PR_SET_PDEATHSIG, SIGKILL)``): the kernel kills the
  worker the moment its parent ends, ``kill -9`` included. The signal follows the *thread* that
  started the worker, so pools are started from the thread that runs them.
- every system: a watchdog thread that ends the worker (``os._exit``) once its parent's pid is
  no longer its parent (the orphan was handed to init or a subreaper), checked every
  :data:`WATCH_EVERY_S`.

The parent's side (:func:`end_workers`, :func:`terminate_on_signals`): SIGTERM and SIGHUP become
an exception in the main thread, so the run unwinds its ``finally`` blocks, where the pool's
workers are killed rather than waited for (a job in the middle of a long step would otherwise
keep the parent waiting).
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import Any

log = logging.getLogger(__name__)

#: Seconds between the watchdog's looks at the parent's pid.
WATCH_EVERY_S = 0.5
#: The environment variable that hands a worker started with ``subprocess`` its parent's pid.
PARENT_ENV = "CTL_PARENT_PID"
_PR_SET_PDEATHSIG = 1


def _parent_death_signal() -> bool:
    """Ask the kernel to SIGKILL this process when its parent ends (Linux); False elsewhere."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)) == 0
    except (AttributeError, OSError):
        return False


def _watch(parent: int) -> None:
    while True:
        if os.getppid() != parent:
            os._exit(70)
        time.sleep(WATCH_EVERY_S)


def die_with_parent(parent: int | None = None) -> None:
    """Make this (worker) process end when ``parent`` (default: its parent now) ends: the
    parent-death signal where the system has it, and a watchdog thread on every system. A
    parent that already ended (before this call) ends this process at once."""
    if parent is None:
        parent = int(os.environ.get(PARENT_ENV) or os.getppid())
    _parent_death_signal()
    if os.getppid() != parent:  # the parent ended before the signal was armed
        os._exit(70)
    threading.Thread(target=_watch, args=(parent,), name="ctl-parent-watch", daemon=True
                     ).start()


def worker_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """The environment for a worker started with ``subprocess``: ``env`` (default: this
    process's) with this process's pid, which the worker hands :func:`die_with_parent`."""
    return {**(os.environ if env is None else env), PARENT_ENV: str(os.getpid())}


def end_workers(processes: Iterable[Any], grace_s: float = 2.0) -> None:
    """SIGTERM each live process of ``processes`` (``multiprocessing`` or ``subprocess``
    objects), then SIGKILL the ones still alive after ``grace_s``; waits for them all."""
    procs = list(processes)
    for p in procs:
        with contextlib.suppress(OSError, ValueError, AttributeError):
            p.terminate()
    deadline = time.monotonic() + grace_s
    for p in procs:
        with contextlib.suppress(OSError, ValueError, AttributeError):
            _join(p, max(0.0, deadline - time.monotonic()))
            if _alive(p):
                p.kill()
                _join(p, 5.0)


def _alive(p: Any) -> bool:
    if hasattr(p, "is_alive"):
        return bool(p.is_alive())
    return p.poll() is None


def _join(p: Any, timeout: float) -> None:
    if hasattr(p, "join"):
        p.join(timeout)
    else:
        with contextlib.suppress(Exception):
            p.wait(timeout)


class Terminated(BaseException):
    """The run got SIGTERM or SIGHUP: unwinds like Ctrl-C (exit 128 + the signal)."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"terminated by signal {signal.Signals(signum).name}")
        self.signum = signum


def _raise(signum: int, _frame: Any) -> None:
    raise Terminated(signum)


@contextmanager
def terminate_on_signals() -> Iterator[None]:
    """While the block runs (in the main thread), SIGTERM and SIGHUP raise
    :class:`Terminated`, so ``finally`` blocks run and end the workers; elsewhere a no-op. The
    handlers before are restored after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    saved = {}
    for sig in (signal.SIGTERM, signal.SIGHUP):
        if signal.getsignal(sig) in (signal.SIG_DFL, None):
            saved[sig] = signal.signal(sig, _raise)
    try:
        yield
    finally:
        for sig, old in saved.items():
            signal.signal(sig, old)
