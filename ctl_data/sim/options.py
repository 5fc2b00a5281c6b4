"""What a simulated recording depends on besides env, duration and seed: the simulator's options,
the topic and frame names it writes, and the checks and pipeline mapping the CLI applies to them.

Apart from :mod:`ctl_data.sim.recording` so that the frame rendering
(:mod:`ctl_data.sim.parallel`), its worker processes and the navigation loop read the options
without the recorder.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ctl_data.config import PipelineConfig
from ctl_data.errors import ConfigError
from ctl_data.sim.camera import CameraSpec
from ctl_data.sim.robot import RobotModel

MAX_DURATION_S = 3600.0


@dataclass(frozen=True)
class SimOptions:
    """Everything a recording depends on besides env, duration and seed."""

    camera: CameraSpec = field(default_factory=CameraSpec)
    robot: RobotModel = field(default_factory=RobotModel)
    physics_hz: float = 50.0
    camera_every: int = 5  # physics steps per camera frame (10 Hz)
    cmd_every: int = 5  # physics steps per command (10 Hz)
    odom_pos_std: float = 0.005  # m
    odom_yaw_std: float = 0.002  # rad
    odom_vel_std: float = 0.01  # m/s
    odom_rate_std: float = 0.005  # rad/s
    world_size_m: float = 64.0
    workers: int = 0  # render processes; 0: min(2, cores)
    compression: str = "lz4"  # clouds barely compress; lz4 costs ~nothing to write or read


@dataclass(frozen=True)
class Topics:
    """The topic and frame names a recording writes (a pipeline's ``topics`` and ``frames``)."""

    odom: str = "/odom"
    cmd: str = "/cmd_vel"
    image: str = "/camera/color/image_raw/compressed"
    camera_info: str = "/camera/color/camera_info"
    cloud: str = "/camera/depth/color/points"
    tf_static: str = "/tf_static"
    traction: str = "/sim/traction"
    pose: str = "/sim/pose"
    terrain: str = "/sim/terrain"
    odom_frame: str = "odom"
    base_frame: str = "base_link"


def parse_duration(value: str | float) -> float:
    """A positive, finite number of seconds (``--duration``).

    Args:
        value: the duration as given (a string from the command line, or a number).

    Raises:
        ConfigError: ``value`` is not a number, not positive and finite, or over
            :data:`MAX_DURATION_S`.
    """
    try:
        d = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"--duration {value!r}: not a number of seconds") from None
    if not math.isfinite(d) or d <= 0:
        raise ConfigError(f"--duration {value!r}: must be a positive number of seconds")
    if d > MAX_DURATION_S:
        raise ConfigError(f"--duration {value!r}: at most {MAX_DURATION_S:.0f} s per bag")
    return d


def options_from_pipeline(cfg: PipelineConfig, base: SimOptions | None = None) -> tuple[
        SimOptions, Topics]:
    """Robot geometry/limits and topic/frame names from a pipeline config.

    Args:
        cfg: the pipeline whose ``robot`` (wheel offsets, velocity limits), ``topics`` and
            ``frames`` the recording takes; topics it leaves empty keep :class:`Topics`'
            defaults.
        base: the other options (default :class:`SimOptions`); its robot's actuator lags and
            accelerations are kept.

    Returns:
        The options and the topic names to record with.
    """
    base = base or SimOptions()
    r = cfg.robot
    robot = RobotModel(
        wheel_offsets=tuple(tuple(w) for w in r.wheel_offsets),  # type: ignore[misc]
        v_limits=tuple(r.v_limits), w_limits=tuple(r.w_limits),  # type: ignore[arg-type]
        tau_v=base.robot.tau_v, tau_w=base.robot.tau_w, accel=base.robot.accel,
        ang_accel=base.robot.ang_accel,
    )
    t, d = cfg.topics, Topics()
    topics = Topics(odom=t.odom, cmd=t.cmd, image=t.image or d.image,
                    camera_info=t.camera_info or d.camera_info, cloud=t.cloud or d.cloud,
                    tf_static=t.tf_static or d.tf_static, odom_frame=cfg.frames.odom,
                    base_frame=cfg.frames.base)
    return SimOptions(**{**base.__dict__, "robot": robot}), topics
