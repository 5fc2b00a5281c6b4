"""The closed loop in the simulator: physics, sensors, online map, controller, at 10 Hz.

Per control step (every ``mppi.dt``; physics at ``loop.physics_hz``, the simulator's 50 Hz):

1. Odometry: the simulator's :func:`~ctl_data.sim.recording.odometry_reading` of the true pose
   and of the last physics step's body rates, as the ``nav_msgs/Odometry`` message a bag holds,
   decoded by :mod:`ctl_data.bags.decode` into a :class:`~ctl_data.frames.PoseTrack` (extract's
   path).
2. Sensors and map, for a model that reads the map: the RGB-D camera rendered at the true pose
   (:class:`~ctl_data.sim.camera.Renderer`; between two images of ``visual.rate_hz`` only its
   cloud, :meth:`~ctl_data.sim.camera.Renderer.cloud`: the same points and colours, no image
   nobody reads), its cloud, JPEG image and CameraInfo built as the bag's messages
   (:class:`~ctl_data.sim.messages.MessageFactory`) and decoded back, then fed to a
   :class:`~ctl_data.maps.mapper.GridMapper` with the run's own pipeline and encoder exactly
   as :class:`~ctl_data.extract.bag_pass.BagPass` feeds it (images through the backbone at
   ``visual.rate_hz``, the rest elevation only). The controller gets the ``loop.map_size`` local
   map around the odometry pose (:meth:`GridMapper.local_map`).
3. Control: one :class:`~ctl_data.nav.mppi.Mppi` step from the odometry state (x, y, yaw, vx, wz).
4. Physics: the command held for the physics steps of one control period, each through
   :class:`~ctl_data.sim.robot.RobotPhysics` (actuator lag, the true traction of the terrain
   under the wheels with its noise): what ``ctl-data simulate`` does with its driver's command.

The controller sees only the map and the odometry; the simulator's truth (pose, traction,
classes) is recorded for scoring only. The trial ends when the true position is within
``scenario.goal_radius`` of the goal, or at the scenario's time limit.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from rosbags.typesys import Stores, get_typestore

from ctl_data.bags import decode as dec
from ctl_data.config import PipelineConfig
from ctl_data.frames import PoseTrack
from ctl_data.maps.mapper import GridMapper
from ctl_data.maps.snapshots import Snapshot, submap_cells
from ctl_data.nav.config import NavConfig
from ctl_data.nav.models import EnsembleTraction, LocalMap, TractionModel
from ctl_data.nav.mppi import Mppi
from ctl_data.nav.scenarios import Scenario
from ctl_data.sim.camera import Renderer, encode_jpeg, pose_matrix
from ctl_data.sim.messages import MessageFactory
from ctl_data.sim.options import SimOptions, Topics
from ctl_data.sim.recording import CAMERA_FRAME, EPOCH_NS, odometry_reading
from ctl_data.sim.robot import RobotModel, RobotPhysics
from ctl_data.sim.world import World
from ctl_data.tf import TransformBuffer
from ctl_data.visual import FeatureExtractor

NS = 1_000_000_000
IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"


@dataclass
class TrialLog:
    """What one trial did: the true path at the physics rate, the controls and predictions at
    the control rate."""

    t: list[float] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    terrain: list[int] = field(default_factory=list)
    xi_x: list[float] = field(default_factory=list)
    xi_z: list[float] = field(default_factory=list)
    u: list[tuple[float, float]] = field(default_factory=list)
    s2_now: list[float] = field(default_factory=list)
    r_now: list[float] = field(default_factory=list)  # relative variance of the cost at x_0
    # per true terrain class of the map's seen cells: [sum of r, cells], over control steps
    map_r: dict[int, list[float]] = field(default_factory=dict)
    reached_at: float | None = None
    fallbacks: int = 0
    seconds_wall: float = 0.0
    seconds_cpu: float = 0.0  # process CPU time (this process only; torch runs one thread)
    seconds_mapping: float = 0.0
    seconds_control: float = 0.0

    @property
    def sim_seconds(self) -> float:
        return self.t[-1] if self.t else 0.0


class MapSource(Protocol):
    """Where the loop's map comes from: :class:`OnlineMapper`, or a fixed map in tests."""

    def observe(self, tick: int, ns: int, true_pose: tuple[float, ...],
                odom_T_base: np.ndarray) -> None: ...

    def local(self, ns: int, x: float, y: float, size: float) -> Snapshot: ...


