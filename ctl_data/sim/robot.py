"""The simulated robot: a smooth random driver and Jackal-like skid-steer physics (Eq. 1).

Physics at ``dt = 1 / physics_hz`` (50 Hz, the odometry rate). Step ``k`` (time ``t_k``):

    u_k        = last command with stamp <= t_k (zero-order hold, 10 Hz driver)
    a_k        = a_{k-1} + alpha * (u_k - a_{k-1}),  alpha = 1 - exp(-dt / tau)   (actuator lag)
    xi_k       = mean over the 4 wheels of law(terrain under wheel, a_k, slope_k) + noise
    x_{k+1}    = x_k + dt * xi_x,k * a_v,k * cos(yaw_k)
    y_{k+1}    = y_k + dt * xi_x,k * a_v,k * sin(yaw_k)
    yaw_{k+1}  = yaw_k + dt * xi_z,k * a_w,k

``/sim/traction`` at ``t_k`` carries ``xi_k``; so integrating those lines with the commands and the
published traction reproduces ``/sim/pose`` exactly (up to float rounding). z, roll and pitch
follow the ground under the four wheels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ctl_data.sim.terrain import CLASS_NAMES, NOISE_STD, NOISE_TAU, XI_CLIP, traction_law
from ctl_data.sim.world import World

WHEELS_DEFAULT = ((0.15, 0.20), (0.15, -0.20), (-0.15, 0.20), (-0.15, -0.20))


@dataclass(frozen=True)
class RobotModel:
    """Geometry, limits and actuator lag of the simulated robot."""

    wheel_offsets: tuple[tuple[float, float], ...] = WHEELS_DEFAULT
    v_limits: tuple[float, float] = (0.0, 1.0)
    w_limits: tuple[float, float] = (-0.5, 0.5)
    tau_v: float = 0.25  # s, first-order actuator lag of the forward speed
    tau_w: float = 0.15  # s, of the yaw rate
    accel: float = 0.5  # m/s^2, driver's command slew limit
    ang_accel: float = 1.0  # rad/s^2


@dataclass
class Trajectory:
    """The true motion at the physics rate and the commands at the driver rate."""

    t: np.ndarray  # (N,) s since start
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    yaw: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    v_act: np.ndarray  # actuator (lagged command) forward speed
    w_act: np.ndarray
    xi_x: np.ndarray
    xi_z: np.ndarray
    vx: np.ndarray  # true body forward speed = xi_x * v_act
    wz: np.ndarray  # true yaw rate = xi_z * w_act
    terrain: np.ndarray  # (N,) class index under the robot centre
    t_cmd: np.ndarray  # (M,) command stamps
    v_cmd: np.ndarray
    w_cmd: np.ndarray


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


class Driver:
    """Smooth random driver: speed targets changing every few seconds, steering to a route
    (with a lateral offset that changes now and then) or to random goals, with feelers that keep
    it inside the world and off water, trunks and bushes."""

    def __init__(self, world: World, robot: RobotModel, rng: np.random.Generator,
                 start: tuple[float, float, float] | None = None) -> None:
        self.world, self.robot, self.rng = world, robot, rng
        start = start or world.start
        self.v_cmd = 0.0
        self.w_cmd = 0.0
        self.v_target = 0.5
        self.next_v_change = 0.0
        self.offset = 0.0
        self.next_offset_change = 0.0
        self.wander = 0.0
        self.goal: tuple[float, float] | None = None
        self.goal_deadline = 0.0
        self.spin = 0.0  # turn-in-place rate while stopped (roam mode)
        self.route_i = 0
        self._focus: list[tuple[np.ndarray, np.ndarray]] = []  # per focus class: cell x, y
        for name in world.focus if world.route is None else ():
            sub = (world.classes[::4, ::4] == CLASS_NAMES.index(name)) & world.allowed[::4, ::4]
            rr, cc = np.nonzero(sub)
            if len(rr):
                self._focus.append((world.origin[0] + 4 * cc * world.resolution,
                                    world.origin[1] + 4 * rr * world.resolution))
        if world.route is not None:
            d = np.hypot(world.route[:, 0] - start[0], world.route[:, 1] - start[1])
            self.route_i = int(np.argmin(d))

    def _new_goal(self, x: float, y: float, yaw: float) -> tuple[float, float]:
        """A random allowed goal 6+ m away, preferably within 100 deg of the heading."""
        x_lo, x_hi, y_lo, y_hi = self.world.extent
        m = self.world.margin + 2.0
        fallback = (0.0, 0.0)
        focus = None
        if self._focus and self.rng.uniform() < 0.4:
            focus = self._focus[int(self.rng.integers(len(self._focus)))]
        for i in range(200):
            if focus is not None:
                j = int(self.rng.integers(len(focus[0])))
                gx, gy = float(focus[0][j]), float(focus[1][j])
            else:
                gx = float(self.rng.uniform(x_lo + m, x_hi - m))
                gy = float(self.rng.uniform(y_lo + m, y_hi - m))
            if self.world.allowed_at(gx, gy) and np.hypot(gx - x, gy - y) > 6.0:
                ahead = abs(_wrap(float(np.arctan2(gy - y, gx - x)) - yaw)) < 1.75
                if ahead or i > 100:
                    return gx, gy
                fallback = (gx, gy)
        return fallback

    def _route_heading(self, x: float, y: float, yaw: float) -> float:
        route = self.world.route
        assert route is not None
        n = len(route)
        idx = (self.route_i + np.arange(-20, 80)) % n
        d = np.hypot(route[idx, 0] - x, route[idx, 1] - y)
        self.route_i = int(idx[int(np.argmin(d))])
        seg = np.linalg.norm(np.diff(route[[self.route_i, (self.route_i + 1) % n]], axis=0))
        ahead = (self.route_i + max(1, int(round(2.5 / max(float(seg), 1e-3))))) % n
        p, q = route[ahead], route[(ahead + 1) % n]
        tang = (q - p) / max(float(np.linalg.norm(q - p)), 1e-9)
        target = p + self.offset * np.array([-tang[1], tang[0]])
        return _wrap(float(np.arctan2(target[1] - y, target[0] - x)) - yaw)

    def _free(self, x: float, y: float, heading: float, dist: float) -> bool:
        return self.world.allowed_at(x + dist * np.cos(heading), y + dist * np.sin(heading))

    def command(self, t: float, x: float, y: float, yaw: float, dt: float) -> tuple[float, float]:
        rng, rb = self.rng, self.robot
        if t >= self.next_v_change:
            r = rng.uniform()
            stop = r < 0.1 and t > 0  # the first target always moves
            self.v_target = 0.0 if stop else float(rng.uniform(0.2, rb.v_limits[1]))
            self.spin = float(rng.choice([-1, 1]) * rng.uniform(0.2, 0.45))
            self.wander = float(rng.normal(0.0, 0.12))
            self.next_v_change = t + float(rng.uniform(2.0, 6.0))
        if self.world.route is not None:
            if t >= self.next_offset_change:
                self.offset = float(rng.choice(self.world.route_offsets))
                self.next_offset_change = t + float(rng.uniform(4.0, 10.0))
            err = self._route_heading(x, y, yaw)
            v_des = max(self.v_target, 0.15) * float(np.clip(1.0 - abs(err) / 1.2, 0.25, 1.0))
            w_des = 1.5 * err + 0.3 * self.wander
        else:
            if self.goal is None or t > self.goal_deadline or np.hypot(
                self.goal[0] - x, self.goal[1] - y
            ) < 2.0:
                self.goal = self._new_goal(x, y, yaw)
                self.goal_deadline = t + 40.0
            err = _wrap(float(np.arctan2(self.goal[1] - y, self.goal[0] - x)) - yaw)
            v_des = self.v_target * float(np.clip(1.0 - abs(err) / 1.5, 0.2, 1.0))
            w_des = 1.0 * err + self.wander
            if self.v_target == 0.0:
                w_des = self.spin
            inside = self.world.allowed_at(x, y)  # outside (e.g. pushed off): just go to goal
            if inside and (not self._free(x, y, yaw, 1.2) or not self._free(x, y, yaw, 2.5)):
                left = self._free(x, y, yaw + 0.7, 2.0)
                right = self._free(x, y, yaw - 0.7, 2.0)
                w_des = 0.5 if (left and not right) or (left == right and err >= 0) else -0.5
                v_des = 0.0 if not self._free(x, y, yaw, 1.2) else min(v_des, 0.25)
        v_des = float(np.clip(v_des, *rb.v_limits))
        w_des = float(np.clip(w_des, *rb.w_limits))
        self.v_cmd += float(np.clip(v_des - self.v_cmd, -rb.accel * dt, rb.accel * dt))
        self.w_cmd += float(np.clip(w_des - self.w_cmd, -rb.ang_accel * dt, rb.ang_accel * dt))
        self.v_cmd = float(np.clip(self.v_cmd, *rb.v_limits))
        self.w_cmd = float(np.clip(self.w_cmd, *rb.w_limits))
        return self.v_cmd, self.w_cmd


@dataclass
class PhysicsStep:
    """The true state at one physics step (before the motion of that step)."""

    x: float
    y: float
    z: float
    yaw: float
    roll: float
    pitch: float
    v_act: float
    w_act: float
    xi_x: float
    xi_z: float
    vx: float
    wz: float
    terrain: int  # class index under the robot centre


STEP_FIELDS = ("x", "y", "z", "yaw", "roll", "pitch", "v_act", "w_act", "xi_x", "xi_z", "vx",
               "wz")


class RobotPhysics:
    """The robot of :func:`simulate_motion` one physics step at a time (the module docstring's
    equations): the recorder drives it with its :class:`Driver`, closed-loop navigation
    (:mod:`ctl_data.nav`) with its controller."""

    def __init__(self, world: World, robot: RobotModel, pose: tuple[float, float, float],
                 noise_rng: np.random.Generator, dt: float) -> None:
        self.world, self.robot, self.dt = world, robot, dt
        self.rng = noise_rng
        self.offs = np.asarray(robot.wheel_offsets, np.float64)
        self.x, self.y, self.yaw = pose
        self.av = self.aw = 0.0
        self.a_v, self.a_w = 1 - np.exp(-dt / robot.tau_v), 1 - np.exp(-dt / robot.tau_w)
        self.ou_a = np.exp(-dt / NOISE_TAU)
        self.ou = noise_rng.standard_normal((len(self.offs), 2))
        self.wb = float(self.offs[0, 0] - self.offs[2, 0])  # wheelbase
        self.tr = float(self.offs[0, 1] - self.offs[1, 1])  # track

    def _contacts(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground height and class under the four wheels and the centre (5,) each."""
        offs, world, x, y, yaw = self.offs, self.world, self.x, self.y, self.yaw
        c, s = np.cos(yaw), np.sin(yaw)
        wx = x + c * offs[:, 0] - s * offs[:, 1]
        wy = y + s * offs[:, 0] + c * offs[:, 1]
        pts_x = np.append(wx, x)
        pts_y = np.append(wy, y)
        return world.sample(world.ground, pts_x, pts_y), world.class_at(pts_x, pts_y)

    def pose(self) -> tuple[float, float, float, float, float, float]:
        """The true pose now (x, y, z, roll, pitch, yaw): z, roll and pitch from the ground
        under the wheels, as :meth:`step` records them."""
        hz, _ = self._contacts()
        front, rear = hz[[0, 1]].mean(), hz[[2, 3]].mean()
        left, right = hz[[0, 2]].mean(), hz[[1, 3]].mean()
        return (self.x, self.y, float(hz[:4].mean()), float(np.arctan2(left - right, self.tr)),
                float(np.arctan2(rear - front, self.wb)), self.yaw)

    def step(self, u: tuple[float, float]) -> PhysicsStep:
        """Lag the command ``u`` into the actuator, read the traction under the wheels, move."""
        x, y, yaw = self.x, self.y, self.yaw
        self.av += self.a_v * (u[0] - self.av)
        self.aw += self.a_w * (u[1] - self.aw)
        av, aw = self.av, self.aw
        c, s = np.cos(yaw), np.sin(yaw)
        hz, classes = self._contacts()
        front, rear = hz[[0, 1]].mean(), hz[[2, 3]].mean()
        left, right = hz[[0, 2]].mean(), hz[[1, 3]].mean()
        slope = float((front - rear) / self.wb)  # along the heading, uphill > 0
        lx, lz = traction_law(classes[:4], av, aw, slope)
        self.ou = self.ou_a * self.ou + np.sqrt(1 - self.ou_a**2) * self.rng.standard_normal(
            self.ou.shape)
        std = NOISE_STD[classes[:4]]
        xi_x = float(np.clip(np.mean(lx + std[:, 0] * self.ou[:, 0]), *XI_CLIP))
        xi_z = float(np.clip(np.mean(lz + std[:, 1] * self.ou[:, 1]), *XI_CLIP))
        out = PhysicsStep(x, y, float(hz[:4].mean()), yaw, float(np.arctan2(left - right, self.tr)),
                          float(np.arctan2(rear - front, self.wb)), av, aw, xi_x, xi_z,
                          xi_x * av, xi_z * aw, int(classes[4]))
        dt = self.dt
        self.x = x + dt * xi_x * av * c
        self.y = y + dt * xi_x * av * s
        self.yaw = _wrap(yaw + dt * xi_z * aw)
        return out


