"""Subprocess helpers the benchmarks share."""

from __future__ import annotations

import subprocess
from collections.abc import Sequence
from pathlib import Path


def run_two_at_a_time(commands: Sequence[Sequence[str]], cwd: Path) -> None:
    """Run ``commands`` two at a time (one per core); stop at the first that fails."""
    for i in range(0, len(commands), 2):
        procs = [subprocess.Popen(list(c), cwd=cwd) for c in commands[i:i + 2]]
        failed = [p for p in procs if p.wait()]
        if failed:
            raise SystemExit(f"command failed ({failed[0].args})")
