"""A dataset's values checked against what its schemas say they are, before anything trains.

The types were checked before (a card's keys, a part's schema version); the values were not: a
card ``samples`` of 1e308 or a string, a feature std of -1, labels stored as strings, negative
label variances all trained, rc 0. The checks are by kind, not by a list of fields, so that a
field added to the card or to ``schemas/samples.json`` is covered by the rule of its kind:

- the card (:func:`check_card`): every number finite; a number under a *count* key
  (:data:`COUNT_KEYS`: ``samples``, ``drops``, ``blocks``, ``*_total``, ``*_count``, ``n_*``,
  ``bags_*``, ...) a non-negative integer of at most :data:`MAX_COUNT`; a *statistics* object
  (one with a ``std``, ``mean``, ``min`` or ``max`` key) finite or null, ``std`` >= 0 (0 only
  where min = max: a constant column), min <= mean <= max, and the statistics of a variance
  column (``card.variance_columns``, or a name ending in ``_var``) not below 0;
  ``label_columns``, ``phi_columns``, ``v_columns`` and ``variance_columns`` lists of names.
- a Parquet part (:func:`check_part`): each column the samples schema declares (its fixed
  fields, and the card's phi and v columns as its dynamic fields) has a type of the declared
  kind (a number, a string, a boolean); every float column is finite; a variance column is not
  negative.

A failure is a :class:`~ctl_data.errors.DatasetError` naming the file, the key or column, and
the value.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ctl_data.arrow_schemas import schema_spec
from ctl_data.errors import DatasetError

#: The largest count a card may hold (beyond it a float loses integers: 2**53).
MAX_COUNT = 2**53
#: Keys whose numbers (the key's own, or every number below it) are counts.
COUNT_KEYS = re.compile(r"^(samples|drops|blocks|counts|rows|bags_with_features|states|"
                        r"snapshots|pairs)$|_total$|_count$|^n_|_rows$|^bags_")
_STAT_KEYS = {"mean", "std", "min", "max"}
_COLUMN_LISTS = ("phi_columns", "v_columns", "label_columns", "variance_columns")
_KINDS = {"int64": "number", "int32": "number", "float64": "number", "float32": "number",
          "bool": "boolean", "string": "string"}


def _where(path: tuple[str, ...]) -> str:
    return ".".join(path) or "(top)"


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def check_card(card: dict[str, Any], source: str | Path) -> None:
    """Refuse a card whose values are not what their kind allows (see the module doc)."""
    for key in _COLUMN_LISTS:
        cols = card.get(key)
        if cols is not None and (not isinstance(cols, list)
                                 or not all(isinstance(c, str) and c for c in cols)):
            raise DatasetError(f"{source}: {key}: expected a list of column names, got "
                               f"{_shown(cols)}")
    variances = {str(c) for c in card.get("variance_columns") or []}
    _walk(card, (), False, variances, str(source))


def _walk(node: Any, path: tuple[str, ...], count: bool, variances: set[str],
          source: str) -> None:
    if isinstance(node, dict):
        if path and _STAT_KEYS & set(node) and all(not isinstance(v, dict | list)
                                                   for v in node.values()):
            _check_stats(node, path, variances, source)
            return
        for k, v in node.items():
            _walk(v, (*path, str(k)), count or bool(COUNT_KEYS.search(str(k))), variances,
                  source)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            _walk(v, (*path, str(i)), count, variances, source)
    elif count and node is not None:
        if not _is_number(node) or not isinstance(node, int) or not 0 <= node <= MAX_COUNT:
            raise DatasetError(f"{source}: {_where(path)}: a count must be a non-negative "
                               f"integer (at most 2**53), got {_shown(node)}")
    elif isinstance(node, float) and not math.isfinite(node):
        raise DatasetError(f"{source}: {_where(path)}: must be a finite number, got {node}")


def _check_stats(stats: dict[str, Any], path: tuple[str, ...], variances: set[str],
                 source: str) -> None:
    where = _where(path)
    for k, v in stats.items():
        if v is not None and (not _is_number(v) or not math.isfinite(v)):
            raise DatasetError(f"{source}: {where}.{k}: a statistic must be a finite number or "
                               f"null, got {_shown(v)}")
    std, lo, hi, mean = (stats.get(k) for k in ("std", "min", "max", "mean"))
    if std is not None and (std < 0 or (std == 0 and lo is not None and hi is not None
                                        and lo != hi)):
        raise DatasetError(f"{source}: {where}.std: a standard deviation must be positive "
                           f"(0 only for a constant column), got {std}")
    if lo is not None and hi is not None and lo > hi:
        raise DatasetError(f"{source}: {where}: min {lo} is above max {hi}")
    if mean is not None and lo is not None and hi is not None \
            and not lo - 1e-9 * abs(lo) <= mean <= hi + 1e-9 * abs(hi):
        raise DatasetError(f"{source}: {where}.mean: {mean} is outside [min, max] = "
                           f"[{lo}, {hi}]")
    name = path[-1]
    if (name in variances or name.endswith("_var")) and lo is not None and lo < 0:
        raise DatasetError(f"{source}: {where}.min: a variance cannot be negative, got {lo}")


def _shown(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


# ---------------------------------------------------------------- Parquet parts

def _kind(t: pa.DataType) -> str:
    if pa.types.is_boolean(t):
        return "boolean"
    if pa.types.is_integer(t) or pa.types.is_floating(t):
        return "number"
    if pa.types.is_string(t) or pa.types.is_large_string(t):
        return "string"
    return str(t)


def declared_kinds(phi_columns: Iterable[str], v_columns: Iterable[str],
                   schema: str = "samples") -> dict[str, str]:
    """Column -> kind (number, string, boolean) as the schema declares it: its fixed fields,
    then the dynamic phi and v columns (the types of the schema's dynamic fields)."""
    spec = schema_spec(schema)
    kinds = {f["name"]: _KINDS.get(f["type"], f["type"]) for f in spec["fields"]}
    dyn = [_KINDS.get(d["type"], d["type"]) for d in spec.get("dynamic_fields", [])]
    for cols, kind in zip((phi_columns, v_columns), [*dyn, "number", "number"], strict=False):
        kinds.update(dict.fromkeys(cols, kind))
    return kinds


def check_part(table: pa.Table, source: str | Path, kinds: dict[str, str],
               variances: Iterable[str] = ()) -> None:
    """Refuse a part whose columns are not of their declared kind, a float column with a NaN
    or an infinite value, or a variance column with a negative value (file, column, value)."""
    var = set(variances)
    for name in table.column_names:
        col = table.column(name)
        want = kinds.get(name)
        if want is not None and _kind(col.type) != want:
            first = col.slice(0, 1).to_pylist()
            raise DatasetError(f"{source}: column {name!r}: the schema declares a {want}, the "
                               f"file has {col.type}"
                               + (f" (first value {_shown(first[0])})" if first else ""))
        if not pa.types.is_floating(col.type) or len(col) == 0:
            continue
        a = col.to_numpy(zero_copy_only=False).astype(np.float64, copy=False)
        bad = ~np.isfinite(a)
        if bad.any():
            i = int(np.argmax(bad))
            raise DatasetError(f"{source}: column {name!r} has {int(bad.sum())} NaN/inf "
                               f"value(s) (row {i}: {a[i]})")
        if name in var or name.endswith("_var"):
            neg = a < 0
            if neg.any():
                i = int(np.argmax(neg))
                raise DatasetError(f"{source}: column {name!r}: a variance cannot be negative "
                                   f"({int(neg.sum())} value(s); row {i}: {a[i]})")
