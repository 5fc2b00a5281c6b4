"""tools.compare_outputs, the before/after check of a change: what it calls equal and what not."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tools.compare_outputs import compare_trees


def _tree(root: Path, doc: str, values: list[float]) -> Path:
    root.mkdir()
    (root / "m.json").write_text(doc)
    pq.write_table(pa.table({"v": values}), root / "t.parquet")
    (root / "r.md").write_text("same\n")
    return root


def test_equal_trees_nan_included(tmp_path: Path) -> None:
    doc = '{"x": NaN, "timing_s": {"a": 1}, "n": [1, 2]}'
    a = _tree(tmp_path / "a", doc, [1.0, np.nan])
    b = _tree(tmp_path / "b", doc.replace('"a": 1', '"a": 9'), [1.0, np.nan])  # timings ignored
    assert compare_trees(a, b, {"timing_s"}) == []


def test_differences_are_named(tmp_path: Path) -> None:
    a = _tree(tmp_path / "a", '{"x": 1, "y": [1, 2]}', [1.0, 2.0])
    b = _tree(tmp_path / "b", '{"x": 1.0, "y": [1, 3]}', [1.0, 2.5])
    (b / "extra.txt").write_text("")
    out = compare_trees(a, b, set())
    assert any(line.startswith("m.json: .x:") for line in out)  # 1 and 1.0 are not the same
    assert "t.parquet" in " ".join(out)
    assert any("extra.txt: only in" in line for line in out)
    assert len(out) == 4
