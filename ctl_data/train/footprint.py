"""Whether a continual run's data fits this machine's memory, decided before training starts.

A run holds an environment's splits as float32 arrays while it trains on it, evaluates every
environment's test split after each stage, and some methods keep past rows (``cm``); reading a
split goes through its Arrow table first. The estimate counts, conservatively, every row of every
environment of the run at once: ``rows x values per row x`` :data:`BYTES_PER_VALUE`, plus
:data:`BASE_BYTES` (the interpreter, torch and the models), per worker process. The constants
are measured (``python -m bench.bench_scale --only continual``: peak RSS against rows, results in
``bench/results/scale_continual.json``), not guessed.

A dataset whose estimate exceeds the memory available (``MemAvailable`` of ``/proc/meminfo``,
or the cgroup's limit where lower) is refused with what it would need, before anything is
written; a machine whose memory cannot be read is not checked.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path

from ctl_data.datasets.read import Dataset
from ctl_data.errors import DatasetError

log = logging.getLogger(__name__)

#: Bytes of peak memory per value (row x column) of the run's data: the fit of peak RSS against
#: values over 20k / 200k / 1M rows is 25.3 (``wvn``, 1 seed, 2 environments, 22 values a row);
#: taken 1.25x for the methods and seeds that hold more.
BYTES_PER_VALUE = 32.0
#: Bytes of peak memory of a run without data (the interpreter, torch, the models): the fit's
#: intercept is 502 MB (478.5 MiB); taken 1.1x.
BASE_BYTES = 550e6
_GIB = 1024**3


def env_rows(card: Dataset, env: str) -> int:
    """The rows of ``env`` the card records (all splits)."""
    e = card.card["envs"].get(env) or {}
    total = e.get("samples_total")
    if isinstance(total, int):
        return total
    samples = e.get("samples")
    return sum(v for v in samples.values() if isinstance(v, int)) if isinstance(samples, dict) \
        else 0


def need_bytes(card: Dataset, envs: Iterable[str], workers: int = 1) -> tuple[float, int]:
    """Estimated peak bytes of a run over ``envs`` with ``workers`` processes, and its rows."""
    rows = sum(env_rows(card, e) for e in dict.fromkeys(envs))
    width = len(card.phi_columns) + len(card.v_columns) + len(card.label_columns)
    return max(1, workers) * (BASE_BYTES + rows * width * BYTES_PER_VALUE), rows


def available_bytes() -> float | None:
    """Memory available to this process now: MemAvailable, or the cgroup's limit less its use
    where lower; None where neither can be read."""
    avail: float | None = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = float(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        avail = None
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        used = float(Path("/sys/fs/cgroup/memory.current").read_text().strip())
        if limit != "max":
            room = float(limit) - used
            avail = room if avail is None else min(avail, room)
    except (OSError, ValueError):
        pass
    return avail


def check_fits(card: Dataset, envs: Iterable[str], workers: int = 1,
               available: float | None = None) -> None:
    """Refuse a run whose data would not fit the memory available (see the module doc)."""
    need, rows = need_bytes(card, envs, workers)
    have = available_bytes() if available is None else available
    if have is None:
        log.debug("memory available unknown: the dataset's size is not checked")
        return
    if need > have:
        raise DatasetError(
            f"{card.path}: training on {rows:,} rows ({len(list(dict.fromkeys(envs)))} "
            f"environment(s){f', {workers} workers' if workers > 1 else ''}) would need about "
            f"{need / _GIB:.1f} GiB of memory, and {have / _GIB:.1f} GiB is available; use "
            "fewer environments or rows (a smaller dataset), fewer --workers, or a machine with "
            "more memory")
    log.debug("memory: about %.2f GiB needed for %d rows, %.1f GiB available", need / _GIB,
              rows, have / _GIB)
