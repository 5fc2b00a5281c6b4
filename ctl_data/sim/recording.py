"""Run one simulated drive and record it as a bare MCAP bag plus a ``<bag>.truth.npz`` sidecar.

Topics (names from the pipeline's ``topics`` section; rates at the defaults):

==================================== ================================ ======= ===================
topic                                type                             rate    frame
==================================== ================================ ======= ===================
/odom                                nav_msgs/Odometry                50 Hz   odom -> base_link
/cmd_vel                             geometry_msgs/Twist              10 Hz   -
/camera/color/image_raw/compressed   sensor_msgs/CompressedImage      10 Hz   camera optical
/camera/color/camera_info            sensor_msgs/CameraInfo           10 Hz   camera optical
/camera/depth/color/points           sensor_msgs/PointCloud2          10 Hz   camera optical
/tf_static                           tf2_msgs/TFMessage               once    base_link -> camera
/sim/traction                        geometry_msgs/Vector3Stamped     50 Hz   base_link
/sim/pose                            geometry_msgs/PoseStamped        50 Hz   odom
/sim/terrain                         std_msgs/String                  10 Hz   -
==================================== ================================ ======= ===================

Every header stamp is sim time from :data:`EPOCH_NS`; log time = header stamp.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ctl_data.bags.writer import McapBagWriter, check_output
from ctl_data.config import PipelineConfig
from ctl_data.errors import BagError, ConfigError
from ctl_data.sim.camera import CameraSpec, Frame, Renderer, encode_jpeg, pose_matrix
from ctl_data.sim.environments import ENVIRONMENTS, build_world, check_env
from ctl_data.sim.messages import MessageFactory
from ctl_data.sim.robot import RobotModel, Trajectory, simulate_motion
from ctl_data.sim.terrain import CLASS_NAMES
from ctl_data.sim.world import World

if TYPE_CHECKING:
    from ctl_data.executor import ExecutorSpec

EPOCH_NS = 1_700_000_000_000_000_000
CAMERA_FRAME = "camera_color_optical_frame"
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
    """A positive, finite number of seconds (``--duration``), or a ConfigError."""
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
    """Robot geometry/limits and topic/frame names from a pipeline config."""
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


def truth_path(bag: Path) -> Path:
    return bag.with_name(bag.name + ".truth.npz")


@dataclass(frozen=True)
class EncodedFrame:
    """A rendered frame ready for its messages."""

    jpeg: bytes
    points: np.ndarray  # (N, 3) float32, optical frame
    colors: np.ndarray  # (N, 3) uint8


def _frames(world: World, traj: Trajectory, opts: SimOptions, seed: int,
            env_id: int) -> Iterator[EncodedFrame]:
    """Rendered frames in time order (in worker processes when workers > 1)."""
    idx = list(range(0, len(traj.t), opts.camera_every))
    workers = opts.workers or min(2, os.cpu_count() or 1)
    if workers <= 1 or len(idx) < 40:
        renderer = Renderer(world, opts.camera)
        for k in idx:
            yield render_encoded(renderer, traj, opts, seed, env_id, k)
        return
    from ctl_data.sim import parallel

    yield from parallel.render_frames(world, traj, opts, seed, env_id, idx, workers)


def render_frame(renderer: Renderer, traj: Trajectory, opts: SimOptions, seed: int,
                 env_id: int, k: int) -> Frame:
    """Frame of physics step ``k`` (the true pose then; its own seeded depth noise)."""
    m = pose_matrix(traj.x[k], traj.y[k], traj.z[k], traj.roll[k], traj.pitch[k], traj.yaw[k])
    rng = np.random.default_rng([int(seed), env_id, 4, int(k)])
    return renderer.render(m @ opts.camera.base_T_camera, rng)


def render_encoded(renderer: Renderer, traj: Trajectory, opts: SimOptions, seed: int,
                   env_id: int, k: int) -> EncodedFrame:
    fr = render_frame(renderer, traj, opts, seed, env_id, k)
    return EncodedFrame(encode_jpeg(fr.rgb, opts.camera.jpeg_quality), fr.points, fr.colors)


def record(
    env: str,
    out: str | Path,
    duration: float,
    seed: int = 0,
    overwrite: bool = False,
    options: SimOptions | None = None,
    topics: Topics | None = None,
) -> Path:
    """Simulate ``env`` for ``duration`` s and write ``out`` (.mcap) and its truth sidecar."""
    check_env(env)
    duration = parse_duration(duration)
    opts = options or SimOptions()
    tp = topics or Topics()
    out = check_output(out, overwrite)
    sidecar = truth_path(out)
    if sidecar.exists() and not overwrite:
        raise BagError(f"{sidecar}: already exists (use --overwrite to replace it)")
    env_id = ENVIRONMENTS.index(env)
    world = build_world(env, seed, size_m=opts.world_size_m)
    traj = simulate_motion(world, opts.robot, duration, seed * 1000 + env_id,
                           physics_hz=opts.physics_hz, cmd_every=opts.cmd_every)
    spec = opts.camera
    tmp_truth = sidecar.with_name(f".{sidecar.name}.partial")
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open(tmp_truth, "wb") as fh:
            arrays: dict[str, Any] = {
                **world.truth_arrays(), **_truth_trajectory(traj), "k": spec.k,
                "base_T_camera": spec.base_T_camera, "epoch_ns": np.array(EPOCH_NS, np.int64)}
            np.savez(fh, **arrays)
        with McapBagWriter(out, overwrite=overwrite, compression=opts.compression) as bag:
            _write_messages(bag, world, traj, opts, tp, seed, env_id)
            os.replace(tmp_truth, sidecar)
    finally:
        tmp_truth.unlink(missing_ok=True)
    return out


def _truth_trajectory(traj: Trajectory) -> dict[str, np.ndarray]:
    return {f"traj_{k}": v for k, v in traj.__dict__.items()}


def odometry_reading(pose: tuple[float, float, float, float, float, float], vx: float,
                     wz: float, opts: SimOptions, e: np.ndarray
                     ) -> tuple[np.ndarray, tuple[float, ...]]:
    """What /odom reports of a true pose (x, y, z, roll, pitch, yaw) and body rates: the 4x4
    pose and the twist with the odometry noise of ``opts``, ``e`` 10 standard normal draws."""
    x, y, z, roll, pitch, yaw = pose
    noisy = pose_matrix(x + opts.odom_pos_std * e[0], y + opts.odom_pos_std * e[1],
                        z + opts.odom_pos_std * e[2], roll + opts.odom_yaw_std * e[3],
                        pitch + opts.odom_yaw_std * e[4], yaw + opts.odom_yaw_std * e[5])
    twist = (vx + opts.odom_vel_std * e[6], opts.odom_vel_std * e[7], 0.0, 0.0, 0.0,
             wz + opts.odom_rate_std * e[8])
    return noisy, twist


def _write_messages(bag: McapBagWriter, world: World, traj: Trajectory, opts: SimOptions,
                    tp: Topics, seed: int, env_id: int) -> None:
    mf = MessageFactory(bag.types)
    spec = opts.camera
    rng = np.random.default_rng([int(seed), env_id, 3])
    for topic, msgtype in ((tp.tf_static, "tf2_msgs/msg/TFMessage"),
                           (tp.odom, "nav_msgs/msg/Odometry"), (tp.cmd, "geometry_msgs/msg/Twist"),
                           (tp.camera_info, "sensor_msgs/msg/CameraInfo"),
                           (tp.image, "sensor_msgs/msg/CompressedImage"),
                           (tp.cloud, "sensor_msgs/msg/PointCloud2"),
                           (tp.traction, "geometry_msgs/msg/Vector3Stamped"),
                           (tp.pose, "geometry_msgs/msg/PoseStamped"),
                           (tp.terrain, "std_msgs/msg/String")):
        bag.add_topic(topic, msgtype, latched=topic == tp.tf_static)
    bag.write(tp.tf_static, EPOCH_NS, mf.tf_static(EPOCH_NS, tp.base_frame, CAMERA_FRAME,
                                                   spec.base_T_camera))
    frames = _frames(world, traj, opts, seed, env_id)
    pv = (opts.odom_pos_std**2,) * 3 + (opts.odom_yaw_std**2,) * 3
    tv = (opts.odom_vel_std**2,) * 3 + (opts.odom_rate_std**2,) * 3
    for k in range(len(traj.t)):
        ns = EPOCH_NS + int(round(traj.t[k] * 1e9))
        true_m = pose_matrix(traj.x[k], traj.y[k], traj.z[k], traj.roll[k], traj.pitch[k],
                             traj.yaw[k])
        noisy, twist = odometry_reading(
            (traj.x[k], traj.y[k], traj.z[k], traj.roll[k], traj.pitch[k], traj.yaw[k]),
            traj.vx[k], traj.wz[k], opts, rng.standard_normal(10))
        bag.write(tp.odom, ns, mf.odometry(ns, tp.odom_frame, tp.base_frame, noisy, twist, pv, tv))
        if k % opts.cmd_every == 0:
            j = k // opts.cmd_every
            if j < len(traj.t_cmd):
                bag.write(tp.cmd, ns, mf.twist(traj.v_cmd[j], traj.w_cmd[j]))
        if k % opts.camera_every == 0:
            fr = next(frames)
            bag.write(tp.camera_info, ns, mf.camera_info(ns, CAMERA_FRAME, spec))
            bag.write(tp.image, ns, mf.compressed_image(ns, CAMERA_FRAME, fr.jpeg))
            bag.write(tp.cloud, ns, mf.pointcloud2(ns, CAMERA_FRAME, fr.points, fr.colors))
            bag.write(tp.terrain, ns, mf.string(CLASS_NAMES[int(traj.terrain[k])]))
        bag.write(tp.traction, ns, mf.vector3_stamped(ns, tp.base_frame, traj.xi_x[k],
                                                      traj.xi_z[k], 0.0))
        bag.write(tp.pose, ns, mf.pose_stamped(ns, tp.odom_frame, true_m))


@dataclass(frozen=True)
class SimJob:
    """One environment's recording for a worker (picklable; the world is built there)."""

    env: str
    out: str
    duration: float
    seed: int
    overwrite: bool
    options: SimOptions | None
    topics: Topics | None


