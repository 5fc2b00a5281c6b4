"""Compare two output trees of ctl file by file, for before/after checks of a change.

    python -m tools.compare_outputs BEFORE AFTER [--ignore KEY ...]

Parquet files: the same columns in the same order, each column equal value by value (floats
NaN-aware: pyarrow's ``Table.equals`` calls a file with NaN unequal to itself), and the same
key-value metadata. JSON files: equal after dropping the keys named by ``--ignore`` (default:
timings and absolute paths), compared leaf by leaf. Anything else: equal bytes. Prints one
line per difference and a count; exits 1 if any differ.

Used for issue 11: ``build-dataset`` over two 20 s simulated bags (``ctl-data simulate --env park
--duration 20 --seed 0`` and ``--env gravel --seed 1``, visual stage on, one encoder) with the
code before and after, then this script over the two output folders.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

DEFAULT_IGNORE = ("timing_s", "seconds", "bag", "path", "work", "extracted", "created")


def _strip(obj: Any, ignore: set[str]) -> Any:
    if isinstance(obj, dict):
        return {k: _strip(v, ignore) for k, v in obj.items() if k not in ignore}
    if isinstance(obj, list):
        return [_strip(v, ignore) for v in obj]
    return obj


def _leaves(obj: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, f"{prefix}.{k}")
    else:
        yield prefix, obj


def _same_column(a: pa.ChunkedArray, b: pa.ChunkedArray) -> bool:
    if a.type != b.type or len(a) != len(b):
        return False
    x, y = a.combine_chunks(), b.combine_chunks()
    while pa.types.is_list(x.type):
        if not np.array_equal(x.offsets.to_numpy(), y.offsets.to_numpy()):
            return False
        x, y = x.flatten(), y.flatten()
    u, v = x.to_numpy(zero_copy_only=False), y.to_numpy(zero_copy_only=False)
    return bool(np.array_equal(u, v, equal_nan=u.dtype.kind == "f"))


def compare_parquet(a: Path, b: Path, rel: Path) -> list[str]:
    ta, tb = pq.read_table(a), pq.read_table(b)
    out = []
    if ta.column_names != tb.column_names:
        out.append(f"{rel}: columns {ta.column_names} -> {tb.column_names}")
    cols = [c for c in ta.column_names if c in tb.column_names
            and not _same_column(ta.column(c), tb.column(c))]
    if cols:
        out.append(f"{rel}: values differ in {cols} ({ta.num_rows} -> {tb.num_rows} rows)")
    ma, mb = ta.schema.metadata or {}, tb.schema.metadata or {}
    for k in sorted((set(ma) | set(mb)) - {b"ARROW:schema"}):
        if ma.get(k) != mb.get(k):
            out.append(f"{rel}: metadata {k.decode()}: {(ma.get(k) or b'-')[:60]!r} -> "
                       f"{(mb.get(k) or b'-')[:60]!r}")
    return out


_MISSING = object()


def _same_leaf(x: Any, y: Any) -> bool:
    """Equal, a NaN equal to a NaN (JSON's NaN is a float unequal to itself)."""
    if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
        return True
    return bool(x == y) and type(x) is type(y)


def compare_json(a: Path, b: Path, rel: Path, ignore: set[str]) -> list[str]:
    la = dict(_leaves(_strip(json.loads(a.read_text()), ignore)))
    lb = dict(_leaves(_strip(json.loads(b.read_text()), ignore)))
    return [f"{rel}: {k}: {str(la.get(k, '-'))[:60]} -> {str(lb.get(k, '-'))[:60]}"
            for k in sorted(set(la) | set(lb))
            if not _same_leaf(la.get(k, _MISSING), lb.get(k, _MISSING))]


def compare_trees(before: Path, after: Path, ignore: set[str]) -> list[str]:
    files_a = {p.relative_to(before) for p in before.rglob("*") if p.is_file()}
    files_b = {p.relative_to(after) for p in after.rglob("*") if p.is_file()}
    out = [f"{rel}: only in {before}" for rel in sorted(files_a - files_b)]
    out += [f"{rel}: only in {after}" for rel in sorted(files_b - files_a)]
    for rel in sorted(files_a & files_b):
        a, b = before / rel, after / rel
        if rel.suffix == ".parquet":
            out += compare_parquet(a, b, rel)
        elif rel.suffix == ".json":
            out += compare_json(a, b, rel, ignore)
        elif a.read_bytes() != b.read_bytes():
            out.append(f"{rel}: bytes differ")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--ignore", nargs="*", default=list(DEFAULT_IGNORE),
                    help="JSON keys left out of the comparison, at any depth")
    args = ap.parse_args(argv)
    diffs = compare_trees(args.before, args.after, set(args.ignore))
    for line in diffs:
        print(line)
    print(f"{len(diffs)} difference(s)")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
