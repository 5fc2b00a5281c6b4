"""The paths the claim checks write into their results name no folder of the machine."""

from __future__ import annotations

from pathlib import Path

import pytest

from experiments.paths import REPO, shown


def test_results_paths_are_relative(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert shown(REPO / "experiments" / "results") == "experiments/results"
    assert shown(REPO) == "."
    monkeypatch.setattr("tempfile.gettempdir", lambda: str(tmp_path))
    assert shown(tmp_path / "claim" / "runs") == "$TMPDIR/claim/runs"
    monkeypatch.chdir(tmp_path)
    assert shown("runs/x") == "$TMPDIR/runs/x"
    assert shown("/elsewhere/on/this/machine") == "machine"
