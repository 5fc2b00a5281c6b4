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

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ctl_data.bags.origin import SIMULATE_METADATA
from ctl_data.bags.writer import McapBagWriter, check_output
from ctl_data.errors import BagError, ConfigError
from ctl_data.executor import ExecutorSpec, Resources, iter_jobs, raise_failures
from ctl_data.sim.camera import pose_matrix
from ctl_data.sim.environments import ENVIRONMENTS, build_world, check_env
from ctl_data.sim.messages import MessageFactory
from ctl_data.sim.options import SimOptions, Topics, parse_duration
from ctl_data.sim.parallel import encoded_frames
from ctl_data.sim.robot import Trajectory, drive_start, simulate_motion
from ctl_data.sim.terrain import CLASS_NAMES
from ctl_data.sim.world import World

EPOCH_NS = 1_700_000_000_000_000_000
CAMERA_FRAME = "camera_color_optical_frame"
#: Drive ``route`` of an environment draws its noise as environment ``env_id + ROUTE_STRIDE *
#: route`` (above the number of environments: no two (environment, route) pairs share a draw).
ROUTE_STRIDE = 100


def truth_path(bag: Path) -> Path:
    """The truth sidecar of ``bag``: ``<bag>.truth.npz`` beside it."""
    return bag.with_name(bag.name + ".truth.npz")


def record(
    env: str,
    out: str | Path,
    duration: float,
    seed: int = 0,
    overwrite: bool = False,
    options: SimOptions | None = None,
    topics: Topics | None = None,
    route: int = 0,
) -> Path:
    """Simulate ``env`` for ``duration`` s and write ``out`` (.mcap) and its truth sidecar.

    Args:
        env: one of :data:`~ctl_data.sim.environments.ENVIRONMENTS`.
        out: the bag to write (``.mcap``); its sidecar is :func:`truth_path` of it.
        duration: simulated seconds (:func:`~ctl_data.sim.options.parse_duration`).
        seed: the seed of the world, the drive and every noise (same arguments, same bytes).
        route: which drive of the world ``seed`` builds: 0 the world's own (from its start
            pose; the bytes of before), 1, 2, ... other drives of the same world, each from
            another start pose (:func:`~ctl_data.sim.robot.drive_start`) with its own driver
            and noise draws.
        overwrite: replace an existing bag and sidecar.
        options: the simulator's options (default :class:`~ctl_data.sim.options.SimOptions`).
        topics: the topic and frame names (default :class:`~ctl_data.sim.options.Topics`).

    Returns:
        ``out`` as a path.

    Raises:
        ConfigError: an unknown ``env``, a bad ``duration`` or a negative ``route``.
        BagError: ``out`` does not end in ``.mcap``, is a folder, or it or its sidecar exists
            and not ``overwrite``.
    """
    check_env(env)
    check_route(route)
    duration = parse_duration(duration)
    opts = options or SimOptions()
    tp = topics or Topics()
    out = check_output(out, overwrite)
    sidecar = truth_path(out)
    if sidecar.exists() and not overwrite:
        raise BagError(f"{sidecar}: already exists (use --overwrite to replace it)")
    env_id = ENVIRONMENTS.index(env)
    world = build_world(env, seed, size_m=opts.world_size_m)
    drive: int | tuple[int, int] = seed * 1000 + env_id if route == 0 else \
        (seed * 1000 + env_id, route)
    start = None if route == 0 else drive_start(
        world, np.random.default_rng([int(seed), env_id, 5, route]))
    traj = simulate_motion(world, opts.robot, duration, drive, physics_hz=opts.physics_hz,
                           cmd_every=opts.cmd_every, start=start)
    noise_id = env_id + ROUTE_STRIDE * route
    spec = opts.camera
    tmp_truth = sidecar.with_name(f".{sidecar.name}.partial")
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open(tmp_truth, "wb") as fh:
            arrays: dict[str, Any] = {
                **world.truth_arrays(), **_truth_trajectory(traj), "k": spec.k,
                "base_T_camera": spec.base_T_camera, "epoch_ns": np.array(EPOCH_NS, np.int64),
                "route": np.array(route, np.int64)}
            np.savez(fh, **arrays)
        with McapBagWriter(out, overwrite=overwrite, compression=opts.compression) as bag:
            # what wrote the bag: `ctl-data extract BAG` with no --pipeline reads it (bags/origin)
            bag.add_metadata(SIMULATE_METADATA, {"env": env, "seed": str(seed),
                                                 "duration_s": f"{duration:g}",
                                                 "route": str(route)})
            _write_messages(bag, world, traj, opts, tp, seed, noise_id)
            os.replace(tmp_truth, sidecar)
    finally:
        tmp_truth.unlink(missing_ok=True)
    return out


