"""A long bag's pass holds a bounded window of poses (issue 30): the pose track and the tree's
dynamic samples forget what no cloud or snapshot can still ask for, which changes no output; a
cloud logged after its poses were forgotten is counted as late, not placed with a wrong pose."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from ctl_data.extract import bag_pass as bp
from ctl_data.extract import extract_bag
from ctl_data.frames import PoseTrack
from ctl_data.pipeline_file import load_pipeline
from tests.conftest import SimBags
from tests.extract.test_time_gaps import rewrite

NS = 1_000_000_000
GEO = ["topics.image=null", "contacts.layers=[geo_trav]"]
STAGES = ["traction", "elevation", "snapshots"]
CLOUD = "/camera/depth/color/points"


@pytest.fixture(scope="module")
def bag(sim_bags: SimBags) -> Path:
    return sim_bags.get("park", 8, seed=1)


def _values(path: Path) -> dict[str, bytes]:
    t = pq.read_table(path)
    out = {}
    for c in t.column_names:
        col = t.column(c).combine_chunks()
        if str(col.type).startswith("list"):
            col = col.flatten()
        out[c] = col.to_numpy(zero_copy_only=False).tobytes()
    return out


def _short_window(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Keep 1 s of poses and forget every 16: an 8 s bag forgets most of its track."""
    monkeypatch.setattr(bp, "KEEP_POSES_NS", NS)
    monkeypatch.setattr(bp, "FORGET_EVERY", 16)
    dropped: list[int] = []
    forget = PoseTrack.forget_before

    def spy(self: PoseTrack, ns: int, least: int = 4096) -> None:
        n = len(self)
        forget(self, ns, least)
        dropped.append(n - len(self))

    monkeypatch.setattr(PoseTrack, "forget_before", spy)
    return dropped


def test_forgetting_poses_changes_no_output(bag: Path, tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = load_pipeline("sim", GEO)
    ref = extract_bag(bag, cfg, tmp_path / "ref", STAGES)
    dropped = _short_window(monkeypatch)
    res = extract_bag(bag, cfg, tmp_path / "short", STAGES)
    assert sum(dropped) > 300  # of the 8 s x 50 Hz poses, most were let go during the pass
    for f in ("states.parquet", "gridmaps.parquet"):
        assert _values(ref.out_dir / f) == _values(res.out_dir / f)
    a, b = (r.manifest["products"]["gridmaps"]["stats"] for r in (ref, res))
    assert a == b
    assert a["clouds_late"] == 0


def test_a_cloud_logged_after_its_poses_were_forgotten_is_counted_late(
        bag: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def late(topic: str, i: int, log_ns: int, msg: object) -> tuple[int, object]:
        # one cloud reaches the bag 3 s after its stamp (its header is unchanged)
        return (log_ns + 3 * NS, msg) if topic == CLOUD and i == 40 else (log_ns, msg)

    late_bag = rewrite(bag, tmp_path / "late.mcap", late)
    cfg = load_pipeline("sim", GEO)
    full = extract_bag(late_bag, cfg, tmp_path / "full", STAGES)
    stats = full.manifest["products"]["gridmaps"]["stats"]
    assert stats["clouds_late"] == 0  # 3 s is inside the default window (KEEP_POSES_NS)
    _short_window(monkeypatch)
    short = extract_bag(late_bag, cfg, tmp_path / "short", STAGES)
    s = short.manifest["products"]["gridmaps"]["stats"]
    assert s["clouds_late"] == 1
    assert s["clouds"] == stats["clouds"]  # read, then counted instead of fused
    assert np.isfinite(pq.read_table(short.out_dir / "gridmaps.parquet").column("stamp")
                       .to_numpy()).all()
