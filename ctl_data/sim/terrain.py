"""Terrain classes of the simulator: look, geometry and the traction law of each.

Every class has one row in :data:`TERRAINS`. The traction law of a wheel on class ``c`` is

    xi_x = kx0 - kxv * v - kxw * |w| - kxs * s          (s = slope along the heading, uphill > 0)
    xi_z = kz0 - kzv * v - kzw * |w| - kzs * |s|

plus an Ornstein-Uhlenbeck noise per wheel (std ``sx`` / ``sz``, time constant 0.4 s); the
robot's traction is the mean over its four wheels, clipped to [0.05, 1.3]. ``v`` and ``w`` are the
actuator's (lagged) forward speed and yaw rate. The table is printed in ``docs/simulator.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Terrain:
    """One terrain class."""

    name: str
    color: tuple[int, int, int]  # mean albedo, RGB
    color_var: float  # relative albedo variation (multi-scale noise)
    speckle: float  # per-cell albedo speckle (grain: pebbles, leaves)
    rough: float  # geometric roughness added to the ground, m (std)
    rough_scale: float  # correlation length of the roughness, m
    veg: float  # vegetation height above the ground (seen, not felt), m
    kx: tuple[float, float, float, float]  # kx0, kxv, kxw, kxs
    kz: tuple[float, float, float, float]  # kz0, kzv, kzw, kzs
    sx: float  # noise std of xi_x per wheel
    sz: float  # noise std of xi_z per wheel
    drivable: bool = True


TERRAINS: tuple[Terrain, ...] = (
    # --- park ---------------------------------------------------------------------------------
    Terrain("asphalt", (92, 92, 96), 0.08, 0.10, 0.002, 0.1, 0.0,
            (0.98, 0.02, 0.05, 0.5), (0.82, 0.05, 0.10, 0.0), 0.02, 0.03),
    Terrain("lawn", (70, 128, 48), 0.20, 0.25, 0.005, 0.3, 0.06,
            (0.85, 0.10, 0.10, 1.0), (0.55, 0.05, 0.20, 0.2), 0.06, 0.08),
    Terrain("bush", (38, 78, 34), 0.25, 0.35, 0.05, 0.3, 0.9,
            (0.30, 0.10, 0.10, 1.0), (0.30, 0.05, 0.10, 0.0), 0.10, 0.10, drivable=False),
    # --- river gravel ---------------------------------------------------------------------------
    Terrain("gravel", (150, 140, 124), 0.12, 0.30, 0.008, 0.05, 0.0,
            (0.88, 0.12, 0.10, 0.8), (0.70, 0.10, 0.20, 0.3), 0.05, 0.07),
    Terrain("cobbles", (118, 114, 108), 0.22, 0.45, 0.03, 0.12, 0.0,
            (0.70, 0.20, 0.15, 1.0), (0.52, 0.10, 0.30, 0.3), 0.12, 0.12),
    Terrain("wet_gravel", (96, 90, 80), 0.12, 0.30, 0.010, 0.06, 0.0,
            (0.74, 0.15, 0.15, 1.2), (0.88, 0.05, 0.10, 0.3), 0.08, 0.10),
    Terrain("water", (52, 78, 92), 0.06, 0.02, 0.0, 0.2, 0.0,
            (0.20, 0.0, 0.0, 0.0), (0.20, 0.0, 0.0, 0.0), 0.10, 0.10, drivable=False),
    # --- sand -----------------------------------------------------------------------------------
    Terrain("firm_sand", (196, 172, 130), 0.08, 0.10, 0.004, 0.3, 0.0,
            (0.86, 0.15, 0.10, 1.5), (0.66, 0.10, 0.20, 0.4), 0.05, 0.06),
    Terrain("soft_sand", (222, 196, 148), 0.06, 0.06, 0.008, 0.3, 0.0,
            (0.62, 0.28, 0.20, 2.5), (0.42, 0.10, 0.30, 0.6), 0.10, 0.10),
    # --- bike path ------------------------------------------------------------------------------
    Terrain("bike_asphalt", (128, 76, 70), 0.06, 0.08, 0.002, 0.1, 0.0,
            (0.99, 0.01, 0.03, 0.4), (0.90, 0.03, 0.05, 0.0), 0.015, 0.02),
    Terrain("paint", (235, 235, 228), 0.04, 0.03, 0.001, 0.1, 0.0,
            (0.95, 0.03, 0.05, 0.4), (1.00, 0.02, 0.05, 0.0), 0.02, 0.03),
    Terrain("shoulder_grass", (128, 140, 62), 0.20, 0.25, 0.008, 0.3, 0.04,
            (0.82, 0.12, 0.10, 1.0), (0.60, 0.05, 0.20, 0.2), 0.07, 0.08),
    Terrain("meadow", (96, 120, 52), 0.25, 0.30, 0.02, 0.5, 0.15,
            (0.65, 0.20, 0.15, 1.2), (0.45, 0.10, 0.20, 0.3), 0.10, 0.10),
    # --- forest ---------------------------------------------------------------------------------
    Terrain("dirt", (104, 80, 56), 0.12, 0.15, 0.01, 0.2, 0.0,
            (0.90, 0.08, 0.10, 0.8), (0.75, 0.05, 0.15, 0.2), 0.04, 0.05),
    Terrain("leaf_litter", (150, 96, 44), 0.25, 0.45, 0.015, 0.2, 0.02,
            (0.78, 0.12, 0.10, 1.2), (0.86, 0.05, 0.10, 0.3), 0.08, 0.10),
    Terrain("roots", (74, 52, 36), 0.20, 0.30, 0.03, 0.15, 0.0,
            (0.72, 0.25, 0.10, 1.0), (0.60, 0.10, 0.20, 0.3), 0.15, 0.12),
    Terrain("undergrowth", (44, 84, 36), 0.30, 0.40, 0.03, 0.3, 0.25,
            (0.55, 0.20, 0.20, 1.0), (0.40, 0.10, 0.20, 0.3), 0.12, 0.12),
    Terrain("trunk", (82, 66, 54), 0.15, 0.20, 0.0, 0.2, 3.0,
            (0.05, 0.0, 0.0, 0.0), (0.05, 0.0, 0.0, 0.0), 0.0, 0.0, drivable=False),
)

# Fine detail (1 cm grain texture) amplitude per class, applied near the camera.
DETAIL_AMPLITUDE: dict[str, float] = {
    "asphalt": 0.18, "lawn": 0.45, "bush": 0.5, "gravel": 0.5, "cobbles": 0.35,
    "wet_gravel": 0.4, "water": 0.05, "firm_sand": 0.12, "soft_sand": 0.08,
    "bike_asphalt": 0.15, "paint": 0.06, "shoulder_grass": 0.45, "meadow": 0.55, "dirt": 0.3,
    "leaf_litter": 0.55, "roots": 0.35, "undergrowth": 0.55, "trunk": 0.3,
}

CLASS_NAMES: tuple[str, ...] = tuple(t.name for t in TERRAINS)
CLASS_INDEX: dict[str, int] = {n: i for i, n in enumerate(CLASS_NAMES)}

# Law coefficients as arrays indexed by class, for vectorised evaluation.
_KX = np.array([t.kx for t in TERRAINS], dtype=np.float64)
_KZ = np.array([t.kz for t in TERRAINS], dtype=np.float64)
NOISE_STD = np.array([(t.sx, t.sz) for t in TERRAINS], dtype=np.float64)
NOISE_TAU = 0.4  # s, correlation time of the per-wheel traction noise
XI_CLIP = (0.05, 1.3)


def cls(name: str) -> int:
    """Index of a terrain class by name."""
    return CLASS_INDEX[name]


def traction_law(
    classes: np.ndarray, v: float | np.ndarray, w: float | np.ndarray,
    slope: float | np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free traction (xi_x, xi_z) of wheels on ``classes`` (any shape); ``v``, ``w`` and
    ``slope`` are scalars or arrays that broadcast against ``classes``."""
    kx = _KX[classes]
    kz = _KZ[classes]
    aw = abs(w)
    xi_x = kx[..., 0] - kx[..., 1] * v - kx[..., 2] * aw - kx[..., 3] * slope
    xi_z = kz[..., 0] - kz[..., 1] * v - kz[..., 2] * aw - kz[..., 3] * abs(slope)
    return xi_x, xi_z


def law_table_markdown() -> str:
    """The table of traction laws, as written in docs/simulator.md (a test keeps them equal)."""
    rows = [
        "| class | kx0 | kxv | kxw | kxs | kz0 | kzv | kzw | kzs | sx | sz | driven |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for t in TERRAINS:
        vals = " | ".join(f"{v:.2f}" for v in (*t.kx, *t.kz)) + f" | {t.sx:.3f} | {t.sz:.3f}"
        rows.append(f"| {t.name} | {vals} | {'yes' if t.drivable else 'no'} |")
    return "\n".join(rows)
