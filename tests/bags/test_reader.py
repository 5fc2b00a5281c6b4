from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from ctl_data.bags import bag_info, open_bag
from ctl_data.bags import decode as dec
from ctl_data.cli import data_app
from ctl_data.errors import BagError, TopicError

runner = CliRunner()


def test_info_on_real_ros1_bz2_bag(husky_bag: Path) -> None:
    info = bag_info(husky_bag)
    assert info.storage == "rosbag1"
    topics = {t.name: t for t in info.topics}
    odom = topics["/husky_velocity_controller/odom"]
    assert odom.msgtype == "nav_msgs/msg/Odometry"
    assert odom.count == 3952
    assert topics["/imu/data"].count == 11865
    assert 394 < info.duration_s < 396
    assert 9.5 < odom.rate_hz < 10.5


def test_real_bag_messages_decode_in_time_order(husky_bag: Path) -> None:
    with open_bag(husky_bag) as bag:
        last = 0
        n = 0
        for _, _, log_ns, msg in bag.messages(["/husky_velocity_controller/odom"]):
            row = dec.odometry_row(msg)
            assert len(row) == 6
            assert log_ns >= last
            last = log_ns
            n += 1
        assert n == 3952


def test_require_names_missing_topic_and_set_key(husky_bag: Path) -> None:
    with open_bag(husky_bag) as bag:
        with pytest.raises(TopicError, match=r"topics\.cmd '/cmd_vel' is not in the bag.*"
                           r"/imu/data.*--set topics\.cmd="):
            bag.require("/cmd_vel", "topics.cmd", dec.TWIST_TYPES)
        with pytest.raises(TopicError, match=r"/imu/data \(topics\.odom\) has type "
                           r"sensor_msgs/msg/Imu"):
            bag.require("/imu/data", "topics.odom", dec.ODOM_TYPES)


def test_cli_info_real_bag(husky_bag: Path) -> None:
    r = runner.invoke(data_app, ["info", str(husky_bag)])
    assert r.exit_code == 0, r.output
    assert "rosbag1" in r.output
    assert "/husky_velocity_controller/odom" in r.output


@pytest.mark.parametrize(
    ("name", "content", "pattern"),
    [
        ("garbage.mcap", b"\x00not a bag at all" * 50, r"garbage\.mcap: cannot read bag"),
        ("garbage.bag", b"#ROSBAG V2.0\n" + b"\x07" * 200, r"garbage\.bag: cannot read bag"),
        ("notes.txt", b"hello", r"notes\.txt: unknown bag format"),
    ],
)
def test_info_bad_files_one_line(tmp_path: Path, name: str, content: bytes, pattern: str) -> None:
    p = tmp_path / name
    p.write_bytes(content)
    with pytest.raises(BagError, match=pattern):
        bag_info(p)
    r = runner.invoke(data_app, ["info", str(p)])
    assert r.exit_code == 1
    assert r.output.strip().startswith("error: ")
    assert len(r.output.strip().splitlines()) == 1


def test_info_truncated_real_bag(tmp_path: Path, husky_bag: Path) -> None:
    p = tmp_path / "trunc.bag"
    p.write_bytes(husky_bag.read_bytes()[:200_000])
    r = runner.invoke(data_app, ["info", str(p)])
    assert r.exit_code == 1
    assert "trunc.bag" in r.output
    assert "cannot read bag" in r.output


def test_info_missing_path(tmp_path: Path) -> None:
    r = runner.invoke(data_app, ["info", str(tmp_path / "nope.mcap")])
    assert r.exit_code == 1
    assert "nope.mcap: no such file or folder" in r.output
