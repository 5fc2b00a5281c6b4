"""Arrow arrays from numpy arrays and lists, and back, without pyarrow's pandas check.

``pa.array(values, type)`` asks pyarrow's pandas shim whether ``values`` is a pandas object
before it converts anything, and the shim imports pandas to answer (pyarrow 27, wherever pandas
is installed, as in the dev extra): about 0.2 CPU-s the first time in a process, which the
extraction paid after its pass over the bag, on one core (bench/README.md, extraction start-up).
:func:`arrow_array` builds the same array from the value buffers (``pa.Array.from_buffers``)
for the plain types the tables use and leaves the rest to ``pa.array``; ``Array.to_numpy``
asks the same shim, and :func:`numpy_values` reads the value buffers instead.

Same array, by construction: a numpy array of the target's own dtype is wrapped as it is
(``pa.array`` does not copy it either); another numeric dtype is wrapped as its own Arrow type
and converted with Arrow's safe cast, as ``pa.array`` converts a numpy array (overflow and
truncation are errors there too); booleans are packed LSB first (Arrow's bit order); strings
are their UTF-8 bytes and int32 offsets. No validity buffer: NaN stays a value, as in
``pa.array`` of a numpy array. Back: the values as they are in the buffer (a read-only view for
one chunk, as ``to_numpy`` gives), booleans unpacked; with nulls, or another type, it is
``to_numpy(zero_copy_only=False)``. tests/test_arrow_arrays.py compares each case with pyarrow's
own.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pyarrow as pa

_NUMPY: dict[pa.DataType, np.dtype[Any]] = {
    pa.int64(): np.dtype(np.int64), pa.int32(): np.dtype(np.int32),
    pa.float64(): np.dtype(np.float64), pa.float32(): np.dtype(np.float32)}
_ARROW = {v: k for k, v in _NUMPY.items()}
_INT32_MAX = np.iinfo(np.int32).max


def arrow_array(values: np.ndarray | Sequence[Any] | pa.Array, type: pa.DataType) -> pa.Array:
    """``pa.array(values, type)``, for int32/int64/float32/float64/bool/string values without
    importing pandas (module doc); any other input goes to ``pa.array``."""
    if isinstance(values, pa.Array):
        return values if values.type == type else values.cast(type)
    if type == pa.string():
        return _strings(values) if isinstance(values, list) else pa.array(values, type)
    arr = np.asarray(values)
    if arr.ndim != 1 or arr.dtype.kind not in "biuf":
        return pa.array(values, type)
    if type == pa.bool_():
        if arr.dtype != np.bool_:
            return pa.array(values, type)
        bits = np.packbits(arr, bitorder="little")
        return pa.Array.from_buffers(pa.bool_(), len(arr), [None, pa.py_buffer(bits)])
    want = _NUMPY.get(type)
    own = _ARROW.get(arr.dtype)
    if want is None or own is None:
        return pa.array(values, type)
    wrapped = pa.Array.from_buffers(own, len(arr), [None, pa.py_buffer(np.ascontiguousarray(arr))])
    return wrapped if own == type else wrapped.cast(type)


def _strings(values: list[Any]) -> pa.Array:
    if not all(isinstance(v, str) for v in values):
        return pa.array(values, pa.string())
    data = [v.encode() for v in values]
    ends = np.cumsum([len(d) for d in data], dtype=np.int64)
    if len(ends) and ends[-1] > _INT32_MAX:
        return pa.array(values, pa.string())
    offsets = np.zeros(len(values) + 1, np.int32)
    offsets[1:] = ends
    return pa.Array.from_buffers(pa.string(), len(values),
                                 [None, pa.py_buffer(offsets), pa.py_buffer(b"".join(data))])


def numpy_values(values: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """``values.to_numpy(zero_copy_only=False)`` for int32/int64/float32/float64/bool values
    without nulls, without importing pandas (module doc); anything else goes to ``to_numpy``."""
    chunks = values.chunks if isinstance(values, pa.ChunkedArray) else [values]
    if not chunks or any(c.null_count for c in chunks):
        return values.to_numpy(zero_copy_only=False)
    parts: list[np.ndarray] = []
    for c in chunks:
        buf = c.buffers()[1]
        if c.type not in _NUMPY and c.type != pa.bool_():
            return values.to_numpy(zero_copy_only=False)
        if buf is None or len(c) == 0:
            parts.append(np.zeros(0, np.dtype(bool) if c.type == pa.bool_() else _NUMPY[c.type]))
        elif c.type == pa.bool_():
            bits = np.unpackbits(np.frombuffer(buf, np.uint8), bitorder="little",
                                 count=c.offset + len(c))
            parts.append(bits[c.offset:].astype(bool))
        else:
            dtype = _NUMPY[c.type]
            parts.append(np.frombuffer(buf, dtype, count=len(c), offset=c.offset * dtype.itemsize))
    return parts[0] if len(parts) == 1 else np.concatenate(parts)
