"""The manifest's format version: written, and checked when a rerun reads the cache back."""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path
from typing import Any

import pytest

from ctl_data.extract import extract_bag, parse_stages
from ctl_data.extract.cache import load_manifest
from ctl_data.pipeline_file import load_pipeline
from ctl_data.versions import FORMATS
from tests.conftest import SimBags

STAGES = parse_stages("traction")


@pytest.fixture(scope="module")
def bag(sim_bags: SimBags) -> Path:
    return sim_bags.get("park", 8, seed=1)  # the one tests/extract uses


def _extracted(bag: Path, out: Path) -> dict[str, Any]:
    res = extract_bag(bag, load_pipeline("sim"), out, STAGES)
    assert res.ran == ["traction"]
    manifest: dict[str, Any] = json.loads((out / "manifest.json").read_text())
    return manifest


def _rewrite(out: Path, manifest: dict[str, Any], version: str | None) -> None:
    m = {k: v for k, v in manifest.items() if k != "format_version"}
    if version is not None:
        m["format_version"] = version
    (out / "manifest.json").write_text(json.dumps(m))


def test_manifest_is_versioned(bag: Path, tmp_path: Path) -> None:
    manifest = _extracted(bag, tmp_path / "ex")
    assert manifest["format_version"] == FORMATS["manifest"].current == "1.0"
    assert load_manifest(tmp_path / "ex") == manifest
    res = extract_bag(bag, load_pipeline("sim"), tmp_path / "ex", STAGES)
    assert res.ran == []
    assert res.cached == ["traction"]


@pytest.mark.parametrize("version", [None, "0.9", "2.0", "banana"])
def test_unversioned_or_other_major_is_no_cache(bag: Path, tmp_path: Path, version: str | None,
                                                caplog: pytest.LogCaptureFixture) -> None:
    out = tmp_path / "ex"
    manifest = _extracted(bag, out)
    _rewrite(out, manifest, version)
    assert load_manifest(out) == {}
    with caplog.at_level(logging.INFO, logger="ctl_data"):
        res = extract_bag(bag, load_pipeline("sim"), out, STAGES)
    assert res.ran == ["traction"]  # recomputed, not reused
    assert res.cached == []
    found = version or "0.0"
    assert (f"{out / 'manifest.json'}: extraction manifest format v{found}, this ctl writes "
            "v1.0: recomputing its products") in caplog.text
    rewritten = json.loads((out / "manifest.json").read_text())
    assert rewritten["format_version"] == "1.0"  # overwritten in this version's format
    assert rewritten["products"]["traction"]["key"] == manifest["products"]["traction"]["key"]


def test_newer_minor_is_read_with_a_warning(bag: Path, tmp_path: Path) -> None:
    out = tmp_path / "ex"
    manifest = _extracted(bag, out)
    _rewrite(out, manifest, "1.3")
    with pytest.warns(UserWarning, match=rf"^{re.escape(str(out / 'manifest.json'))}: "
                      r"extraction manifest format v1\.3 differs from v1\.0 \(minor\)$"):
        res = extract_bag(bag, load_pipeline("sim"), out, STAGES)
    assert res.ran == []  # its products are reused
    assert res.cached == ["traction"]
