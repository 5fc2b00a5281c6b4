"""topics.cmd from any velocity source: Twist, TwistStamped, or an Odometry's twist."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from ctl_data.bags.decode import CMD_TYPES, command_row

T = get_typestore(Stores.ROS2_HUMBLE).types


def _twist(vx: float, vy: float, wz: float) -> object:
    return T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=vx, y=vy, z=0.0),
                                       angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=wz))


def _odometry(yaw: float, vx: float, vy: float, wz: float) -> object:
    stamp = T["builtin_interfaces/msg/Time"](sec=1, nanosec=0)
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=float(np.sin(yaw / 2)),
                                                      w=float(np.cos(yaw / 2))))
    return T["nav_msgs/msg/Odometry"](
        header=T["std_msgs/msg/Header"](stamp=stamp, frame_id="odom"), child_frame_id="",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=_twist(vx, vy, wz),
                                                         covariance=np.zeros(36)))


def test_every_velocity_source() -> None:
    assert set(CMD_TYPES) == {"geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped",
                              "nav_msgs/msg/Odometry"}
    assert command_row(_twist(0.4, 0.0, 0.2), "geometry_msgs/msg/Twist") == (0.4, 0.2)
    stamped = T["geometry_msgs/msg/TwistStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0),
                                        frame_id="base_link"), twist=_twist(0.3, 0.0, -0.1))
    assert command_row(stamped, "geometry_msgs/msg/TwistStamped") == (0.3, -0.1)
    # an odometry heading 120 degrees: body twist as it is; a parent-frame twist rotated
    yaw = 2 * np.pi / 3
    body = command_row(_odometry(yaw, 1.5, 0.0, 0.3), "nav_msgs/msg/Odometry")
    assert body == (1.5, 0.3)
    v, w = command_row(_odometry(yaw, 1.5 * np.cos(yaw), 1.5 * np.sin(yaw), 0.3),
                       "nav_msgs/msg/Odometry", twist_frame="parent")
    assert v == pytest.approx(1.5)
    assert w == 0.3
