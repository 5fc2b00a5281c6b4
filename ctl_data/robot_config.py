"""The robot and where its data lies in a bag: the pipeline sections ``robot``, ``frames``,
``topics``, ``odometry`` and the ``Transform`` of an extrinsic.

They are parts of :class:`ctl_data.config.PipelineConfig` (and importable from there); this
module holds them apart from the stages' sections.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from ctl_data.overrides import ConfigSection


class RobotConfig(ConfigSection):
    """Geometry and limits of the robot."""

    wheel_offsets: list[tuple[float, float]] = Field(
        default=[(0.15, 0.20), (0.15, -0.20), (-0.15, 0.20), (-0.15, -0.20)],
        description="Wheel contact points (x forward, y left) in the base frame, metres, each "
        "within 10 m of the base (farther is a unit mistake); order front-left, front-right, "
        "rear-left, rear-right.",
    )
    v_limits: tuple[float, float] = Field(
        (0.0, 1.0), description="Forward speed limits, m/s, within +-50 (a ground robot).")
    w_limits: tuple[float, float] = Field(
        (-0.5, 0.5), description="Yaw-rate limits, rad/s, within +-50.")
    height: float = Field(0.5, gt=0, le=20, description="Robot height above ground, m "
                          "(height band), at most 20.")

    @field_validator("wheel_offsets")
    @classmethod
    def _four_wheels(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        if len(v) != 4:
            raise ValueError(f"expected 4 wheel offsets (FL, FR, RL, RR), got {len(v)}")
        if any(abs(c) > 10 for w in v for c in w):
            raise ValueError(f"wheel offsets must be within 10 m of the base, got {v}")
        return v

    @field_validator("v_limits", "w_limits")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if v[0] >= v[1]:
            raise ValueError(f"limits must be (low, high) with low < high, got {v}")
        if max(abs(v[0]), abs(v[1])) > 50:
            raise ValueError(f"limits must be within +-50, got {v}")
        return v


class FramesConfig(ConfigSection):
    """Names of the coordinate frames."""

    odom: str = Field("odom", description="Fixed frame the odometry pose is expressed in, where "
                      "the odometry messages leave header.frame_id empty.")
    base: str = Field("base_link", description="Robot body frame, where the odometry messages "
                      "leave child_frame_id empty; the parent of the extrinsics.")


class TopicsConfig(ConfigSection):
    """Where each input lives in the bag. ``null`` means the robot has no such sensor."""

    odom: str = Field("/odom", description="nav_msgs/Odometry.")
    cmd: str = Field(
        "/cmd_vel", description="geometry_msgs/Twist or TwistStamped commands, or a "
        "nav_msgs/Odometry taken as the nominal motion (e.g. wheel odometry, with a visual "
        "odometry as topics.odom).")
    image: str | None = Field(None, description="sensor_msgs/CompressedImage or Image (RGB).")
    camera_info: str | None = Field(None, description="sensor_msgs/CameraInfo of the image.")
    cloud: str | None = Field(None, description="sensor_msgs/PointCloud2 (x, y, z[, rgb]).")
    tf_static: str | None = Field(
        "/tf_static", description="tf2_msgs/TFMessage, static; the dynamic tree is read from the "
        "topic beside it without '_static' (/tf, /ns/tf) where the bag has it. null: no tree.")
    imu: str | None = Field(
        None, description="sensor_msgs/Imu: its gyro's yaw rate is the measured turn rate where "
        "traction.measured_motion=imu (the axis: traction.imu_yaw_axis).")
    gps: str | None = Field(
        None, description="sensor_msgs/NavSatFix: the ground speed of its fixes is the measured "
        "forward speed where traction.measured_motion=imu (null: xi_x is not observed there).")
    clock: Literal["auto", "header", "receive"] = Field(
        "auto", description="Which time each message is placed at: header (its header stamp), "
        "receive (the bag's receive time) or auto: the header stamp, corrected by the measured "
        "offset on a topic whose header clock is far from the receive clock (a robot's boot "
        "clock against the recorder's wall clock; ctl_data/bags/clocks.py).")


class Transform(ConfigSection):
    """A rigid transform parent -> child: translation (m) and quaternion (x, y, z, w)."""

    translation: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="m, each within +-10000.")
    rotation: tuple[float, float, float, float] = Field(
        (0.0, 0.0, 0.0, 1.0), description="Quaternion (x, y, z, w), any non-zero norm (it is "
        "normalised).")

    @field_validator("translation")
    @classmethod
    def _near(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if max(abs(c) for c in v) > 10_000:
            raise ValueError(f"translation must be within +-10000 m, got {v}")
        return v

    @field_validator("rotation")
    @classmethod
    def _rotation(cls, v: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        norm = sum(c * c for c in v) ** 0.5
        if not 1e-6 < norm < 1e6:
            raise ValueError(f"rotation must be a quaternion (x, y, z, w) of non-zero norm, "
                             f"got {v}")
        return v


class OdometryConfig(ConfigSection):
    """How to read the odometry."""

    twist_frame: Literal["body", "parent"] = Field(
        "body", description="Frame of nav_msgs/Odometry twist: body (REP 105) or parent."
    )
    cmd_twist_frame: Literal["body", "parent"] = Field(
        "body", description="Frame of the twist of topics.cmd where it is a nav_msgs/Odometry "
        "(e.g. wheel odometry as the nominal motion): body (REP 105) or parent."
    )
