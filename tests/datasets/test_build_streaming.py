"""build-dataset writes one environment at a time (issue 30): each environment's parts and card
entry depend on its own bags only."""

from __future__ import annotations

from pathlib import Path

import pytest

from ctl_data.config import PipelineConfig
from ctl_data.datasets import build_dataset
from tests.datasets.test_build import make_folder


@pytest.mark.parametrize("split", ["block", "bag"])
def test_each_environment_written_alone_is_the_same_bytes(tmp_path, split):
    """Issue 30: build-dataset splits and writes one environment at a time (memory holds one
    environment's rows); that is sound because an environment's parts and card entry depend on
    its own bags only: a dataset of three environments has, byte for byte, the parts each
    environment gets in a dataset of its own (same name), and the same card entries."""
    ex = tmp_path / "extracted"
    envs = {f"d{e}": [make_folder(ex, f"b{e}{k}", seconds=20.0, t0=100.0 + 500 * k)
                      for k in range(3)] for e in range(1, 4)}
    cfg = PipelineConfig()
    cfg.dataset.split = split
    whole = build_dataset(tmp_path / "all" / "ds", envs, cfg)
    for env, fs in envs.items():
        alone = build_dataset(tmp_path / env / "ds", {env: fs}, cfg)
        assert alone["envs"][env] == whole["envs"][env]
        for s in ("train", "val", "test"):
            part = Path(f"env={env}") / f"split={s}" / "part-0.parquet"
            assert (tmp_path / env / "ds" / part).read_bytes() == \
                (tmp_path / "all" / "ds" / part).read_bytes(), part