def check_route(route: int) -> int:
    """A drive number: 0 (the world's own drive) or more.

    Raises:
        ConfigError: ``route`` is negative.
    """
    if route < 0:
        raise ConfigError(f"--route {route}: a drive number is 0 (the world's own drive) or more")
    return route


def route_name(env: str, route: int, routes: int) -> str:
    """The bag name of drive ``route`` of ``env`` when ``routes`` drives are recorded:
    ``<env>`` for one drive (as before), ``<env>-r<route>`` for several."""
    return env if routes == 1 else f"{env}-r{route}"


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
    frames = encoded_frames(world, traj, opts, seed, env_id)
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
    route: int = 0


def _record_job(job: SimJob) -> Path:
    return record(job.env, job.out, job.duration, job.seed, job.overwrite, job.options,
                  job.topics, job.route)


def record_all(out_dir: str | Path, duration: float, seed: int = 0, overwrite: bool = False,
               options: SimOptions | None = None, topics: Topics | None = None,
               done: Callable[[Path], None] | None = None,
               executor: ExecutorSpec | None = None, routes: int = 1) -> list[Path]:
    """Write every environment to ``out_dir/<env>.mcap`` (``routes`` > 1: drives 0 ..
    routes - 1 of each world to ``out_dir/<env>-r<k>.mcap``, :func:`route_name`); checks all
    outputs before writing.

    One job per environment on ``executor`` (default: one after the other in this process;
    on Ray, one task each with its render processes as its CPUs). ``done(path)`` is called as
    each bag is finished (the CLI prints progress with it). An environment that fails fails
    alone: :class:`~ctl_data.executor.JobsFailed` names it once the others are written.

    Args:
        out_dir: the folder of the bags.
        duration: simulated seconds per environment
            (:func:`~ctl_data.sim.options.parse_duration`).
        seed: the seed of every environment's world, drive and noise (as :func:`record`).
        overwrite: replace existing bags and sidecars.
        options: the simulator's options (default :class:`~ctl_data.sim.options.SimOptions`).
        topics: the topic and frame names (default :class:`~ctl_data.sim.options.Topics`).
        done: called with each finished bag's path.
        executor: where the jobs run (default: locally, one after the other).
        routes: drives per environment (:func:`record`'s ``route`` 0 .. routes - 1).

    Returns:
        The bags, in the order of :data:`~ctl_data.sim.environments.ENVIRONMENTS`, the drives
        of each in order.

    Raises:
        ConfigError: a bad ``duration`` or ``routes`` < 1.
        BagError: a bag or sidecar exists and not ``overwrite`` (before anything is written).
        JobsFailed: an environment failed (the others are written).
    """
    duration = parse_duration(duration)
    if routes < 1:
        raise ConfigError(f"--routes {routes}: at least 1 drive per environment")
    d = Path(out_dir)
    names = [(e, k, route_name(e, k, routes)) for e in ENVIRONMENTS for k in range(routes)]
    outs = [d / f"{n}.mcap" for _, _, n in names]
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
    jobs = [SimJob(e, str(p), duration, seed, overwrite, opts, topics, k)
            for (e, k, _), p in zip(names, outs, strict=True)]
    outcomes = []
    for o in iter_jobs(_record_job, jobs, [n for _, _, n in names], spec, Resources(cpus=cpus)):
        outcomes.append(o)
        if o.ok and done is not None:
            done(Path(d / f"{o.name}.mcap"))
    outcomes.sort(key=lambda o: o.index)
    raise_failures(outcomes, spec, "environments", str, "the others are written")
    return [d / f"{n}.mcap" for _, _, n in names]
