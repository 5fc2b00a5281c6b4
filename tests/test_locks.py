"""One run per output folder: a second one is refused naming the holder; a killed holder's lock
is taken over at once."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from ctl_data.errors import OutputError
from ctl_data.locks import lock_path, output_lock

ROOT = Path(__file__).resolve().parents[1]

HOLDER = """
import sys, time
from ctl_data.locks import output_lock
with output_lock(sys.argv[1], "extract park"):
    print("locked", flush=True)
    time.sleep(120)
"""


def test_second_lock_is_refused_naming_the_holder(tmp_path: Path) -> None:
    out = tmp_path / "ex"
    with output_lock(out, "extract park") as path:
        assert path == lock_path(out) == tmp_path / ".ex.ctl-lock"
        assert not out.exists()  # the lock is beside the folder: nothing created in its place
        with pytest.raises(OutputError) as err, output_lock(out, "extract river"):
            pass
        msg = str(err.value)
        assert "\n" not in msg
        assert msg.startswith(f"extract river: {out} is in use by another run (pid "
                              f"{os.getpid()} on ")
        assert "running `" in msg
        assert " since 20" in msg  # its start time, UTC
        with output_lock(tmp_path / "other", "extract"):  # another folder: its own lock
            pass
    assert not path.exists()  # removed at the end
    with output_lock(out, "again"):  # and free again
        pass


def test_a_killed_holder_releases_the_lock(tmp_path: Path) -> None:
    out = tmp_path / "ex"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(out)], stdout=subprocess.PIPE,
                            env=env, text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "locked"
        with pytest.raises(OutputError, match=rf"in use by another run \(pid {proc.pid} on .*"
                                              r"running `-c .*/ex` since"), \
                output_lock(out, "extract"):
            pass
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert lock_path(out).exists()  # left by the killed run ...
    with output_lock(out, "extract"):  # ... and taken over: the kernel dropped its lock
        pass
    assert not lock_path(out).exists()


def test_a_file_in_place_of_the_folder(tmp_path: Path) -> None:
    (tmp_path / "ex").write_text("not a folder")
    with pytest.raises(OutputError, match=r"^extract: output .*/ex exists and is not a "
                                          r"folder$"), output_lock(tmp_path / "ex", "extract"):
        pass


def test_a_file_system_without_locks_runs_with_a_warning(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch,
                                                         caplog: pytest.LogCaptureFixture
                                                         ) -> None:
    import errno
    import fcntl
    import logging

    def no_locks(fd: int, op: int) -> None:
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    with caplog.at_level(logging.WARNING, logger="ctl_data"), output_lock(tmp_path / "ex", "x"):
        pass
    assert "cannot be locked on this file system (No locks available)" in caplog.text
    assert not lock_path(tmp_path / "ex").exists()