class OnlineMapper:
    """The mapping half of the loop: sensors rendered as a bag's messages, into a GridMapper."""

    def __init__(self, world: World, opts: SimOptions, topics: Topics, pipeline: PipelineConfig,
                 features: FeatureExtractor | None, seed: int) -> None:
        self.world, self.opts, self.seed = world, opts, seed
        self.renderer = Renderer(world, opts.camera)
        self.mf = MessageFactory(get_typestore(Stores.ROS2_HUMBLE).types)
        self.features = features
        self.mapper = GridMapper(pipeline, features)
        tf = TransformBuffer("navigate")
        tf.add_message(self.mf.tf_static(EPOCH_NS, topics.base_frame, CAMERA_FRAME,
                                         opts.camera.base_T_camera),
                       topics.tf_static, static=True, log_ns=EPOCH_NS)
        self.base_T_camera = tf.lookup(pipeline.frames.base, CAMERA_FRAME)
        self.camera = dec.camera_info(self.mf.camera_info(EPOCH_NS, CAMERA_FRAME, opts.camera))
        vis = pipeline.visual
        self.image_period_ns = int(0.9e9 / vis.rate_hz) if features is not None else 0
        self.last_image_ns = -(2**62)

    def observe(self, tick: int, ns: int, true_pose: tuple[float, ...],
                odom_T_base: np.ndarray) -> None:
        """Render the camera at the true pose and fuse its cloud (and image when due)."""
        spec = self.opts.camera
        rng = np.random.default_rng([int(self.seed), 4, int(tick)])
        world_T_cam = pose_matrix(*true_pose) @ spec.base_T_camera
        image = None
        if self.features is not None and ns - self.last_image_ns >= self.image_period_ns:
            frame = self.renderer.render(world_T_cam, rng)
            points, colors = frame.points, frame.colors
            msg = self.mf.compressed_image(ns, CAMERA_FRAME, encode_jpeg(frame.rgb,
                                                                         spec.jpeg_quality))
            image = dec.image_rgb(msg, IMAGE_TYPE)
            self.last_image_ns = ns
        else:  # no image read at this frame: the same cloud without rendering the image
            points, colors = self.renderer.cloud(world_T_cam, rng)
        cloud = dec.pointcloud2(self.mf.pointcloud2(ns, CAMERA_FRAME, points, colors))
        self.mapper.add_cloud(cloud, odom_T_base, self.base_T_camera, image=image,
                              camera=self.camera if image is not None else None,
                              base_T_camera=self.base_T_camera if image is not None else None)

    def local(self, ns: int, x: float, y: float, size: float) -> Snapshot:
        """The ``size`` m local map around (x, y) (odometry frame)."""
        cells = submap_cells(size, self.mapper.emap.res)
        return self.mapper.local_map(ns, x, y, cells)


def add_map_risk(acc: dict[int, list[float]], world: World, model: EnsembleTraction) -> None:
    """How the model scores each seen cell of its map (r with the four wheels on it, state
    inputs at the training mean), summed per true terrain class (scores only: the simulator's
    classes are never shown to the controller). Odometry and world frames coincide up to the
    odometry noise."""
    xy = model.cell_xy
    classes = world.class_at(xy[:, 0], xy[:, 1])
    r = model.cell_r.double().numpy()
    for k in np.unique(classes):
        on = classes == k
        a = acc.setdefault(int(k), [0.0, 0.0])
        a[0] += float(r[on].sum())
        a[1] += float(on.sum())


