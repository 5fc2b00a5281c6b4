"""prefer_passive_wait (ctl_data/openmp.py): set before torch loads, never over the user's."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CODE = ("import os, sys\n"
        "{before}"
        "from ctl_data.openmp import prefer_passive_wait\n"
        "print(prefer_passive_wait(), os.environ.get('OMP_WAIT_POLICY'))\n")


def _run(env: dict[str, str], before: str = "") -> str:
    clean = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY",
                                                              "GOMP_SPINCOUNT")}
    out = subprocess.run([sys.executable, "-c", CODE.format(before=before)], cwd=ROOT,
                         env={**clean, **env}, capture_output=True, text=True, check=True)
    return out.stdout.strip()


def test_passive_where_nothing_is_set_and_torch_is_not_loaded() -> None:
    assert _run({}) == "True PASSIVE"


def test_the_users_setting_wins() -> None:
    assert _run({"OMP_WAIT_POLICY": "ACTIVE"}) == "False ACTIVE"
    assert _run({"GOMP_SPINCOUNT": "1000"}) == "False None"


def test_too_late_once_torch_is_loaded() -> None:
    # a stand-in module: the check is by name, and importing torch itself takes seconds
    assert _run({}, before="sys.modules['torch'] = sys\n") == "False None"
