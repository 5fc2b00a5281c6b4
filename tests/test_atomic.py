"""Atomic writes: the new content or the old, and no temporary file left on failure."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ctl_data.atomic import (
    atomic_folder,
    atomic_path,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
)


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
