"""Start/goal pairs on the asphalt of the park whose straight line crosses grass.

The park (:func:`ctl_data.sim.environments.build_park`) is an asphalt trail (2.5 m wide) around a
lawn; while recording the robot stays within 0.8 m of the trail's centre line, so the lawn is
seen but never driven: out of distribution. A pair is two points of that centre line
``arc_min..arc_max`` metres apart along it, whose straight segment has at least ``min_grass``
metres on an OoD class (the simulator's class map says which cells are grass), reaches at least
``min_depth`` metres into it (distance from the nearest cell of another class), and crosses
nothing that cannot be driven. The start heading is the trail's, towards the goal. Pair ``i``
of seed ``s`` is drawn from ``default_rng([s, i, 15])``: the same pairs for every method.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ctl_data.errors import ConfigError
from ctl_data.nav.config import ScenarioConfig
from ctl_data.sim.terrain import CLASS_NAMES, TERRAINS
from ctl_data.sim.world import World

MAX_DRAWS = 2000


@dataclass(frozen=True)
class Scenario:
    """One start/goal pair."""

    index: int
    start: tuple[float, float, float]  # x, y, yaw
    goal: tuple[float, float]
    route_m: float  # distance along the trail
    straight_m: float
    grass_m: float  # metres of the straight line on OoD classes
    depth_m: float  # how far the straight line reaches into them
    time_limit: float  # s

    def to_dict(self) -> dict[str, object]:
        return {"index": self.index, "start": list(self.start), "goal": list(self.goal),
                "route_m": round(self.route_m, 3), "straight_m": round(self.straight_m, 3),
                "grass_m": round(self.grass_m, 3), "depth_m": round(self.depth_m, 3),
                "time_limit_s": round(self.time_limit, 3)}


def ood_indices(names: list[str]) -> np.ndarray:
    unknown = [n for n in names if n not in CLASS_NAMES]
    if unknown:
        raise ConfigError(f"nav.scenario.ood_classes: unknown class(es) {', '.join(unknown)} "
                          f"(the simulator's: {', '.join(CLASS_NAMES)})")
    return np.array([CLASS_NAMES.index(n) for n in names])


def line_classes(world: World, a: np.ndarray, b: np.ndarray, step: float = 0.05
                 ) -> tuple[np.ndarray, float]:
    """Classes at points every ``step`` m on the segment a -> b, and the segment's length."""
    length = float(np.hypot(*(b - a)))
    n = max(2, int(np.ceil(length / step)) + 1)
    s = np.linspace(0.0, 1.0, n)
    pts = a[None, :] + s[:, None] * (b - a)[None, :]
    return world.class_at(pts[:, 0], pts[:, 1]), length


def ood_depth(world: World, ood: np.ndarray) -> np.ndarray:
    """Per world cell: distance (m) into the OoD region (0 outside it)."""
    mask = np.isin(world.classes, ood).astype(np.uint8)
    d: np.ndarray = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return d.astype(np.float32) * np.float32(world.resolution)


def make_scenarios(world: World, cfg: ScenarioConfig, n: int, seed: int) -> list[Scenario]:
    """``n`` pairs (module docstring); ConfigError when the world has no trail or no pair."""
    if world.route is None:
        raise ConfigError(f"navigation scenarios need a trail: environment {world.env!r} has "
                          "none (use --env park)")
    if cfg.arc_min > cfg.arc_max:
        raise ConfigError(f"nav.scenario.arc_min {cfg.arc_min} > arc_max {cfg.arc_max}")
    ood = ood_indices(cfg.ood_classes)
    undrivable = np.array([i for i, t in enumerate(TERRAINS) if not t.drivable])
    depth = ood_depth(world, ood)
    route = world.route
    seg = np.linalg.norm(np.diff(route, axis=0, append=route[:1]), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])  # arc[i]: distance from route[0] to route[i]
    total = float(arc[-1])
    out = []
    for i in range(n):
        rng = np.random.default_rng([int(seed), i, 15])
        for _ in range(MAX_DRAWS):
            a = int(rng.integers(len(route)))
            length = float(rng.uniform(cfg.arc_min, cfg.arc_max))
            sign = 1 if rng.uniform() < 0.5 else -1
            target = (arc[a] + sign * length) % total
            b = int(np.argmin(np.abs(arc[:-1] - target)))
            p, q = route[a], route[b]
            classes, straight = line_classes(world, p, q)
            grass = float(np.isin(classes, ood).mean() * straight)
            if grass < cfg.min_grass or np.isin(classes, undrivable).any():
                continue
            s = np.linspace(0.0, 1.0, 64)[:, None]
            pts = p[None, :] + s * (q - p)[None, :]
            deep = float(world.sample(depth, pts[:, 0], pts[:, 1]).max())
            if deep < cfg.min_depth:
                continue
            nxt = route[(a + sign) % len(route)]
            yaw = float(np.arctan2(nxt[1] - p[1], nxt[0] - p[0]))
            limit = cfg.time_base + cfg.time_per_m * straight
            out.append(Scenario(i, (float(p[0]), float(p[1]), yaw), (float(q[0]), float(q[1])),
                                length, straight, grass, deep, limit))
            break
        else:
            raise ConfigError(f"no start/goal pair on the trail of {world.env!r} crosses "
                              f"{cfg.min_grass} m of {', '.join(cfg.ood_classes)} "
                              f"({cfg.min_depth} m deep) within {cfg.arc_min}..{cfg.arc_max} m "
                              "(nav.scenario.*)")
    return out
