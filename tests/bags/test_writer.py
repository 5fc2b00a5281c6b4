"""The bare-MCAP writer: real ROS 2 messages that rosbags and the mcap library both read."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from mcap.reader import make_reader

from ctl_data.bags import open_bag
from ctl_data.bags.writer import McapBagWriter, partial_path
from ctl_data.errors import BagError


def _write(path, n=5, overwrite=False):
    with McapBagWriter(path, overwrite=overwrite) as bag:
        t = bag.types
        bag.add_topic("/cmd_vel", "geometry_msgs/msg/Twist")
        bag.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latched=True)
        bag.write("/tf_static", 1_000, t["tf2_msgs/msg/TFMessage"](transforms=[]))
        for i in range(n):
            v = t["geometry_msgs/msg/Vector3"](x=0.1 * i, y=0.0, z=0.0)
            w = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=-0.2)
            bag.write("/cmd_vel", 1_000 + i * 100_000_000,
                      t["geometry_msgs/msg/Twist"](linear=v, angular=w))
    return path


def test_reads_back_with_rosbags_and_mcap(tmp_path):
    p = _write(tmp_path / "a.mcap")
    with open_bag(p) as bag:
        assert bag.topics["/cmd_vel"].count == 5
        assert bag.topics["/cmd_vel"].msgtype == "geometry_msgs/msg/Twist"
        vs = [m.linear.x for _, _, _, m in bag.messages(["/cmd_vel"])]
    assert np.allclose(vs, [0.0, 0.1, 0.2, 0.3, 0.4])
    with open(p, "rb") as fh:
        reader = make_reader(fh)
        schemas = {s.name: s for s in reader.get_summary().schemas.values()}
        assert schemas["geometry_msgs/msg/Twist"].encoding == "ros2msg"
        assert b"Vector3 linear" in schemas["geometry_msgs/msg/Twist"].data
        stamps = [m.log_time for _, c, m in reader.iter_messages(topics=["/cmd_vel"])]
    assert stamps == sorted(stamps)
    assert len(stamps) == 5


def test_refuses_overwrite_and_replaces_when_asked(tmp_path):
    p = _write(tmp_path / "a.mcap")
    before = p.read_bytes()
    with pytest.raises(BagError, match="already exists"):
        McapBagWriter(p)
    assert p.read_bytes() == before
    _write(p, n=2, overwrite=True)
    with open_bag(p) as bag:
        assert bag.topics["/cmd_vel"].count == 2


def test_failure_leaves_no_bag(tmp_path):
    p = tmp_path / "b.mcap"
    with pytest.raises(RuntimeError, match="boom"), McapBagWriter(p) as bag:  # noqa: PT012 (fails inside)
        bag.add_topic("/cmd_vel", "geometry_msgs/msg/Twist")
        raise RuntimeError("boom")
    assert not p.exists()
    assert not partial_path(p).exists()


def test_errors_name_the_problem(tmp_path):
    with pytest.raises(BagError, match=r"must end in \.mcap"):
        McapBagWriter(tmp_path / "c.bag")
    with pytest.raises(BagError, match="unknown ROS 2 Humble message type"), McapBagWriter(
        tmp_path / "d.mcap"
    ) as bag:
        bag.add_topic("/x", "nope_msgs/msg/Nope")
    with pytest.raises(BagError, match="was not registered"), McapBagWriter(
        tmp_path / "e.mcap"
    ) as bag:
        bag.write("/x", 0, None)


def test_same_messages_same_bytes(tmp_path):
    a = _write(tmp_path / "a.mcap").read_bytes()
    b = _write(tmp_path / "b.mcap").read_bytes()
    assert hashlib.sha256(a).hexdigest() == hashlib.sha256(b).hexdigest()
