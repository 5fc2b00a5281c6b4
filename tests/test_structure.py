"""The package's shape: no import circles (imports inside functions count), no two public
classes of one name, and one real file per module (no symlinks)."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

from tools.structure import Structure, measure

REPO = Path(__file__).resolve().parents[1]


def test_no_import_circles() -> None:
    assert measure(REPO).circles() == []


def test_circles_are_found(tmp_path: Path) -> None:
    # the check above cannot pass by finding nothing: a circle held open by an import inside a
    # function is one, and one under TYPE_CHECKING is not
    pkg = tmp_path / "ctl_data"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from ctl_data import b\n")
    (pkg / "b.py").write_text("def f():\n    from ctl_data.a import x\n")
    (pkg / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                              "    from ctl_data.a import y\n")
    (pkg / "d.py").write_text("from . import c\n")
    st = measure(tmp_path)
    assert st.circles() == [["ctl_data.a", "ctl_data.b"]]
    assert st.edges[("ctl_data.c", "ctl_data.a")] == "typing"
    assert ("ctl_data.d", "ctl_data.c") in st.runtime_edges()
    assert Structure(lines={"x": 1}).circles() == []


def test_public_class_names_are_unique() -> None:
    where = defaultdict(list)
    for path in sorted((REPO / "ctl_data").rglob("*.py")):
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
                where[node.name].append(str(path.relative_to(REPO)))
    assert {name: files for name, files in where.items() if len(files) > 1} == {}


def test_no_symlinked_sources() -> None:
    assert [p for p in REPO.glob("ctl_data/**/*.py") if p.is_symlink()] == []
