"""Clock domains: header stamps on a robot's boot clock against the recorder's receive times
(ctl_data/bags/clocks.py), the rule on arrays and end to end on a generated bag."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from ctl_data.bags import clocks as clk
from ctl_data.errors import StageError
from ctl_data.extract import extract_bag
from ctl_data.pipeline_file import load_pipeline
from tests.conftest import SimBags
from tests.extract.test_time_gaps import rewrite

NS = 1_000_000_000
WALL = 1_694_476_221 * NS  # the recorder's wall clock
BOOT = 4 * NS  # the robot's boot clock at the first message


def test_offsets_are_measured_and_only_other_clocks_are_moved() -> None:
    log = WALL + np.arange(50, dtype=np.int64) * NS // 10
    jitter = np.random.default_rng(0).integers(0, 20_000_000, 50)
    boot = clk.topic_clock("/odom", log - WALL + BOOT - jitter, log)
    same = clk.topic_clock("/imu", log - jitter, log)
    none = clk.topic_clock("/cmd_vel", np.zeros(50, np.int64), log)
    unsteady = clk.topic_clock("/gps", log - WALL + np.arange(50) * NS, log)
    placed = clk.place([boot, same, none, unsteady])
    assert placed["/odom"].placed == "shifted"
    assert abs(placed["/odom"].shift_ns - (BOOT - WALL)) < 20_000_000
    assert placed["/imu"].placed == "header"
    assert placed["/gps"].placed == "receive"
    assert clk.placed_ns(placed["/odom"], int(log[3] - WALL + BOOT), int(log[3])) == \
        pytest.approx(log[3], abs=20_000_000)
    assert clk.placed_ns(placed["/cmd_vel"], 0, 123) == 123
    line = clk.summary(placed)
    assert line is not None
    assert line.startswith("/odom: header stamps 1694476217.0")
    assert "behind the receive times" in line
    assert "/gps: header stamps on another clock" in line
    assert "headers kept: /imu" in line
    # topics.clock=header keeps them all; receive puts every topic on the receive times
    assert all(c.placed == "header" for c in clk.place([boot, same], "header").values())
    assert {c.placed for c in clk.place([boot, same], "receive").values()} == {"receive"}


def test_two_topics_of_one_boot_clock_share_its_offset() -> None:
    log = WALL + np.arange(20, dtype=np.int64) * NS
    a = clk.topic_clock("/odom", log - WALL + BOOT, log)
    b = clk.topic_clock("/tf", log - WALL + BOOT - 30_000_000, log)  # 30 ms later on arrival
    placed = clk.place([a, b])
    assert placed["/odom"].shift_ns == placed["/tf"].shift_ns  # their relative timing is kept


@pytest.fixture(scope="module")
def boot_bag(sim_bags: SimBags, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A simulated bag and its copy whose odometry headers run on a boot clock (seconds since
    the robot started) while the commands (a Twist, no header) keep the receive times."""
    bag = sim_bags.get("park", 8, seed=1)  # the bag of test_extract.py: made once
    first: list[int] = []

    def boot(topic: str, i: int, log_ns: int, msg: object) -> tuple[int, object]:
        if not first:
            first.append(log_ns)
        if topic == "/odom":
            header = msg.header  # type: ignore[attr-defined]
            ns = header.stamp.sec * NS + header.stamp.nanosec - first[0] + BOOT
            stamp = dataclasses.replace(header.stamp, sec=ns // NS, nanosec=ns % NS)
            msg = dataclasses.replace(msg, header=dataclasses.replace(header, stamp=stamp))
        return log_ns, msg

    return bag, rewrite(bag, tmp_path_factory.mktemp("clock") / "boot.mcap", boot)


def test_a_boot_clock_odometry_is_put_on_the_receive_clock(boot_bag: tuple[Path, Path],
                                                           tmp_path: Path) -> None:
    plain, boot = boot_bag
    cfg = load_pipeline("sim")
    a = extract_bag(plain, cfg, tmp_path / "plain", ["traction"])
    b = extract_bag(boot, cfg, tmp_path / "boot", ["traction"])
    sa = pq.read_table(a.out_dir / "states.parquet").to_pandas()
    sb = pq.read_table(b.out_dir / "states.parquet").to_pandas()
    assert len(sa) == len(sb)
    np.testing.assert_allclose(sb.xi_x, sa.xi_x, atol=1e-6)
    assert np.abs(sb.stamp - sa.stamp).max() < 5_000_000  # the measured offset, to ms
    clocks = json.loads((b.out_dir / "manifest.json").read_text())["products"]["traction"][
        "clocks"]
    assert clocks["topics"]["/odom"]["placed"] == "shifted"
    assert clocks["topics"]["/cmd_vel"]["placed"] == "receive (no header)"
    assert clocks["line"].startswith("/odom: header stamps")
    plain_clocks = a.manifest["products"]["traction"]["clocks"]
    assert plain_clocks["line"] is None  # headers agree: kept
    assert plain_clocks["topics"]["/odom"]["placed"] == "header"


def test_topics_clock_header_keeps_the_boot_clock_and_is_refused(
        boot_bag: tuple[Path, Path], tmp_path: Path) -> None:
    cfg = load_pipeline("sim", ["topics.clock=header"])
    with pytest.raises(StageError, match=r"commands never arrive while the robot is recorded: "
                       r"none of the \d+ messages on /cmd_vel .*odometry 4\d{9}\.\."):
        extract_bag(boot_bag[1], cfg, tmp_path / "x", ["traction"])