def simulate_motion(
    world: World,
    robot: RobotModel,
    duration: float,
    seed: int | tuple[int, ...],
    physics_hz: float = 50.0,
    cmd_every: int = 5,
    start: tuple[float, float, float] | None = None,
) -> Trajectory:
    """Drive the robot through ``world`` for ``duration`` s from ``start`` (default the world's
    start pose); deterministic in ``seed`` (an int, or a tuple of ints for another drive)."""
    dt = 1.0 / physics_hz
    n = int(round(duration * physics_hz)) + 1
    seeds = [int(s) for s in (seed if isinstance(seed, tuple) else (seed,))]
    drv_rng = np.random.default_rng([*seeds, 1])
    noise_rng = np.random.default_rng([*seeds, 2])
    start = start or world.start
    driver = Driver(world, robot, drv_rng, start)
    out = {k: np.zeros(n) for k in STEP_FIELDS}
    terrain = np.zeros(n, np.uint8)
    t_cmd, v_cmds, w_cmds = [], [], []
    physics = RobotPhysics(world, robot, start, noise_rng, dt)
    u = (0.0, 0.0)
    for k in range(n):
        t = k * dt
        if k % cmd_every == 0:
            u = driver.command(t, physics.x, physics.y, physics.yaw, cmd_every * dt)
            t_cmd.append(t)
            v_cmds.append(u[0])
            w_cmds.append(u[1])
        st = physics.step(u)
        for key in STEP_FIELDS:
            out[key][k] = getattr(st, key)
        terrain[k] = st.terrain
    return Trajectory(
        t=np.arange(n) * dt, terrain=terrain, t_cmd=np.asarray(t_cmd), v_cmd=np.asarray(v_cmds),
        w_cmd=np.asarray(w_cmds), **out,
    )


def drive_start(world: World, rng: np.random.Generator) -> tuple[float, float, float]:
    """Another start pose in ``world`` for another drive of it: a point of the world's route,
    heading along it, where it has one (the park, bike path and forest loops); else an allowed
    cell at least 8 m inside the edge, heading at random (gravel, sand)."""
    route = world.route
    if route is not None:
        i = int(rng.integers(len(route)))
        d = route[(i + 1) % len(route)] - route[i]
        return float(route[i, 0]), float(route[i, 1]), float(np.arctan2(d[1], d[0]))
    x_lo, x_hi, y_lo, y_hi = world.extent
    m = world.margin + 8.0
    for _ in range(1000):
        x, y = float(rng.uniform(x_lo + m, x_hi - m)), float(rng.uniform(y_lo + m, y_hi - m))
        if world.allowed_at(x, y):
            return x, y, float(rng.uniform(-np.pi, np.pi))
    return world.start
