"""Atomic writes: the new content or the old, and no temporary file left on failure; modes from
the umask, fsync around the rename, stale temporaries of killed runs removed."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from ctl_data.atomic import (
    OLD_TAG,
    TMP_TAG,
    atomic_folder,
    atomic_path,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
)
from ctl_data.errors import OutputError
from ctl_data.locks import output_lock


def test_writes_and_json_conventions(tmp_path: Path) -> None:
    assert atomic_write_bytes(tmp_path / "a" / "b.bin", b"\x00\x01").read_bytes() == b"\x00\x01"
    assert atomic_write_text(tmp_path / "t.txt", "hi\n").read_text() == "hi\n"
    obj = {"b": 1, "a": [1, 2]}
    # pipeline side (manifests, cards): sorted keys, final newline
    assert atomic_write_json(tmp_path / "s.json", obj).read_text() == (
        '{\n  "a": [\n    1,\n    2\n  ],\n  "b": 1\n}\n')
    # run side (meta.json, metrics.json): insertion order, no final newline
    assert atomic_write_json(tmp_path / "r.json", obj, sort_keys=False,
                             final_newline=False).read_text() == (
        '{\n  "b": 1,\n  "a": [\n    1,\n    2\n  ]\n}')
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "r.json", "s.json", "t.txt"]


def test_json_creates_missing_folders(tmp_path: Path) -> None:
    p = atomic_write_json(tmp_path / "a" / "m.json", {"b": 1, "a": 2})
    assert json.loads(p.read_text()) == {"a": 2, "b": 1}


def test_failure_leaves_old_file_and_no_temporary(tmp_path: Path) -> None:
    p = atomic_write_text(tmp_path / "m.json", "old")
    with pytest.raises(TypeError, match="not JSON serializable"):
        atomic_write_json(p, {"x": object()})
    with pytest.raises(RuntimeError, match="boom"), atomic_path(p) as tmp:  # noqa: PT012 (fails inside)
        tmp.write_text("half")
        raise RuntimeError("boom")
    assert p.read_text() == "old"
    assert [q.name for q in tmp_path.iterdir()] == ["m.json"]


def test_folder_publish_replaces_whole_or_not_at_all(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    with atomic_folder(out) as tmp:
        (tmp / "a.txt").write_text("1")
        assert not out.exists()  # nothing visible before the end
    assert [p.name for p in out.iterdir()] == ["a.txt"]
    with atomic_folder(out) as tmp:
        (tmp / "b.txt").write_text("2")
    assert [p.name for p in out.iterdir()] == ["b.txt"]  # replaced as a whole
    with pytest.raises(KeyboardInterrupt), atomic_folder(out) as tmp:  # noqa: PT012 (fails inside)
        (tmp / "c.txt").write_text("3")
        raise KeyboardInterrupt
    assert [p.name for p in out.iterdir()] == ["b.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]  # no temporary folder left


# ---------------------------------------------------------------- permissions, fsync, stale files

@pytest.mark.parametrize(("umask", "file_mode", "dir_mode"), [(0o022, 0o644, 0o755),
                                                               (0o002, 0o664, 0o775),
                                                               (0o077, 0o600, 0o700)])
def test_modes_follow_the_umask(tmp_path: Path, umask: int, file_mode: int,
                                dir_mode: int) -> None:
    old = os.umask(umask)
    try:
        f = atomic_write_text(tmp_path / "f.txt", "x")
        with atomic_path(tmp_path / "p.bin") as tmp:
            tmp.write_bytes(b"1")  # a writer given a path (Parquet, safetensors) keeps the mode
        with atomic_folder(tmp_path / "ds") as d:
            atomic_write_text(d / "a.txt", "1")
    finally:
        os.umask(old)
    assert stat.S_IMODE(f.stat().st_mode) == file_mode
    assert stat.S_IMODE((tmp_path / "p.bin").stat().st_mode) == file_mode
    assert stat.S_IMODE((tmp_path / "ds").stat().st_mode) == dir_mode
    assert stat.S_IMODE((tmp_path / "ds" / "a.txt").stat().st_mode) == file_mode


def test_file_then_folder_fsynced_around_the_rename(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    events: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(a: object, b: object) -> None:
        events.append(("replace", str(b)))
        real_replace(a, b)  # type: ignore[arg-type]

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    target = tmp_path / "m.json"
    atomic_write_json(target, {"a": 1})
    kinds = [k for k, _ in events]
    assert kinds == ["fsync", "replace", "fsync"]
    assert TMP_TAG in events[0][1]  # the temporary's content, before it is renamed
    assert events[1][1] == str(target)
    assert events[2][1] == str(tmp_path)  # the folder's entry, after
    events.clear()
    with atomic_folder(tmp_path / "ds") as d:
        (d / "sub").mkdir()
        (d / "sub" / "x.txt").write_text("written without atomic_path")
    synced = [p for k, p in events if k == "fsync"]
    assert any(p.endswith("/sub/x.txt") for p in synced)  # every file of the new folder
    assert synced[-1] == str(tmp_path)


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_stale_temporaries_of_dead_runs_are_removed(tmp_path: Path) -> None:
    dead = _dead_pid()
    out = tmp_path / "ex"
    out.mkdir()
    stale = [out / f".states.parquet{TMP_TAG}{dead}-0a1b2c3d",
             tmp_path / f".ex{TMP_TAG}{dead}-00ff00ff"]  # a folder's temporary, beside it
    stale[1].mkdir()
    (stale[1] / "part-0.parquet").write_bytes(b"half")
    stale[0].write_bytes(b"half")
    live = out / f".manifest.json{TMP_TAG}{os.getpid()}-deadbeef"  # a running writer's
    live.write_text("{}")
    other = [out / ".states.parquet.x1y2z3.tmp", tmp_path / f".other{TMP_TAG}{dead}-12345678"]
    for p in other:  # not this tool's name pattern / another output's
        p.write_text("keep")
    with output_lock(out, "test"):
        pass
    assert not any(p.exists() for p in stale)
    assert live.exists()
    assert all(p.exists() for p in other)


def test_overwrite_swaps_in_one_step(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "ds"
    with atomic_folder(out) as d:
        (d / "old.txt").write_text("old")
    seen: list[list[str]] = []
    real_rmtree = shutil.rmtree

    def rmtree(path: object, *a: object, **k: object) -> None:
        seen.append(sorted(p.name for p in out.iterdir()))  # what the path holds meanwhile
        seen.append(sorted(p.name for p in Path(str(path)).iterdir()))
        real_rmtree(path, *a, **k)  # type: ignore[arg-type]

    monkeypatch.setattr(shutil, "rmtree", rmtree)
    with atomic_folder(out) as d:
        (d / "new.txt").write_text("new")
    assert seen == [["new.txt"], ["old.txt"]]  # the new one in place before the old one goes
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]


def test_crash_between_two_renames_puts_the_old_folder_back(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import ctl_data.atomic as atomic

    out = tmp_path / "ds"
    with atomic_folder(out) as d:
        (d / "old.txt").write_text("old")
    # where the one-step exchange is not available: two renames, killed between them
    monkeypatch.setattr(atomic, "_exchange", lambda a, b: False)
    real_replace = os.replace
    calls = []

    def replace(a: object, b: object) -> None:
        calls.append(b)
        if len(calls) == 2:
            raise KeyboardInterrupt  # as a kill right after the old folder moved aside
        real_replace(a, b)  # type: ignore[arg-type]

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(KeyboardInterrupt), atomic_folder(out) as d:
        (d / "new.txt").write_text("new")
    monkeypatch.undo()
    assert not out.exists()
    aside = [p for p in tmp_path.iterdir() if OLD_TAG in p.name]
    assert len(aside) == 1
    # the next run of a killed process's output: its pid is gone; here, age it instead
    os.utime(aside[0], (0, 0))
    with output_lock(out, "test"):
        assert [p.name for p in out.iterdir()] == ["old.txt"]  # put back
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_a_folder_where_a_file_goes_is_one_error(tmp_path: Path) -> None:
    (tmp_path / "d").mkdir()
    with pytest.raises(OutputError, match=r"/d: is a folder; give a file path"):
        atomic_write_text(tmp_path / "d", "x")
    (tmp_path / "f").write_text("keep")
    with pytest.raises(OutputError, match=r"/f/x\.txt: cannot create its folder"):
        atomic_write_text(tmp_path / "f" / "x.txt", "x")
    with pytest.raises(OutputError, match=r"/f: exists and is not a folder"), \
            atomic_folder(tmp_path / "f"):
        pass
    assert (tmp_path / "f").read_text() == "keep"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d", "f"]
