"""Workers die with their parent: the executor's local pool and the render workers, after the
parent is killed with SIGKILL (or ended with SIGTERM). Each test finds the workers by the pids
its own parent process wrote, and stops only those."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ctl_data.workers import Terminated, end_workers, terminate_on_signals

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")

#: A parent that runs two jobs of 60 s on a pool of 2; each job writes its worker's pid first.
POOL_PARENT = """
import sys
from ctl_data.executor import ExecutorSpec, run_jobs
job = (f"import os, time; open({sys.argv[1]!r}, 'a').write(str(os.getpid()) + ' '); "
       "time.sleep(60)")
run_jobs(exec, [job, job], ["a", "b"], ExecutorSpec("local", 2))
"""

#: A parent that starts one render worker reading the test's pipe, and writes its pid.
RENDER_PARENT = """
import subprocess, sys, time
from pathlib import Path
from ctl_data.sim.parallel import WORKER_MODULE
from ctl_data.workers import worker_env
p = subprocess.Popen([sys.executable, "-m", WORKER_MODULE], stdin=int(sys.argv[2]),
                     stdout=subprocess.DEVNULL, env=worker_env())
time.sleep(1.0)
Path(sys.argv[1]).write_text(str(p.pid))
time.sleep(60)
"""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True
    return state not in ("Z", "X")


def _wait_for(path: Path, proc: subprocess.Popen[bytes], n: int = 1,
              timeout: float = 60.0) -> list[int]:
    deadline = time.monotonic() + timeout
    while not path.exists() or len(path.read_text().split()) < n:
        assert proc.poll() is None, f"the parent ended early: {proc.stderr and proc.stderr.read()}"
        assert time.monotonic() < deadline, "the parent never wrote its workers' pids"
        time.sleep(0.05)
    time.sleep(0.1)
    return [int(p) for p in path.read_text().split()]


def _gone_within(pids: list[int], seconds: float) -> list[int]:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        live = [p for p in pids if _alive(p)]
        if not live:
            return []
        time.sleep(0.1)
    return [p for p in pids if _alive(p)]


def _env() -> dict[str, str]:
    root = str(Path(__file__).resolve().parents[1])
    return {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_pool_workers_die_with_their_parent(tmp_path: Path, sig: signal.Signals) -> None:
    pids_file = tmp_path / "pids"
    parent = subprocess.Popen([sys.executable, "-c", POOL_PARENT, str(pids_file)],
                              env=_env(), stderr=subprocess.PIPE)
    pids: list[int] = []
    try:
        pids = _wait_for(pids_file, parent, 2)
        assert len(pids) == 2
        assert all(_alive(p) for p in pids)
        parent.send_signal(sig)
        parent.wait(30)
        assert _gone_within(pids, 5.0) == [], "pool workers outlived their parent"
        if sig == signal.SIGTERM:  # unwound, not killed: the workers were ended first
            assert parent.returncode != 0
    finally:
        for p in pids:  # only the workers this test's parent started
            with contextlib.suppress(ProcessLookupError):
                if _alive(p):
                    os.kill(p, signal.SIGKILL)
        if parent.poll() is None:
            parent.kill()
        parent.wait()


def test_render_worker_dies_with_its_parent(tmp_path: Path) -> None:
    """The worker's stdin is a pipe this test holds open: only the guard can end it."""
    pid_file = tmp_path / "pid"
    read_end, write_end = os.pipe()
    parent = subprocess.Popen([sys.executable, "-c", RENDER_PARENT, str(pid_file),
                               str(read_end)], env=_env(), pass_fds=(read_end,),
                              stderr=subprocess.PIPE)
    os.close(read_end)
    pids: list[int] = []
    try:
        pids = _wait_for(pid_file, parent)
        assert _alive(pids[0])
        parent.kill()
        parent.wait(30)
        assert _gone_within(pids, 5.0) == [], "the render worker outlived its parent"
    finally:
        os.close(write_end)
        for p in pids:
            with contextlib.suppress(ProcessLookupError):
                if _alive(p):
                    os.kill(p, signal.SIGKILL)
        if parent.poll() is None:
            parent.kill()
        parent.wait()


def test_terminate_on_signals_raises_and_restores() -> None:
    # The default handler first: an earlier test may have left another one (Ray's driver
    # installs its own), and this test signals the test process itself.
    before = signal.signal(signal.SIGTERM, signal.SIG_DFL)

    def signalled() -> None:
        with terminate_on_signals():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1.0)

    try:
        with pytest.raises(Terminated, match="terminated by signal SIGTERM"):
            signalled()
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    finally:
        signal.signal(signal.SIGTERM, before)


def test_end_workers_kills_what_ignores_sigterm() -> None:
    p = subprocess.Popen([sys.executable, "-c", "import signal, time; "
                          "signal.signal(signal.SIGTERM, signal.SIG_IGN); print(1, flush=True); "
                          "time.sleep(60)"], stdout=subprocess.PIPE)
    try:
        assert p.stdout is not None
        assert p.stdout.readline().strip() == b"1"
        end_workers([p], grace_s=0.3)
        assert p.poll() == -signal.SIGKILL
    finally:
        if p.poll() is None:
            p.kill()
        p.wait()