def _record_job(job: SimJob) -> Path:
    return record(job.env, job.out, job.duration, job.seed, job.overwrite, job.options,
                  job.topics)


def record_all(out_dir: str | Path, duration: float, seed: int = 0, overwrite: bool = False,
               options: SimOptions | None = None, topics: Topics | None = None,
               done: Callable[[Path], None] | None = None,
               executor: ExecutorSpec | None = None) -> list[Path]:
    """Write every environment to ``out_dir/<env>.mcap``; checks all outputs before writing.

    One job per environment on ``executor`` (default: one after the other in this process;
    on Ray, one task each with its render processes as its CPUs). ``done(path)`` is called as
    each bag is finished (the CLI prints progress with it). An environment that fails fails
    alone: :class:`~ctl_data.executor.JobsFailed` names it once the others are written."""
    from ctl_data.executor import ExecutorSpec, Resources, iter_jobs, raise_failures

    duration = parse_duration(duration)
    d = Path(out_dir)
    outs = [d / f"{e}.mcap" for e in ENVIRONMENTS]
    for p in outs:
        check_output(p, overwrite)
        if truth_path(p).exists() and not overwrite:
            raise BagError(f"{truth_path(p)}: already exists (use --overwrite to replace it)")
    spec = executor or ExecutorSpec()
    opts = options
    if spec.kind == "ray":  # a task renders with the CPUs it declares (1 unless --workers)
        opts = SimOptions(**{**(options or SimOptions()).__dict__,
                             "workers": (options.workers if options else 0) or 1})
        outs = [p.resolve() for p in outs]  # a worker's folder is not this one
    cpus = float(opts.workers) if opts is not None and opts.workers else 1.0
    jobs = [SimJob(e, str(p), duration, seed, overwrite, opts, topics)
            for e, p in zip(ENVIRONMENTS, outs, strict=True)]
    outcomes = []
    for o in iter_jobs(_record_job, jobs, list(ENVIRONMENTS), spec, Resources(cpus=cpus)):
        outcomes.append(o)
        if o.ok and done is not None:
            done(Path(d / f"{o.name}.mcap"))
    outcomes.sort(key=lambda o: o.index)
    raise_failures(outcomes, spec, "environments", str, "the others are written")
    return [d / f"{e}.mcap" for e in ENVIRONMENTS]
