"""arrow_array (ctl_data/arrow_arrays.py): the array pa.array gives, without importing pandas."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from ctl_data.arrow_arrays import arrow_array, numpy_values

ROOT = Path(__file__).resolve().parents[1]
NAN = float("nan")

CASES: list[tuple[Any, pa.DataType]] = [
    (np.array([1.5, NAN, -0.0, 3e300]), pa.float64()),
    (np.array([1.5, NAN, 1e-46, 3.4e38, 1 / 3]), pa.float32()),  # float64 -> float32
    (np.array([1, 2, 3], np.float32), pa.float64()),
    (np.array([-(2**31), 0, 2**31 - 1]), pa.int32()),  # int64 -> int32
    (np.array([4, 5], np.int32), pa.int64()),
    (np.arange(10, dtype=np.int64)[::3], pa.int64()),  # not contiguous
    ([1, 2, 3], pa.int32()),
    ([0.5, 2.0], pa.float64()),
    ([], pa.int64()),
    ([], pa.float32()),
    (np.array([True, False, True] * 5), pa.bool_()),
    (np.zeros(0, bool), pa.bool_()),
    (["park", "park", "grävel", ""], pa.string()),
    ([], pa.string()),
    (pa.array([1, 2], pa.int64()), pa.int64()),
]


@pytest.mark.parametrize(("values", "type_"), CASES, ids=[f"{i}" for i in range(len(CASES))])
def test_the_array_pa_array_gives(values: Any, type_: pa.DataType) -> None:
    got, want = arrow_array(values, type_), pa.array(values, type_)
    assert got.type == want.type
    assert len(got) == len(want)
    assert got.null_count == want.null_count == 0
    assert got.offset == want.offset == 0
    # the same bytes (NaN included): no validity buffer, then values (and offsets)
    assert [b if b is None else b.to_pybytes() for b in got.buffers()] == \
        [b if b is None else b.to_pybytes() for b in want.buffers()]


def _chunked(type_: pa.DataType) -> list[pa.Array | pa.ChunkedArray]:
    rng = np.random.default_rng(0)
    if type_ == pa.bool_():
        vals = rng.random(37) < 0.5
    else:
        vals = (rng.normal(size=37) * 1000).astype(type_.to_pandas_dtype())
        if type_ in (pa.float32(), pa.float64()):
            vals[3] = np.nan
    a = pa.array(vals, type_)
    return [a, a.slice(5, 20), pa.chunked_array([a.slice(3), a.slice(1, 9), a.slice(0, 0)]),
            pa.chunked_array([a.slice(7)])]


@pytest.mark.parametrize("type_", [pa.int32(), pa.int64(), pa.float32(), pa.float64(),
                                   pa.bool_()], ids=str)
def test_numpy_values_are_to_numpy(type_: pa.DataType) -> None:
    for arr in _chunked(type_):
        got, want = numpy_values(arr), arr.to_numpy(zero_copy_only=False)
        assert got.dtype == want.dtype
        assert got.tobytes() == want.tobytes()


def test_numpy_values_with_nulls_or_strings_are_to_numpy() -> None:
    for arr in (pa.array([1.0, None, 3.0]), pa.array(["a", "b"])):
        np.testing.assert_array_equal(numpy_values(arr), arr.to_numpy(zero_copy_only=False))


def test_overflow_is_the_same_error() -> None:
    with pytest.raises(pa.ArrowInvalid, match=r"not in range|overflow"):
        pa.array(np.array([2**40]), pa.int32())
    with pytest.raises(pa.ArrowInvalid, match=r"not in range|overflow"):
        arrow_array(np.array([2**40]), pa.int32())


def test_pandas_is_not_imported() -> None:
    code = ("import sys, numpy as np, pyarrow as pa\n"
            "from ctl_data.arrow_arrays import arrow_array, numpy_values\n"
            "arrow_array(np.zeros(3), pa.float32()); arrow_array([1, 2], pa.int32())\n"
            "arrow_array(np.ones(3, bool), pa.bool_()); arrow_array(['a'], pa.string())\n"
            "numpy_values(pa.chunked_array([arrow_array(np.ones(3), pa.float64())]))\n"
            "numpy_values(arrow_array(np.ones(3, bool), pa.bool_()))\n"
            "sys.exit(1 if 'pandas' in sys.modules else 0)\n")
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT).returncode == 0
