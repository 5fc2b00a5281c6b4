"""The six simulated environments: park, gravel, sand, bikepath, forest, mixed.

Each builder lays out a base height field and a terrain-class map; :func:`_finish` then adds the
per-class geometry (roughness, vegetation) and appearance (albedo with multi-scale variation and
grain) from :data:`ctl_data.sim.terrain.TERRAINS`.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from ctl_data.errors import ConfigError
from ctl_data.sim.terrain import DETAIL_AMPLITUDE, TERRAINS, cls
from ctl_data.sim.world import Lighting, World, blur, distance_to_polyline, fractal

ENVIRONMENTS: tuple[str, ...] = ("park", "gravel", "sand", "bikepath", "forest", "mixed")
DEFAULT_SIZE_M = 64.0
DEFAULT_RESOLUTION = 0.05


class _Grid:
    """Cell-centre coordinates of a square world centred on the origin."""

    def __init__(self, size_m: float, resolution: float) -> None:
        self.n = int(round(size_m / resolution))
        self.res = resolution
        half = (self.n - 1) * resolution / 2.0
        self.origin = (-half, -half)
        ax = (np.arange(self.n) * resolution - half).astype(np.float32)
        self.x, self.y = np.meshgrid(ax, ax)
        self.shape = (self.n, self.n)

    def noise(self, rng: np.random.Generator, scale_m: float, octaves: int = 4) -> np.ndarray:
        return fractal(rng, self.shape, self.res, scale_m, octaves)


def _loop(rng: np.random.Generator, radius: float, harmonics: list[tuple[int, float]],
          n: int = 1440, power: float = 2.0, aspect: float = 1.0) -> np.ndarray:
    """A closed smooth route: a superellipse of ``radius`` wiggled by a few harmonics."""
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = np.full(n, radius)
    for k, a in harmonics:
        r += a * np.cos(k * th + rng.uniform(0, 2 * np.pi))
    c, s = np.cos(th), np.sin(th)
    if power != 2.0:  # superellipse: rounded square
        c = np.sign(c) * np.abs(c) ** (2 / power)
        s = np.sign(s) * np.abs(s) ** (2 / power)
    return np.stack([r * c, r * s * aspect], axis=1)


def _stones(g: _Grid, rng: np.random.Generator, mask: np.ndarray, spacing: float,
            height: float) -> tuple[np.ndarray, np.ndarray]:
    """Round stones on ``mask``: (height to add, per-stone albedo factor), Voronoi from random
    seeds ``spacing`` apart on average; each stone a dome up to ``height`` m."""
    n = int(mask.sum() * g.res**2 / spacing**2)
    seeds = np.full(g.shape, 255, np.uint8)
    if n == 0:
        return np.zeros(g.shape, np.float32), np.ones(g.shape, np.float32)
    rr, cc = np.nonzero(mask)
    pick = rng.choice(len(rr), size=n, replace=len(rr) < n)
    seeds[rr[pick], cc[pick]] = 0
    dist, labels = cv2.distanceTransformWithLabels(seeds, cv2.DIST_L2, 3,
                                                   labelType=cv2.DIST_LABEL_PIXEL)
    d = dist * g.res
    radius = 0.6 * spacing
    dome = height * np.sqrt(np.clip(1.0 - (d / radius) ** 2, 0.0, 1.0))
    lab = np.asarray(labels, dtype=np.intp)
    tone = (0.75 + 0.5 * rng.random(int(lab.max()) + 1)).astype(np.float32)[lab]
    return (dome * mask).astype(np.float32), np.where(mask, tone, 1.0).astype(np.float32)


def _finish(g: _Grid, rng: np.random.Generator, env: str, base: np.ndarray, classes: np.ndarray,
            allowed: np.ndarray, lighting: Lighting, start: tuple[float, float, float],
            route: np.ndarray | None = None, route_offsets: tuple[float, ...] = (0.0,),
            water_level: float | None = None, extra_ground: np.ndarray | None = None,
            focus: tuple[str, ...] = ()) -> World:
    ground = base.astype(np.float32).copy()
    cob = classes == cls("cobbles")
    stone_h, stone_tone = _stones(g, rng, cob, 0.16, 0.06)
    ground += stone_h
    veg = np.zeros(g.shape, np.float32)
    albedo = np.zeros((*g.shape, 3), np.float32)
    tone = g.noise(rng, 3.0, 3)  # shared large-scale tone variation
    tufts = g.noise(rng, 0.12, 2)  # small-scale vegetation height variation
    detail = np.zeros(g.shape, np.float32)
    for ci in np.unique(classes):
        t = TERRAINS[int(ci)]
        m = classes == ci
        mf = blur(m.astype(np.float32), 0.05, g.res)
        rough = g.noise(rng, max(t.rough_scale, 2 * g.res), 3)
        if t.rough > 0:
            ground += (t.rough * rough) * mf
        if t.veg > 0:
            vm = blur(m.astype(np.float32), min(0.1, t.veg / 4), g.res)
            veg += t.veg * vm * (0.8 + 0.2 * np.clip(tufts, -2.0, 2.0) / 2.0)
        grain = rng.standard_normal(int(m.sum())).astype(np.float32)
        shade = 1.0 + t.color_var * np.clip(0.6 * tone[m] + 0.4 * rough[m], -2.5, 2.5)
        shade += t.speckle * 0.5 * np.clip(grain, -2.5, 2.5)
        col = np.asarray(t.color, np.float32) / 255.0
        tint = 1.0 + 0.025 * np.clip(np.stack([tone[m], -tone[m], 0.5 * rough[m]], axis=1), -2, 2)
        albedo[m] = col * np.clip(shade, 0.3, 2.0)[:, None] * tint
        detail[m] = DETAIL_AMPLITUDE[t.name]
    albedo *= stone_tone[..., None]
    if extra_ground is not None:
        ground += extra_ground
    surface = ground + veg
    if water_level is not None:
        water = ground < water_level
        classes = classes.copy()
        classes[water] = cls("water")
        surface = np.where(water, np.float32(water_level), surface)
        allowed = allowed & ~blur(water.astype(np.float32), 0.5, g.res).astype(bool)
        wc = np.asarray(TERRAINS[cls("water")].color, np.float32) / 255.0
        albedo[water] = wc * (1.0 + 0.05 * tone[water])[:, None]
    non_drive = np.isin(classes, [i for i, t in enumerate(TERRAINS) if not t.drivable])
    keep_off = cv2.dilate(non_drive.astype(np.uint8), np.ones((13, 13), np.uint8)).astype(bool)
    allowed = allowed & ~keep_off
    start = _allowed_start(g, allowed, start)
    return World(
        env=env, resolution=g.res, origin=g.origin, ground=ground.astype(np.float32),
        surface=surface.astype(np.float32), classes=classes.astype(np.uint8),
        albedo=np.clip(albedo, 0, 1).astype(np.float32), allowed=allowed, lighting=lighting,
        start=start, route=route, route_offsets=route_offsets, detail=detail, focus=focus,
    )


def _allowed_start(g: _Grid, allowed: np.ndarray,
                   start: tuple[float, float, float]) -> tuple[float, float, float]:
    """``start``, moved to the nearest allowed cell at least 8 m inside the edge if needed."""
    inner = allowed.copy()
    m = int(round(8.0 / g.res))
    inner[:m] = inner[-m:] = False
    inner[:, :m] = inner[:, -m:] = False
    c = int(round((start[0] - g.origin[0]) / g.res))
    r = int(round((start[1] - g.origin[1]) / g.res))
    if inner[r, c] or not inner.any():
        return start
    rr, cc = np.nonzero(inner)
    i = int(np.argmin((rr - r) ** 2 + (cc - c) ** 2))
    return float(g.x[rr[i], cc[i]]), float(g.y[rr[i], cc[i]]), start[2]


def _route_start(route: np.ndarray) -> tuple[float, float, float]:
    d = route[1] - route[0]
    return float(route[0, 0]), float(route[0, 1]), float(np.arctan2(d[1], d[0]))


def build_park(g: _Grid, rng: np.random.Generator) -> World:
    base = 0.5 * g.noise(rng, 22.0, 3) + 0.08 * g.noise(rng, 5.0, 2)
    route = _loop(rng, 21.0, [(2, 2.5), (3, 1.2), (5, 0.4)])
    dist = distance_to_polyline(g.shape, g.res, g.origin, route)
    trail = dist < 1.25
    flat = blur(base, 2.0, g.res)
    w = np.clip((1.8 - dist) / 0.6, 0, 1)
    base = w * flat + (1 - w) * (base - 0.02)
    classes = np.where(trail, cls("asphalt"), cls("lawn")).astype(np.uint8)
    bushes = (g.noise(rng, 2.5, 3) > 1.7) & (dist > 4.0)
    classes[bushes] = cls("bush")
    lighting = Lighting(135.0, 58.0, (1.0, 0.96, 0.88), (0.36, 0.40, 0.48))
    return _finish(g, rng, "park", base, classes, dist < 0.8, lighting, _route_start(route),
                   route, (-0.35, 0.0, 0.0, 0.35))


def build_gravel(g: _Grid, rng: np.random.Generator) -> World:
    phase = rng.uniform(0, 2 * np.pi)
    y_bank = -14.0 + 4.0 * np.sin(2 * np.pi * g.x / 55.0 + phase) + 1.5 * g.noise(rng, 15.0, 2)
    d = g.y - y_bank  # > 0: dry land
    base = np.where(d > 0, 0.05 * d, 0.12 * d) + 0.25 * g.noise(rng, 14.0, 3) * (d > 0)
    base = blur(base, 0.5, g.res) - 0.05
    classes = np.full(g.shape, cls("gravel"), np.uint8)
    classes[g.noise(rng, 7.0, 3) > 0.55] = cls("cobbles")
    classes[(d > -3.0) & (d < 5.0)] = cls("wet_gravel")
    lighting = Lighting(200.0, 35.0, (0.92, 0.94, 0.98), (0.42, 0.44, 0.50),
                        (120, 150, 185), (200, 208, 218), 50.0)
    allowed = d > 2.0
    col = g.n // 2  # start 5 m up the bank from the water line, heading along the river
    y0 = float(g.y[np.argmin(np.abs(d[:, col] - 5.0)), col])
    start = (0.0, y0, float(rng.choice([0.0, np.pi])))
    return _finish(g, rng, "gravel", base, classes, allowed, lighting, start, water_level=0.0,
                   focus=("wet_gravel", "cobbles"))


def build_sand(g: _Grid, rng: np.random.Generator) -> World:
    th = rng.uniform(0, np.pi)
    warp = 3.0 * g.noise(rng, 20.0, 2)
    s = (g.x * np.cos(th) + g.y * np.sin(th) + warp) / 13.0
    p = s - np.floor(s)
    dune = np.where(p < 0.72, p / 0.72, (1 - p) / 0.28)  # long windward, short lee side
    amp = 1.1 * (0.7 + 0.3 * g.noise(rng, 25.0, 2))
    base = blur(amp * dune ** 1.5, 0.8, g.res)
    ripple = 0.012 * np.sin(2 * np.pi * (g.x * np.cos(th + 0.3) + g.y * np.sin(th + 0.3)
                                          + 0.3 * warp) / 0.35)
    gy, gx = np.gradient(base, g.res)
    slope = np.hypot(gx, gy)
    soft = (slope > 0.10) | (base > 0.55 * amp)
    classes = np.where(soft, cls("soft_sand"), cls("firm_sand")).astype(np.uint8)
    lighting = Lighting(250.0, 28.0, (1.0, 0.93, 0.80), (0.40, 0.40, 0.46),
                        (105, 150, 220), (215, 215, 215), 80.0, exposure=0.95)
    start = (0.0, 0.0, float(rng.uniform(-np.pi, np.pi)))
    allowed = np.ones(g.shape, bool)
    return _finish(g, rng, "sand", base, classes, allowed, lighting, start,
                   extra_ground=(ripple * soft).astype(np.float32), focus=("firm_sand",))


def build_bikepath(g: _Grid, rng: np.random.Generator) -> World:
    base = 0.25 * g.noise(rng, 20.0, 3)
    route = _loop(rng, 21.0, [(2, 1.0), (4, 0.6)], power=4.0, aspect=0.85)
    dist = distance_to_polyline(g.shape, g.res, g.origin, route)
    flat = blur(base, 2.0, g.res)
    w = np.clip((3.0 - dist) / 1.0, 0, 1)
    base = w * flat + (1 - w) * base
    classes = np.full(g.shape, cls("meadow"), np.uint8)
    classes[dist < 3.6] = cls("shoulder_grass")
    classes[dist < 1.5] = cls("bike_asphalt")
    # painted lines: edges at +-1.35 m, dashed centre line (1.5 m on, 1.5 m off)
    classes[(np.abs(dist - 1.35) < 0.05)] = cls("paint")
    seg = np.linalg.norm(np.diff(route, axis=0, append=route[:1]), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    centre = np.full(g.shape, 255, np.uint8)
    px = np.round((route - np.asarray(g.origin)) / g.res).astype(np.int32)
    on = (arc % 3.0) < 1.5
    for i in np.nonzero(on)[0]:
        j = (i + 1) % len(route)
        cv2.line(centre, tuple(px[i]), tuple(px[j]), 0, 1)
    cdist = cv2.distanceTransform(centre, cv2.DIST_L2, 3) * g.res
    classes[cdist < 0.05] = cls("paint")
    lighting = Lighting(60.0, 42.0, (1.0, 0.98, 0.94), (0.38, 0.40, 0.46),
                        (100, 145, 210), (195, 205, 220), 70.0)
    return _finish(g, rng, "bikepath", base, classes, dist < 6.5, lighting, _route_start(route),
                   route, (-0.6, 0.0, 0.6, -2.4, 2.4, -4.6, 4.6, 0.0))


def build_forest(g: _Grid, rng: np.random.Generator) -> World:
    base = 0.7 * g.noise(rng, 16.0, 3) + 0.12 * g.noise(rng, 4.0, 2)
    classes = np.full(g.shape, cls("leaf_litter"), np.uint8)
    route = _loop(rng, 17.0, [(2, 3.0), (3, 2.0), (4, 0.8)])
    dist = distance_to_polyline(g.shape, g.res, g.origin, route)
    classes[dist < 0.8] = cls("dirt")
    classes[(g.noise(rng, 4.0, 3) > 0.75) & (dist > 1.2)] = cls("undergrowth")
    roots = np.zeros(g.shape, np.uint8)
    trunks = np.zeros(g.shape, np.uint8)
    n_trees = 70
    for _ in range(n_trees):
        x, y = rng.uniform(-30, 30, size=2)
        if np.min(np.hypot(route[:, 0] - x, route[:, 1] - y)) < 1.5:
            continue
        c = (int(round((x - g.origin[0]) / g.res)), int(round((y - g.origin[1]) / g.res)))
        rad = rng.uniform(0.12, 0.3)
        cv2.circle(trunks, c, int(round(rad / g.res)), 1, -1)
        for _ in range(int(rng.integers(3, 7))):
            a, ln = rng.uniform(0, 2 * np.pi), rng.uniform(1.5, 3.5)
            e = (int(round(c[0] + np.cos(a) * ln / g.res)),
                 int(round(c[1] + np.sin(a) * ln / g.res)))
            cv2.line(roots, c, e, 1, 2)
    roots_b = roots.astype(bool) & ~trunks.astype(bool)
    root_zone = cv2.dilate(roots, np.ones((9, 9), np.uint8)).astype(bool)
    classes[root_zone & (dist > 0.6)] = cls("roots")
    classes[trunks.astype(bool)] = cls("trunk")
    root_h = 0.07 * blur(roots_b.astype(np.float32), 0.04, g.res) / 0.5
    lighting = Lighting(160.0, 55.0, (0.85, 0.9, 0.7), (0.20, 0.26, 0.20),
                        (150, 175, 160), (120, 140, 120), 35.0, canopy=0.75, exposure=1.05)
    start = _route_start(route)
    return _finish(g, rng, "forest", base, classes, np.ones(g.shape, bool), lighting, start,
                   extra_ground=np.clip(root_h, 0, 0.08).astype(np.float32),
                   focus=("roots", "dirt"))


def build_mixed(g: _Grid, rng: np.random.Generator) -> World:
    base = 0.4 * g.noise(rng, 18.0, 3)
    n_cells = 60
    seeds = rng.uniform(-32, 32, size=(n_cells, 2)).astype(np.float32)
    kinds = rng.integers(0, len(TERRAINS), size=n_cells)
    warp_x = 1.5 * g.noise(rng, 6.0, 2)
    warp_y = 1.5 * g.noise(rng, 6.0, 2)
    best = np.full(g.shape, np.inf, np.float32)
    classes = np.zeros(g.shape, np.uint8)
    for (sx, sy), k in zip(seeds, kinds, strict=True):
        d = (g.x + warp_x - sx) ** 2 + (g.y + warp_y - sy) ** 2
        closer = d < best
        best[closer] = d[closer]
        classes[closer] = k
    classes[classes == cls("water")] = cls("gravel")  # water comes from the level below
    classes[classes == cls("trunk")] = cls("leaf_litter")  # trunks as scattered trees
    for _ in range(25):
        x, y = rng.uniform(-30, 30, size=2)
        c = (int(round((x - g.origin[0]) / g.res)), int(round((y - g.origin[1]) / g.res)))
        cv2.circle(classes, c, int(round(rng.uniform(0.12, 0.3) / g.res)), cls("trunk"), -1)
    base = blur(base, 0.4, g.res)
    lighting = Lighting(120.0, 48.0)
    start = (0.0, 0.0, float(rng.uniform(-np.pi, np.pi)))
    return _finish(g, rng, "mixed", base, classes, np.ones(g.shape, bool), lighting, start,
                   water_level=float(np.quantile(base, 0.05)))


BUILDERS: dict[str, Callable[[_Grid, np.random.Generator], World]] = {
    "park": build_park, "gravel": build_gravel, "sand": build_sand,
    "bikepath": build_bikepath, "forest": build_forest, "mixed": build_mixed,
}


def check_env(env: str) -> str:
    if env not in BUILDERS:
        raise ConfigError(f"unknown environment {env!r}: expected one of {', '.join(ENVIRONMENTS)}")
    return env


def build_world(env: str, seed: int, size_m: float = DEFAULT_SIZE_M,
                resolution: float = DEFAULT_RESOLUTION) -> World:
    """Build the world of ``env`` from ``seed`` (same arguments -> same arrays)."""
    check_env(env)
    rng = np.random.default_rng([int(seed), ENVIRONMENTS.index(env), 0])
    return BUILDERS[env](_Grid(size_m, resolution), rng)
