"""Time is bounded by the data, not by the span of its stamps: a real odometry gap stops the
snapshot clock (no snapshots, no duplicated samples inside it), one wrong stamp far ahead is
refused at once, naming the topic and the stamp."""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from ctl_data.bags.writer import McapBagWriter
from ctl_data.cli import data_app
from tests.conftest import SimBags

NS = 1_000_000_000
GEOMETRY = "traction,elevation,snapshots,contacts"
GEO_ONLY = "contacts.layers=[geo_trav]"
runner = CliRunner()
Edit = Callable[[str, int, int, object], tuple[int, object]]


@pytest.fixture(scope="module")
def bag(sim_bags: SimBags) -> Path:
    return sim_bags.get("park", 8, seed=1)  # the bag of test_extract.py: made once


def rewrite(bag: Path, out: Path, edit: Edit) -> Path:
    """``bag`` with each message passed through ``edit(topic, index on its topic, log_ns,
    msg) -> (log_ns, msg)``; messages with a header keep it in step by the caller."""
    from mcap.reader import make_reader

    with open(bag, "rb") as fh, McapBagWriter(out, compression="none") as w:
        seen: dict[str, int] = {}
        for schema, channel, m in make_reader(fh).iter_messages(log_time_order=True):
            assert schema is not None
            w.add_topic(channel.topic, schema.name,
                        latched="offered_qos_profiles" in channel.metadata)
            msg = w.typestore.deserialize_cdr(m.data, schema.name)
            i = seen.get(channel.topic, 0)
            seen[channel.topic] = i + 1
            log_ns, msg = edit(channel.topic, i, int(m.log_time), msg)
            w.write(channel.topic, log_ns, msg)
    return out


def shift_stamp(msg: object, seconds: int) -> object:
    header = getattr(msg, "header", None)
    if header is None:
        return msg
    stamp = dataclasses.replace(header.stamp, sec=header.stamp.sec + seconds)
    return dataclasses.replace(msg, header=dataclasses.replace(header, stamp=stamp))


def extract(bag: Path, out: Path, *extra: str) -> object:
    return runner.invoke(data_app, ["extract", str(bag), "--out", str(out), "--stages", GEOMETRY,
                                    "-q", "--set", GEO_ONLY, *extra])


def test_real_gap_gives_the_snapshots_of_the_data(bag: Path, tmp_path: Path) -> None:
    """Everything after 4 s shifted 1 h later: about the snapshots and samples of the bag
    without the gap, none inside it, each (state, snapshot) pair once."""
    first_ns: list[int] = []

    def gap(topic: str, i: int, log_ns: int, msg: object) -> tuple[int, object]:
        first_ns.append(log_ns) if not first_ns else None
        if topic != "/tf_static" and log_ns - first_ns[0] > 4 * NS:
            return log_ns + 3600 * NS, shift_stamp(msg, 3600)
        return log_ns, msg

    gapped = rewrite(bag, tmp_path / "gapped.mcap", gap)
    r0 = extract(bag, tmp_path / "plain")
    r1 = extract(gapped, tmp_path / "gap")
    assert r0.exit_code == 0, r0.output
    assert r1.exit_code == 0, r1.output
    snaps0 = pq.read_table(tmp_path / "plain" / "gridmaps.parquet").column("stamp").to_numpy()
    snaps1 = pq.read_table(tmp_path / "gap" / "gridmaps.parquet").column("stamp").to_numpy()
    # the clock restarts after the gap: at most one snapshot period lost on each side
    assert len(snaps0) - 2 <= len(snaps1) <= len(snaps0)
    t_gap = first_ns[0] + 4 * NS
    inside = (snaps1 > t_gap + NS) & (snaps1 < t_gap + 3600 * NS)
    assert not inside.any(), snaps1[inside]
    s0 = pq.read_table(tmp_path / "plain" / "samples.parquet")
    s1 = pq.read_table(tmp_path / "gap" / "samples.parquet")
    assert s1.num_rows <= s0.num_rows
    pairs = list(zip(s1.column("stamp").to_pylist(), s1.column("snapshot_stamp").to_pylist(),
                     strict=True))
    assert len(set(pairs)) == len(pairs)
    assert not np.isin(s1.column("snapshot_stamp").to_numpy(), snaps1[inside]).any()
    states = pq.read_table(tmp_path / "gap" / "states.parquet")
    assert set(states.column("segment").to_pylist()) == {0, 1}
    m = json.loads((tmp_path / "gap" / "manifest.json").read_text())
    assert m["products"]["gridmaps"]["stats"]["odom_gaps"] == 1


@pytest.mark.parametrize("ahead_s", [10 * 365 * 86400, 86400])
def test_one_stamp_far_ahead_is_refused_at_once(bag: Path, tmp_path: Path, ahead_s: int) -> None:
    """The 20th odometry header stamp 10 years (or a day) ahead: the next one goes back by as
    much, a clock reset: one error line naming the topic, the stamp and the bound."""

    def bad(topic: str, i: int, log_ns: int, msg: object) -> tuple[int, object]:
        return log_ns, shift_stamp(msg, ahead_s) if topic == "/odom" and i == 20 else msg

    broken = rewrite(bag, tmp_path / "ahead.mcap", bad)
    r = extract(broken, tmp_path / "out")
    assert r.exit_code == 1
    assert r.output.count("\n") == 1, r.output
    found = re.search(r"ahead\.mcap: topic /odom \(topics\.odom\): time goes backwards by "
                      r"(\d+\.\d{3}) s at stamp \d+ ns", r.output)
    assert found, r.output
    assert abs(float(found.group(1)) - ahead_s) < 1
    assert "snapshots.max_gap=1 s" in r.output
    assert not (tmp_path / "out" / "gridmaps.parquet").exists()
    # traction alone (no maps) refuses it by its own bound
    r = runner.invoke(data_app, ["extract", str(broken), "--out", str(tmp_path / "t"),
                                 "--stages", "traction", "-q"])
    assert r.exit_code == 1
    assert "topics.odom /odom: time goes backwards" in r.output
    assert "traction.max_gap=1 s" in r.output