def run_trial(world: World, robot: RobotModel, opts: SimOptions, topics: Topics,
              scenario: Scenario, model: TractionModel, cfg: NavConfig, seed: int,
              mapper_factory: Callable[[], MapSource] | None = None,
              observer: Callable[[int, float, tuple[float, float, float], TractionModel], None]
              | None = None) -> TrialLog:
    """Drive one scenario with one model (module docstring); deterministic in ``seed``.
    ``observer(tick, t, odometry pose, model)`` is called after each map update (it may read
    the model's map; it must not change it)."""
    t_start, c_start = time.perf_counter(), time.process_time()
    lc, mc = cfg.loop, cfg.mppi
    dt = 1.0 / lc.physics_hz
    every = max(1, int(round(mc.dt * lc.physics_hz)))
    physics = RobotPhysics(world, robot, scenario.start, np.random.default_rng([seed, 2]), dt)
    mppi = Mppi(model, mc, cfg.cost, robot.v_limits, robot.w_limits, robot.wheel_offsets,
                seed=int(np.random.default_rng([seed, 5]).integers(2**62)))
    odom_rng = np.random.default_rng([seed, 3])
    mf = MessageFactory(get_typestore(Stores.ROS2_HUMBLE).types)
    pv = (opts.odom_pos_std**2,) * 3 + (opts.odom_yaw_std**2,) * 3
    tv = (opts.odom_vel_std**2,) * 3 + (opts.odom_rate_std**2,) * 3
    online = mapper_factory() if model.needs_map and mapper_factory is not None else None
    if model.needs_map and online is None:
        raise ValueError(f"model {model.name} reads the map: give a mapper_factory")
    track = PoseTrack()
    gx, gy = scenario.goal
    log = TrialLog()
    vx = wz = 0.0
    ticks = int(math.ceil(scenario.time_limit / mc.dt))
    k = 0
    for tick in range(ticks):
        ns = EPOCH_NS + int(round(k * dt * NS))
        true_pose = physics.pose()
        odom_m, twist = odometry_reading(true_pose, vx, wz, opts, odom_rng.standard_normal(10))
        msg = mf.odometry(ns, topics.odom_frame, topics.base_frame, odom_m, twist, pv, tv)
        ox, oy, oyaw, ovx, _, owz = dec.odometry_row(msg)
        track.append(ns, dec.odometry_pose(msg))
        if online is not None:
            t0 = time.perf_counter()
            online.observe(tick, ns, true_pose, track.at(ns))
            snap = online.local(ns, ox, oy, lc.map_size)
            model.set_map(LocalMap(snap, model.layers))
            if isinstance(model, EnsembleTraction) and len(model.cell_r):
                add_map_risk(log.map_r, world, model)
            log.seconds_mapping += time.perf_counter() - t0
            if observer is not None:
                observer(tick, k * dt, (ox, oy, oyaw), model)
        t0 = time.perf_counter()
        plan = mppi.step((ox, oy, oyaw, ovx, owz), (gx, gy))
        log.seconds_control += time.perf_counter() - t0
        log.u.append(plan.u)
        log.s2_now.append(plan.s2_now)
        log.r_now.append(plan.risk_now)
        for _ in range(every):
            st = physics.step(plan.u)
            log.t.append(k * dt)
            log.x.append(st.x)
            log.y.append(st.y)
            log.terrain.append(st.terrain)
            log.xi_x.append(st.xi_x)
            log.xi_z.append(st.xi_z)
            vx, wz = st.vx, st.wz
            k += 1
            if math.hypot(physics.x - gx, physics.y - gy) <= cfg.scenario.goal_radius:
                log.reached_at = k * dt
                break
        if log.reached_at is not None:
            break
    log.t.append(k * dt)
    log.x.append(physics.x)
    log.y.append(physics.y)
    log.terrain.append(int(world.class_at(np.array([physics.x]), np.array([physics.y]))[0]))
    log.fallbacks = mppi.fallbacks
    log.seconds_wall = time.perf_counter() - t_start
    log.seconds_cpu = time.process_time() - c_start
    return log
