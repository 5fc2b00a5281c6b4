"""A labels-only extraction (a bag without a cloud) put in a dataset: the error says what is
missing and what to do, not to rerun the extraction that already ran (issue 27)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ctl_data.datasets import build_dataset
from ctl_data.errors import DatasetError
from ctl_data.extract.cache import MANIFEST_VERSION
from ctl_data.pipeline_file import load_pipeline

WHY = "topics.cloud is not set (point clouds are needed for the gridmaps)"


def _folder(path: Path, complete: bool, skipped: dict[str, str]) -> Path:
    path.mkdir(parents=True)
    (path / "manifest.json").write_text(json.dumps({
        "format_version": MANIFEST_VERSION, "bag": "bags/wheels.bag", "bag_id": path.name,
        "complete": complete, "skipped": skipped,
        "products": {"traction": {"file": "states.parquet"}}}))
    return path


def test_labels_only_and_incomplete_extractions_say_what_to_do(tmp_path: Path) -> None:
    cfg = load_pipeline("sim")
    labels = _folder(tmp_path / "labels", True, dict.fromkeys(
        ("elevation", "snapshots", "contacts"), WHY))
    with pytest.raises(DatasetError, match=r"labels: no wheel-contact samples: bags/wheels\.bag "
                       r"has traction labels only \(skipped elevation, snapshots, contacts: "
                       r"topics\.cloud is not set .*\)\. A dataset pairs each label with the map "
                       r"cells under the wheels.*leave this bag out of the dataset"):
        build_dataset(tmp_path / "ds", {"d1": [str(labels)]}, cfg)
    partial = _folder(tmp_path / "partial", False, {})
    with pytest.raises(DatasetError, match=r"partial: no wheel-contact samples: its extraction "
                       r"is incomplete .*rerun ctl-data extract bags/wheels\.bag --out .*partial "
                       r"\(a rerun finishes the job\)$"):
        build_dataset(tmp_path / "ds2", {"d1": [str(partial)]}, cfg)
