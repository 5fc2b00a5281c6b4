"""The package's import structure, measured: modules, rooms and floors, import edges, circles and
the largest modules.

    python -m tools.structure [REPO] [--json]

A *room* is a top-level module or subpackage of ``ctl_data`` (``ctl_data.train``, ``ctl_data.tf``,
...); a *floor* is a room's height in the graph of imports between rooms (a room that imports no
other room is on floor 1). An import edge joins two modules of the package; imports inside
functions count (they are imports all the same), those under ``if TYPE_CHECKING:`` do not (they
never run). A *circle* is a strongly connected set of two or more modules.
"""

from __future__ import annotations

import argparse
import ast
import json
from dataclasses import dataclass, field
from pathlib import Path

TOP, FUNCTION, TYPING = "top", "function", "typing"
_RANK = {TYPING: 0, FUNCTION: 1, TOP: 2}


@dataclass
class Structure:
    """What :func:`measure` finds; edges map (importer, imported) to the strongest kind seen."""

    lines: dict[str, int] = field(default_factory=dict)
    edges: dict[tuple[str, str], str] = field(default_factory=dict)

    def runtime_edges(self) -> set[tuple[str, str]]:
        return {e for e, kind in self.edges.items() if kind != TYPING}

    def circles(self) -> list[list[str]]:
        """Strongly connected sets of two or more modules (Tarjan), each sorted."""
        adj: dict[str, set[str]] = {m: set() for m in self.lines}
        for a, b in self.runtime_edges():
            adj[a].add(b)
        index: dict[str, int] = {}
        low: dict[str, int] = {}
        stack: list[str] = []
        on: set[str] = set()
        out: list[list[str]] = []

        def visit(v: str) -> None:
            index[v] = low[v] = len(index)
            stack.append(v)
            on.add(v)
            for w in sorted(adj[v]):
                if w not in index:
                    visit(w)
                    low[v] = min(low[v], low[w])
                elif w in on:
                    low[v] = min(low[v], index[w])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))

        for v in sorted(adj):
            if v not in index:
                visit(v)
        return sorted(out)

    def room_edges(self) -> set[tuple[str, str]]:
        return {(room(a), room(b)) for a, b in self.runtime_edges() if room(a) != room(b)}

    def floors(self) -> dict[str, int]:
        """Each room's floor (1 + the highest floor it imports); rooms in a circle share one."""
        adj: dict[str, set[str]] = {room(m): set() for m in self.lines}
        for a, b in self.room_edges():
            adj[a].add(b)
        memo: dict[str, int] = {}

        def floor(r: str, path: frozenset[str]) -> int:
            if r in memo:
                return memo[r]
            below = [floor(x, path | {r}) for x in adj[r] if x not in path]
            memo[r] = 1 + max(below, default=0)
            return memo[r]

        return {r: floor(r, frozenset()) for r in sorted(adj)}

    def summary(self) -> dict[str, object]:
        floors = self.floors()
        return {
            "modules": len(self.lines),
            "rooms": len(floors),
            "floors": max(floors.values(), default=0),
            "module_import_edges": len(self.runtime_edges()),
            "imports_inside_functions": sum(k == FUNCTION for k in self.edges.values()),
            "room_import_edges": len(self.room_edges()),
            "circles": self.circles(),
            "largest_modules": sorted(self.lines.items(), key=lambda kv: -kv[1])[:8],
            "modules_over_500_lines": sorted(m for m, n in self.lines.items() if n > 500),
        }


def room(module: str) -> str:
    """``ctl_data.train.stage`` -> ``train``; the package's own ``__init__`` is ``ctl_data``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def _modules(repo: Path) -> dict[str, Path]:
    out = {}
    for p in sorted((repo / "ctl_data").rglob("*.py")):
        if p.is_symlink() or "__pycache__" in p.parts:
            continue
        parts = list(p.relative_to(repo).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    top = repo / "cli.py"  # where the CLI lived before it moved into the package
    if top.is_file() and not top.is_symlink():
        out["cli"] = top
    return out


def _targets(module: str, node: ast.Import | ast.ImportFrom, is_pkg: bool,
             known: set[str]) -> set[str]:
    names: list[str] = []
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = node.module or ""
        if node.level:
            pkg = module.split(".") if is_pkg else module.split(".")[:-1]
            pkg = pkg[: len(pkg) - node.level + 1]
            base = ".".join([*pkg, base] if base else pkg)
        names = [f"{base}.{a.name}" if base else a.name for a in node.names] + [base]
    out = set()
    for name in names:
        while name and name not in known:
            name = name.rpartition(".")[0]
        if name and name != module:
            out.add(name)
    return out


def measure(repo: Path) -> Structure:
    """The import structure of ``repo/ctl_data``."""
    files = _modules(repo)
    known = set(files)
    st = Structure()
    for mod, path in files.items():
        src = path.read_text()
        st.lines[mod] = src.count("\n")
        tree = ast.parse(src)
        is_pkg = path.name == "__init__.py"
        kinds: dict[int, str] = {}
        for node in tree.body:
            if isinstance(node, ast.Import | ast.ImportFrom):
                kinds[id(node)] = TOP
            elif isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                for sub in ast.walk(node):
                    kinds[id(sub)] = TYPING
        for sub in ast.walk(tree):
            if isinstance(sub, ast.Import | ast.ImportFrom):
                kind = kinds.get(id(sub), FUNCTION)
                for target in _targets(mod, sub, is_pkg, known):
                    old = st.edges.get((mod, target))
                    if old is None or _RANK[kind] > _RANK[old]:
                        st.edges[(mod, target)] = kind
    return st


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("repo", nargs="?", default=".", type=Path)
    ap.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = ap.parse_args()
    s = measure(args.repo).summary()
    if args.json:
        print(json.dumps(s, indent=1))
        return
    for key, value in s.items():
        print(f"{key}: {value}")


if __name__ == "__main__":
    main()
