"""The transform buffer (ctl_data/tf.py): tf2's semantics on hand-made trees."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from ctl_data.errors import MessageError, TransformError
from ctl_data.frames import transform_matrix
from ctl_data.tf import TransformBuffer, rigid_inverse

TS = get_typestore(Stores.ROS2_HUMBLE)


def _q(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2)))


def _tree() -> TransformBuffer:
    """map -> odom (dynamic, 2 samples) -> base (dynamic, 3 samples) -> arm (static) -> cam."""
    tf = TransformBuffer("bag.mcap")
    tf.add_samples("map", "odom", np.array([0, 2000]), np.array([[0, 0, 0], [2, 0, 0]]),
                   np.array([_q(0), _q(0)]))
    tf.add_samples("odom", "base", np.array([0, 1000, 2000]),
                   np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]]),
                   np.array([_q(0), _q(np.pi / 2), _q(np.pi / 2)]))
    tf.set_static("base", "arm", transform_matrix((0.5, 0, 1), _q(0.0)))
    tf.set_static("/arm", "/cam", transform_matrix((0, 0, 0.2), _q(-np.pi / 2)))
    return tf


def test_chain_of_four_links_composes_and_interpolates() -> None:
    tf = _tree()
    t = 500  # halfway between the first two samples of odom -> base, a quarter along map -> odom
    map_odom = transform_matrix((0.5, 0, 0), _q(0))
    odom_base = transform_matrix((0.5, 0, 0), _q(np.pi / 4))  # lerp + slerp
    base_cam = transform_matrix((0.5, 0, 1), _q(0)) @ transform_matrix((0, 0, 0.2), _q(-np.pi / 2))
    want = map_odom @ odom_base @ base_cam
    np.testing.assert_allclose(tf.lookup("map", "cam", t), want, atol=1e-12)
    # the inverse direction, and between two siblings' descendants through the common ancestor
    np.testing.assert_allclose(tf.lookup("cam", "map", t), np.linalg.inv(want), atol=1e-12)
    np.testing.assert_allclose(tf.lookup("odom", "arm", t), odom_base @ base_cam[:4, :4]
                               @ np.linalg.inv(transform_matrix((0, 0, 0.2), _q(-np.pi / 2))),
                               atol=1e-12)
    assert tf.lookup("cam", "cam", t).tolist() == np.eye(4).tolist()


def test_vectorised_lookup_equals_one_at_a_time() -> None:
    tf = _tree()
    stamps = np.linspace(0, 2000, 101).astype(np.int64)
    many = tf.lookup("map", "cam", stamps)
    assert many.shape == (101, 4, 4)
    for i in (0, 13, 50, 77, 100):
        np.testing.assert_allclose(many[i], tf.lookup("map", "cam", int(stamps[i])), atol=1e-12)
    # exact samples are reproduced; rotations stay orthonormal
    np.testing.assert_allclose(many[-1][:3, 3], (tf.lookup("map", "base", 2000) @
                                                 tf.lookup("base", "cam", 0))[:3, 3])
    r = many[:, :3, :3]
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape),
                               atol=1e-12)
    np.testing.assert_allclose(rigid_inverse(many) @ many, np.broadcast_to(np.eye(4), many.shape),
                               atol=1e-12)


def test_static_chains_hold_at_any_time() -> None:
    tf = _tree()
    a = tf.lookup("base", "cam", -10**18)
    b = tf.lookup("base", "cam", 10**18)
    assert a.tolist() == b.tolist()
    assert tf.span("base", "cam") is None
    assert tf.latest("base", "cam") == float("inf")
    assert tf.span("map", "cam") == (0, 2000)
    assert tf.dynamic_edges("map", "cam") == ["base", "odom"]


def test_outside_the_samples_names_frames_stamp_and_nearest_samples() -> None:
    tf = _tree()
    with pytest.raises(TransformError, match=r"bag\.mcap: no transform from frame 'map' to "
                       r"'cam' at stamp 2500 ns: it is 0\.000 s after the last sample of odom -> "
                       r"base \(/tf, 3 samples 0\.\.2000 ns; nearest before: 2000 ns, after: "
                       r"none\); tf does not extrapolate"):
        tf.lookup("map", "cam", 2500)
    with pytest.raises(TransformError, match=r"at stamp -5 ns: .*before the first sample .*"
                       r"\(2 of 3 stamps are outside\)"):
        tf.lookup("map", "cam", np.array([-5, 10, -1]))
    assert not tf.can_transform("map", "cam", 2001)
    assert tf.can_transform("map", "cam", 2000)


def test_unconnected_frames_name_both_and_the_trees() -> None:
    tf = _tree()
    tf.set_static("world", "gps", np.eye(4))
    with pytest.raises(TransformError, match=r"no transform from frame 'base' to 'gps': they "
                       r"are not connected \(tf has: map -> arm, base, cam, odom; world -> gps\);"
                       r" add it under 'extrinsics\.gps'"):
        tf.lookup("base", "gps")
    assert not tf.can_transform("base", "gps", 0)


def test_two_parents_loops_and_mixed_edges_are_errors() -> None:
    tf = _tree()
    with pytest.raises(TransformError, match=r"frame 'arm' has two parents: 'base' "
                       r"\(tf_static\) and 'odom' \(tf_static\)"):
        tf.set_static("odom", "arm", np.eye(4))
    with pytest.raises(TransformError, match=r"frame 'base' is both static"):
        tf.set_static("odom", "base", np.eye(4))
    with pytest.raises(TransformError, match=r"loop: map -> cam -> arm -> base -> odom -> map"):
        tf.set_static("cam", "map", np.eye(4), override=True)


def test_override_replaces_the_bags_edge() -> None:
    tf = _tree()
    tf.set_static("base", "cam", transform_matrix((0, 0, 3), _q(0)), origin="extrinsics.cam",
                  override=True)
    assert tf.lookup("base", "cam")[2, 3] == 3.0
    # later tf_static copies of that frame no longer change it
    tf.set_static("arm", "cam", np.eye(4))
    assert tf.lookup("base", "cam")[2, 3] == 3.0


def test_an_owned_edge_drops_other_sources_samples() -> None:
    tf = TransformBuffer()
    tf.add_samples("odom", "base", np.array([0]), np.zeros((1, 3)), np.array([_q(0)]))
    tf.own("base", "odometry /odom")
    tf.add_samples("odom", "base", np.array([1, 2]), np.zeros((2, 3)), np.array([_q(0)] * 2))
    assert tf.dropped == {"/tf base": 3}
    assert "base" not in tf.frames
    tf.add_samples("odom", "base", np.array([0, 10]), np.array([[0, 0, 0], [1, 0, 0]]),
                   np.array([_q(0)] * 2), origin="odometry /odom")
    assert tf.lookup("odom", "base", 5)[0, 3] == pytest.approx(0.5)


def test_out_of_order_and_repeated_samples() -> None:
    tf = TransformBuffer()
    tf.add_samples("a", "b", np.array([10, 0, 10, 5]),
                   np.array([[1.0, 0, 0], [0, 0, 0], [9, 9, 9], [0.5, 0, 0]]),
                   np.array([_q(0)] * 4))
    assert tf.lookup("a", "b", np.array([0, 5, 7, 10]))[:, 0, 3].tolist() == pytest.approx(
        [0, 0.5, 0.7, 1.0])
    one = TransformBuffer()
    one.add_samples("a", "b", np.array([7]), np.ones((1, 3)), np.array([_q(0)]))
    assert one.lookup("a", "b", 7)[0, 3] == 1.0
    with pytest.raises(TransformError, match=r"at stamp 8 ns"):
        one.lookup("a", "b", 8)


def _tf_msg(parent: str, child: str, sec: int, q: tuple[float, ...]) -> object:
    m = TS.types
    tr = m["geometry_msgs/msg/TransformStamped"](
        header=m["std_msgs/msg/Header"](stamp=m["builtin_interfaces/msg/Time"](sec=sec, nanosec=0),
                                        frame_id=parent),
        child_frame_id=child,
        transform=m["geometry_msgs/msg/Transform"](
            translation=m["geometry_msgs/msg/Vector3"](x=1.0, y=0.0, z=0.0),
            rotation=m["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))
    return m["tf2_msgs/msg/TFMessage"](transforms=[tr])


def test_messages_and_the_zero_norm_quaternion() -> None:
    tf = TransformBuffer("robot.bag")
    tf.add_message(_tf_msg("/odom", "/base", 1, _q(0)), "/tf", static=False)
    tf.add_message(_tf_msg("base", "laser", 0, (0, 0, 0, 2.0)), "/tf_static", static=True)
    tf.add_message(_tf_msg("odom", "base", 3, _q(0)), "/tf", static=False)
    np.testing.assert_allclose(tf.lookup("odom", "laser", 2 * 10**9)[:3, 3], [2, 0, 0])
    with pytest.raises(MessageError, match=r"robot\.bag: topic /tf: transform odom -> base at "
                       r"stamp 4000000000 ns has a zero-norm quaternion"):
        tf.add_message(_tf_msg("odom", "base", 4, (0, 0, 0, 0)), "/tf", static=False)
    with pytest.raises(MessageError, match=r"topic /tf_static: transform base -> cam at stamp "
                       r"5000000000 ns has a zero-norm"):
        tf.add_message(_tf_msg("base", "cam", 5, (0, 0, 0, 0)), "/tf_static", static=True)


def test_tf_topics_beside_tf_static() -> None:
    from types import SimpleNamespace

    from ctl_data.errors import TopicError
    from ctl_data.tf import tf_topics

    tf2 = SimpleNamespace(msgtype="tf2_msgs/msg/TFMessage")
    ros1 = SimpleNamespace(msgtype="tf/msg/tfMessage")
    assert tf_topics("/tf_static", {"/tf_static": tf2, "/tf": ros1}) == ("/tf_static", "/tf")
    assert tf_topics("/r1/tf_static", {"/r1/tf": tf2}) == (None, "/r1/tf")
    assert tf_topics("/tf_static", {}) == (None, None)
    assert tf_topics(None, {"/tf": tf2}) == (None, None)  # null: no tree at all
    with pytest.raises(TopicError, match=r"b\.bag: topic /tf \(/tf_static without _static\) has "
                       r"type std_msgs/msg/String"):
        tf_topics("/tf_static", {"/tf": SimpleNamespace(msgtype="std_msgs/msg/String")}, "b.bag")


def test_forgotten_samples_leave_later_lookups_unchanged() -> None:
    full, kept = TransformBuffer("bag.mcap"), TransformBuffer("bag.mcap")
    ns = np.arange(0, 10_000, 10)
    t = np.c_[np.arange(len(ns)) * 0.01, np.zeros(len(ns)), np.zeros(len(ns))]
    q = np.array([_q(0.001 * i) for i in range(len(ns))])
    for tf in (full, kept):
        tf.add_samples("odom", "base", ns, t, q)
        tf.set_static("base", "cam", transform_matrix((0.5, 0, 1), _q(0.3)))
        tf.add_samples("odom", "late", np.array([5, 3]), np.zeros((2, 3)),
                       np.array([_q(0), _q(0)]))  # out of order: kept whole
    kept.forget_before(7_005, least=16)
    at = np.array([7_000, 7_005, 8_123, 9_990])
    np.testing.assert_array_equal(kept.lookup("odom", "cam", at), full.lookup("odom", "cam", at))
    # before what is kept: refused, naming the first kept and every sample the edge had
    with pytest.raises(TransformError, match=r"at stamp 6000 ns: it is 0\.000 s before the "
                       r"first kept sample of odom -> base \(/tf, 1000 samples 0\.\.9990 ns"):
        kept.lookup("odom", "cam", 6_000)
    with pytest.raises(TransformError, match=r"before the first sample of odom -> base"):
        kept.lookup("odom", "cam", -5)
    np.testing.assert_array_equal(kept.lookup("odom", "late", 4), full.lookup("odom", "late", 4))
    kept.forget_before(7_010, least=16)  # fewer than `least` more: nothing changes
    np.testing.assert_array_equal(kept.lookup("odom", "cam", 7_000),
                                  full.lookup("odom", "cam", 7_000))
