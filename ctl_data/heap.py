"""Returning freed heap memory to the OS (glibc's ``malloc_trim``), for long passes.

Why: the backbone allocates and frees buffers of a few MB per batch (its input, activations,
tokens). glibc serves those from the heap once its dynamic mmap threshold has risen past them,
and the freed pieces stay in the process: on a 480 s bag the extraction's peak RSS grew from
535 MB (30 s bag) to 659 MB, while the objects Python and numpy hold stayed flat (tracemalloc).
``malloc_trim(0)`` gives the free pages back (``madvise``), so the peak stays flat; it takes
about 5 ms, so the mapper calls it every few batches (``TRIM_EVERY_BATCHES``,
ctl_data/maps/mapper.py). Where the C library is not glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from typing import Any

_trim: Any = None
_looked_up = False


def release_free_heap() -> bool:
    """Give the C heap's free pages back to the OS; False where this is not glibc."""
    global _trim, _looked_up
    if not _looked_up:
        _looked_up = True
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _trim = getattr(libc, "malloc_trim", None)
        except OSError:
            _trim = None
        if _trim is not None:
            _trim.argtypes = [ctypes.c_size_t]
            _trim.restype = ctypes.c_int
    if _trim is None:
        return False
    _trim(0)
    return True


def release_free_memory() -> None:
    """:func:`release_free_heap`, and pyarrow's memory pool (mimalloc or jemalloc) asked to give
    its unused memory back too (``MemoryPool.release_unused``): between the bags of one process
    and the environments of a dataset, so that their peaks do not stack (issue 30). It changes
    no value."""
    import pyarrow as pa

    release_free_heap()
    pa.default_memory_pool().release_unused()
