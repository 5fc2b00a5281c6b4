"""A dataset's outputs: --overwrite keeps the old dataset until the new one is in place, one
build per dataset folder."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

import ctl_data.datasets.write as write
from ctl_data.atomic import TMP_TAG
from ctl_data.config import PipelineConfig
from ctl_data.datasets import build_dataset
from ctl_data.errors import OutputError
from ctl_data.locks import output_lock
from tests.datasets.test_build import make_folder


def _digests(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("crash", [RuntimeError("disk full"), KeyboardInterrupt()])
def test_overwrite_keeps_the_old_dataset_until_the_new_one_is_complete(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, crash: BaseException) -> None:
    ex = tmp_path / "extracted"
    envs = {"d1": [make_folder(ex, "park_01")], "d2": [make_folder(ex, "river_01", 40.0)]}
    cfg = PipelineConfig()
    out = tmp_path / "datasets" / "ds"
    build_dataset(out, envs, cfg)
    before = _digests(out)
    real = write.write_table
    calls = []

    def failing(*a: object, **k: object) -> object:
        calls.append(a[1])
        if len(calls) == 2:  # half-way through the new dataset's partitions
            raise crash
        return real(*a, **k)  # type: ignore[arg-type]

    monkeypatch.setattr(write, "write_table", failing)
    with pytest.raises(type(crash)):
        build_dataset(out, {"d9": envs["d1"]}, cfg, overwrite=True)
    assert _digests(out) == before  # the old dataset, whole
    assert sorted(p.name for p in out.parent.iterdir()) == ["ds"]  # no temporary, no lock
    monkeypatch.undo()
    card = build_dataset(out, {"d9": envs["d1"]}, cfg, overwrite=True)
    assert list(card["envs"]) == ["d9"]
    assert not [p for p in out.parent.rglob("*") if TMP_TAG in p.name]


def test_a_dataset_being_built_is_refused(tmp_path: Path) -> None:
    envs = {"d1": [make_folder(tmp_path / "extracted", "park_01")]}
    out = tmp_path / "ds"
    with output_lock(out, "build-dataset"), \
            pytest.raises(OutputError, match=rf"^build-dataset: {out} is in use by another run"):
        build_dataset(out, envs, PipelineConfig())
    assert not out.exists()
