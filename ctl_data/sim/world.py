"""A simulated world: height fields, terrain-class map, baked appearance, lighting.

Grid convention (also written into ``<bag>.truth.npz``): cell ``[r, c]`` of every map is the
world point ``x = origin[0] + c * resolution``, ``y = origin[1] + r * resolution``; heights are
interpolated bilinearly between cell centres, classes are read at the nearest cell. The world
frame is the odometry frame ``odom`` (z up).

- ``ground``: the height the wheels feel (terrain + stones, roots, ripples).
- ``surface``: the height the camera sees: ground + vegetation (grass, undergrowth, trunks), and
  the flat water surface over submerged ground.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ctl_data.sim.terrain import CLASS_NAMES, TERRAINS

_REMAP_COLS = 1024  # cv2.remap needs dst dims < 32767: sample in rows of this many points
DETAIL_RES = 0.01  # m per texel of the tiling grain texture


@dataclass(frozen=True)
class Lighting:
    """Per-environment lighting, baked into the texture (sun + ambient) and used for the sky."""

    sun_azimuth_deg: float = 135.0
    sun_elevation_deg: float = 50.0
    sun_rgb: tuple[float, float, float] = (1.0, 0.97, 0.9)
    ambient_rgb: tuple[float, float, float] = (0.35, 0.38, 0.45)
    sky_zenith: tuple[int, int, int] = (90, 140, 215)
    sky_horizon: tuple[int, int, int] = (190, 210, 230)
    haze_m: float = 60.0  # distance at which ~63 % of the colour is haze
    canopy: float = 0.0  # 0: open sky; > 0: dappled shade from a canopy (forest)
    exposure: float = 1.0

    @property
    def sun_dir(self) -> np.ndarray:
        az, el = np.radians(self.sun_azimuth_deg), np.radians(self.sun_elevation_deg)
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


@dataclass
class World:
    """Everything the driver, the physics and the renderer need about one environment."""

    env: str
    resolution: float
    origin: tuple[float, float]
    ground: np.ndarray  # (H, W) float32, m
    surface: np.ndarray  # (H, W) float32, m
    classes: np.ndarray  # (H, W) uint8, index into CLASS_NAMES
    albedo: np.ndarray  # (H, W, 3) float32 in [0, 1], unlit
    allowed: np.ndarray  # (H, W) bool: where the driver may take the robot
    lighting: Lighting
    start: tuple[float, float, float]  # x, y, yaw
    route: np.ndarray | None = None  # (K, 2) closed polyline the driver follows, or None: roam
    route_offsets: tuple[float, ...] = (0.0,)  # lateral offsets (m) the driver picks from
    margin: float = 6.0  # keep the robot this far from the world edge, m
    detail: np.ndarray | None = None  # (H, W) float32 amplitude of the fine grain texture
    focus: tuple[str, ...] = ()  # classes the roaming driver picks a third of its goals on
    lit: np.ndarray = field(init=False, repr=False)  # (H, W, 4): lit colour + detail amplitude

    def __post_init__(self) -> None:
        amp = self.detail if self.detail is not None else np.zeros(self.shape, np.float32)
        self.lit = np.concatenate([bake_lighting(self), amp[..., None]], axis=2)

    # -- geometry ------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        h, w = self.ground.shape
        return int(h), int(w)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """x_min, x_max, y_min, y_max of the cell centres."""
        h, w = self.shape
        x0, y0 = self.origin
        return x0, x0 + (w - 1) * self.resolution, y0, y0 + (h - 1) * self.resolution

    def to_cells(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World x, y -> fractional column, row."""
        return (x - self.origin[0]) / self.resolution, (y - self.origin[1]) / self.resolution

    def sample(self, grid: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear lookup of ``grid`` (H, W[, C]) at world points (any shape); edges clamp."""
        c, r = self.to_cells(np.asarray(x, np.float64), np.asarray(y, np.float64))
        return sample_cells(grid, c.astype(np.float32), r.astype(np.float32))

    def class_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        c, r = self.to_cells(np.asarray(x, np.float64), np.asarray(y, np.float64))
        h, w = self.shape
        ci = np.clip(np.rint(c).astype(np.int64), 0, w - 1)
        ri = np.clip(np.rint(r).astype(np.int64), 0, h - 1)
        return self.classes[ri, ci]

    def allowed_at(self, x: float, y: float) -> bool:
        x_lo, x_hi, y_lo, y_hi = self.extent
        m = self.margin
        if not (x_lo + m <= x <= x_hi - m and y_lo + m <= y <= y_hi - m):
            return False
        c, r = self.to_cells(np.float64(x), np.float64(y))
        return bool(self.allowed[int(round(float(r))), int(round(float(c)))])

    def truth_arrays(self) -> dict[str, np.ndarray]:
        """What goes into ``<bag>.truth.npz``."""
        return {
            "env": np.array(self.env),
            "ground": self.ground,
            "surface": self.surface,
            "height": self.surface,
            "classes": self.classes,
            "class_names": np.array(CLASS_NAMES),
            "drivable": np.array([t.drivable for t in TERRAINS]),
            "resolution": np.array(self.resolution),
            "origin": np.array(self.origin, dtype=np.float64),
            "allowed": self.allowed,
            "route": self.route if self.route is not None else np.zeros((0, 2)),
        }


def sample_cells(grid: np.ndarray, c: np.ndarray, r: np.ndarray,
                 border: int = cv2.BORDER_REPLICATE) -> np.ndarray:
    """Bilinear lookup at fractional cells (float32 arrays of one shape) with cv2.remap."""
    shape = c.shape
    n = c.size
    rows = max(1, -(-n // _REMAP_COLS))
    cm = np.empty(rows * _REMAP_COLS, np.float32)
    rm = np.empty(rows * _REMAP_COLS, np.float32)
    cm[:n] = c.reshape(-1)
    rm[:n] = r.reshape(-1)
    cm[n:] = 0.0
    rm[n:] = 0.0
    out = cv2.remap(grid, cm.reshape(rows, _REMAP_COLS), rm.reshape(rows, _REMAP_COLS),
                    cv2.INTER_LINEAR, borderMode=border)
    tail = grid.shape[2:]
    return out.reshape((-1, *tail))[:n].reshape(shape + tail)


def bake_lighting(world: World) -> np.ndarray:
    """Albedo x (ambient + sun * max(0, n . sun) * canopy shade) -> lit colour (H, W, 3)."""
    lt = world.lighting
    gy, gx = np.gradient(world.surface.astype(np.float32), world.resolution)
    # Limit very steep walls (trunks, bushes) so they shade like a rough vertical surface.
    norm = np.sqrt(gx * gx + gy * gy + 1.0)
    s = lt.sun_dir.astype(np.float32)
    diffuse = np.clip((-gx * s[0] - gy * s[1] + s[2]) / norm, 0.0, 1.0)
    if lt.canopy > 0:
        rng = np.random.default_rng(12345)
        shade = fractal(rng, world.shape, world.resolution, 2.5, octaves=3)
        diffuse = diffuse * np.clip(0.5 + (shade - 0.2) * 1.2, 1 - lt.canopy, 1.0)
    light = np.asarray(lt.ambient_rgb, np.float32) + np.asarray(lt.sun_rgb, np.float32) * (
        diffuse[..., None]
    )
    lit = world.albedo * light * lt.exposure
    water = world.classes == CLASS_NAMES.index("water")
    if water.any():
        sky = np.asarray(lt.sky_horizon, np.float32) / 255.0
        lit[water] = 0.45 * world.albedo[water] + 0.55 * sky * lt.exposure
    return np.clip(lit, 0.0, 1.0).astype(np.float32)


def grain_texture(size: int = 256) -> np.ndarray:
    """A seamless (tiling) grain texture in [-1, 1], 1 cm texels: pebbles, blades, specks."""
    rng = np.random.default_rng(7)
    out = np.zeros((size, size), np.float32)
    for cells, amp in ((size // 8, 0.5), (size // 4, 0.35), (size, 0.25)):
        g = rng.standard_normal((cells, cells)).astype(np.float32)
        tiled = np.tile(g, (3, 3))
        up = cv2.resize(tiled, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
        out += amp * up[size : 2 * size, size : 2 * size]
    out /= float(np.abs(out).max())
    return out


# -- procedural fields ---------------------------------------------------------------------------
def fractal(
    rng: np.random.Generator,
    shape: tuple[int, int],
    resolution: float,
    scale_m: float,
    octaves: int = 4,
    persistence: float = 0.5,
) -> np.ndarray:
    """Smooth random field of unit std: octaves of bicubically up-sampled white noise."""
    h, w = shape
    out = np.zeros(shape, np.float32)
    amp, scale = 1.0, scale_m
    for _ in range(octaves):
        cells_y = max(2, int(round(h * resolution / scale)) + 2)
        cells_x = max(2, int(round(w * resolution / scale)) + 2)
        g = rng.standard_normal((cells_y, cells_x)).astype(np.float32)
        out += amp * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        amp *= persistence
        scale /= 2.0
        if scale < 1.5 * resolution:
            break
    std = float(out.std())
    return out / std if std > 0 else out


def distance_to_polyline(
    shape: tuple[int, int], resolution: float, origin: tuple[float, float], pts: np.ndarray,
    closed: bool = True,
) -> np.ndarray:
    """Distance (m) from each cell to a polyline given in world coordinates."""
    mask = np.full(shape, 255, np.uint8)
    px = np.round((pts - np.asarray(origin)) / resolution * 16).astype(np.int32)
    cv2.polylines(mask, [px.reshape(-1, 1, 2)], closed, 0, 1, cv2.LINE_8, shift=4)
    d = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return d.astype(np.float32) * resolution


def blur(a: np.ndarray, sigma_m: float, resolution: float) -> np.ndarray:
    s = max(sigma_m / resolution, 0.3)
    return cv2.GaussianBlur(a.astype(np.float32), (0, 0), s, borderType=cv2.BORDER_REFLECT)
