"""Typed pipeline config: what a robot is, where its data is in a bag, and every stage parameter.

A pipeline is a YAML file (see ``pipelines/``). It is validated when loaded: an unknown key or a
bad value is a :class:`~ctl_data.errors.ConfigError` naming the dotted key. Any key can be
overridden from the command line with ``--set dotted.key=value`` (the value is parsed as YAML;
the engine is :mod:`ctl_data.overrides`, shared with the train config).

Each product is handed only the sections it reads, and its cache key and provenance hash are
derived from exactly those (:mod:`ctl_data.extract.products`, :mod:`ctl_data.extract.cache`), so
changing the elevation parameters does not redo the traction stage. :func:`digest` is the one
short hash they, and :meth:`PipelineConfig.hash`, are computed with.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ctl_data.errors import ConfigError
from ctl_data.overrides import apply_overrides, validate

REPO_ROOT = Path(__file__).resolve().parent.parent
PIPELINES_DIR = REPO_ROOT / "pipelines"


class _Section(BaseModel):
    """Base of every config section: unknown keys are errors, values are validated on assignment."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


class RobotConfig(_Section):
    """Geometry and limits of the robot."""

    wheel_offsets: list[tuple[float, float]] = Field(
        default=[(0.15, 0.20), (0.15, -0.20), (-0.15, 0.20), (-0.15, -0.20)],
        description="Wheel contact points (x forward, y left) in the base frame, metres; "
        "order front-left, front-right, rear-left, rear-right.",
    )
    v_limits: tuple[float, float] = Field((0.0, 1.0), description="Forward speed limits, m/s.")
    w_limits: tuple[float, float] = Field((-0.5, 0.5), description="Yaw-rate limits, rad/s.")
    height: float = Field(0.5, gt=0, description="Robot height above ground, m (height band).")

    @field_validator("wheel_offsets")
    @classmethod
    def _four_wheels(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        if len(v) != 4:
            raise ValueError(f"expected 4 wheel offsets (FL, FR, RL, RR), got {len(v)}")
        return v

    @field_validator("v_limits", "w_limits")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if v[0] >= v[1]:
            raise ValueError(f"limits must be (low, high) with low < high, got {v}")
        return v


class FramesConfig(_Section):
    """Names of the coordinate frames."""

    odom: str = Field("odom", description="Fixed frame the odometry pose is expressed in.")
    base: str = Field("base_link", description="Robot body frame (odometry child frame).")


class TopicsConfig(_Section):
    """Where each input lives in the bag. ``null`` means the robot has no such sensor."""

    odom: str = Field("/odom", description="nav_msgs/Odometry.")
    cmd: str = Field("/cmd_vel", description="geometry_msgs/Twist or TwistStamped commands.")
    image: str | None = Field(None, description="sensor_msgs/CompressedImage or Image (RGB).")
    camera_info: str | None = Field(None, description="sensor_msgs/CameraInfo of the image.")
    cloud: str | None = Field(None, description="sensor_msgs/PointCloud2 (x, y, z[, rgb]).")
    tf_static: str | None = Field("/tf_static", description="tf2_msgs/TFMessage, static.")


class Transform(_Section):
    """A rigid transform parent -> child: translation (m) and quaternion (x, y, z, w)."""

    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)


class OdometryConfig(_Section):
    """How to read the odometry."""

    twist_frame: Literal["body", "parent"] = Field(
        "body", description="Frame of nav_msgs/Odometry twist: body (REP 105) or parent."
    )


class TractionConfig(_Section):
    """Traction EKF + RTS smoother (method.md section 1)."""

    rate_hz: float = Field(10.0, gt=0, description="Filter clock, Hz (dt = 1 / rate_hz).")
    p0: list[float] = Field(
        [0.01] * 5 + [1.0, 1.0], description="Initial covariance diagonal, 7 states."
    )
    q: list[float] = Field(
        [0.05] * 5 + [0.3, 0.3], description="Process noise diagonal, 7 states."
    )
    r: list[float] = Field([0.05] * 5, description="Odometry noise diagonal: x, y, psi, vx, wz.")
    r_xi: float = Field(10.0, gt=0, description="Noise of the dead-band pseudo-measurement.")
    deadband: float = Field(0.05, ge=0, description="|cmd| below this: traction unobservable.")
    deadband_pull: bool = Field(True, description="Inside the dead-band, pull xi towards 1.")
    zero_innovation_rows: bool = Field(
        False, description="Outside the dead-band, also apply the released code's zero-innovation "
        "traction rows (they only shrink P).",
    )
    stale_cmd_timeout: float = Field(0.5, gt=0, description="Older commands count as zero, s.")
    actuator_tau_v: float = Field(
        0.0, ge=0, description="First-order lag of the forward speed behind the command, s "
        "(0: none, as in the paper). The filter is driven by the lagged command."
    )
    actuator_tau_w: float = Field(0.0, ge=0, description="Same for the yaw rate, s.")
    walk_before_motion: bool = Field(
        True, description="Traction random-walk step before the motion step (vx_k = xi_k v_k, as "
        "the label means); false: after it, as filterpy's plain Q (vx_k = xi_(k-1) v_k)."
    )
    clip_reverse: bool = Field(True, description="Clip measured vx >= 0 (released code).")
    smoother: bool = Field(True, description="Run the RTS smoother over the EKF pass.")
    max_gap: float = Field(1.0, gt=0, description="Odometry gap (s) that splits the recording.")
    max_bad_fraction: float = Field(
        0.05, ge=0, le=1, description="Fraction of NaN/inf messages tolerated (skipped) per topic."
    )

    @field_validator("p0", "q")
    @classmethod
    def _seven(cls, v: list[float]) -> list[float]:
        if len(v) != 7 or any(x <= 0 for x in v):
            raise ValueError(f"expected 7 positive values, got {v}")
        return v

    @field_validator("r")
    @classmethod
    def _five(cls, v: list[float]) -> list[float]:
        if len(v) != 5 or any(x <= 0 for x in v):
            raise ValueError(f"expected 5 positive values, got {v}")
        return v


class GeoTravConfig(_Section):
    """Analytic geometric traversability (slope, step, roughness)."""

    window: int = Field(3, description="Side of the square window (cells), odd.")
    slope_crit: float = Field(0.6, gt=0, description="Slope (rad) at which geo_trav reaches 0.")
    step_crit: float = Field(0.25, gt=0, description="Step height (m) at which geo_trav is 0.")
    rough_crit: float = Field(0.08, gt=0, description="Roughness (m) at which geo_trav is 0.")
    weights: tuple[float, float, float] = Field(
        (0.4, 0.3, 0.3), description="Weights of slope, step, roughness penalties."
    )

    @field_validator("window")
    @classmethod
    def _odd_window(cls, v: int) -> int:
        if v < 3 or v % 2 == 0:
            raise ValueError(f"window must be an odd number of cells >= 3, got {v}")
        return v

    @field_validator("weights")
    @classmethod
    def _weights(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if min(v) < 0 or sum(v) <= 0:
            raise ValueError(f"weights must be >= 0 with a positive sum, got {v}")
        return v


class ElevationConfig(_Section):
    """Elevation grid map (method.md section 2)."""

    resolution: float = Field(0.25, gt=0, description="Cell size, m.")
    size: float = Field(20.0, gt=0, description="Side of the rolling window, m.")
    min_range: float = Field(0.3, ge=0, description="Drop points closer than this to the sensor.")
    max_range: float = Field(8.0, gt=0, description="Drop points farther than this.")
    height_band: tuple[float, float] = Field(
        (-2.0, 1.0), description="Keep points with base-frame z in this band, m."
    )
    voxel_size: float = Field(0.05, ge=0, description="Voxel down-sampling size, m (0: off).")
    voxel_min_points: int = Field(30000, ge=0, description="Down-sample clouds larger than this.")
    noise_model: Literal["stereo", "lidar"] = Field(
        "stereo", description="Point noise: stereo s2 = a + b r^2, lidar s2 = a + b r."
    )
    noise_a: float = Field(1e-4, ge=0, description="Variance constant term, m^2.")
    noise_b: float = Field(4e-4, ge=0, description="Variance range term: s2 = a + b r^2.")
    outlier_sigma: float = Field(2.5, gt=0, description="Mahalanobis gate on cell height.")
    max_variance: float = Field(0.01, gt=0, description="is_valid needs variance below this.")
    outlier_variance: float = Field(
        0.01, ge=0, description="Added to a cell's variance when most of one cloud's points in it "
        "are outliers, so the map can follow a real height change, m^2.",
    )
    drift_variance: float = Field(
        0.0, ge=0, description="Added per second to every observed cell's variance (0: off), m^2/s."
    )
    geo_trav: GeoTravConfig = Field(default_factory=GeoTravConfig)


class EncoderTrainingConfig(_Section):
    """How `ctl-train encoder` samples patch tokens from bags and fits the latent encoder."""

    every_k: int = Field(5, ge=1, description="Use every k-th image of each bag.")
    tokens_per_image: int = Field(64, ge=1, description="Patch tokens drawn from each image.")
    max_tokens: int = Field(100_000, ge=16, description="Token reservoir size (bounds memory).")
    epochs: int = Field(30, ge=1, description="Autoencoder epochs over the token sample.")
    batch_size: int = Field(512, ge=1, description="Autoencoder mini-batch, tokens.")
    lr: float = Field(1e-3, gt=0, description="Adam learning rate (cosine-annealed).")
    val_fraction: float = Field(0.1, gt=0, lt=1, description="Held-out tokens for the error.")
    seed: int = Field(0, description="Seed of token sampling, split and training.")


class VisualConfig(_Section):
    """DINOv2 features compressed to a few latent dimensions (method.md section 2)."""

    backbone: Literal["dinov2_vits14", "dinov2_vits14_reg", "random-vit"] = Field(
        "dinov2_vits14_reg", description="Backbone; random-vit = seeded random init, for tests."
    )
    weights: str | None = Field(
        None, description="Local Hugging Face snapshot folder or Meta .pth of the backbone."
    )
    encoder: str | None = Field(None, description="Folder of a trained latent encoder.")
    latent_dim: int = Field(3, ge=1, description="Latent dimensions p.")
    image_size: tuple[int, int] = Field((224, 308), description="Backbone input (H, W), /14.")
    batch_size: int = Field(4, ge=1, description="Images per backbone batch.")
    num_threads: int = Field(2, ge=1, description="torch.set_num_threads for the backbone.")
    precision: Literal["fp32", "bf16", "auto"] = Field(
        "fp32", description="Backbone arithmetic: fp32, bf16 (autocast: matrix products in "
        "bfloat16, norms and softmax in fp32), or auto = bf16 where the CPU has native bfloat16 "
        "(AVX512_BF16 or AMX), fp32 elsewhere. The precision used is recorded in the outputs."
    )
    fusion: Literal["exponential", "mean"] = Field("exponential", description="Cell fusion.")
    alpha: float = Field(0.3, gt=0, le=1, description="Weight of a new latent (exponential).")
    seed: int = Field(0, description="Seed of the random-vit backbone.")
    rate_hz: float = Field(
        2.0, gt=0, description="Images per second through the backbone (the clouds in between "
        "update the elevation only); at 1 m/s, 2 Hz still sees every cell several times."
    )
    encoder_training: EncoderTrainingConfig = Field(default_factory=EncoderTrainingConfig)

    @field_validator("image_size")
    @classmethod
    def _multiple_of_14(cls, v: tuple[int, int]) -> tuple[int, int]:
        if v[0] % 14 or v[1] % 14 or min(v) <= 0:
            raise ValueError(f"image_size must be positive multiples of 14, got {v}")
        return v


class SnapshotConfig(_Section):
    """Local submaps stored for wheel-contact lookup."""

    rate_hz: float = Field(2.0, gt=0, description="Snapshot rate, Hz.")
    size: float = Field(3.0, gt=0, description="Side of the square submap, m.")


class ContactConfig(_Section):
    """Wheel-contact samples (method.md section 3)."""

    layers: list[str] = Field(
        ["geo_trav", "feat_0", "feat_1", "feat_2"], description="Layers read at each wheel."
    )
    state_inputs: list[Literal["vx", "wz", "v_cmd", "w_cmd"]] = Field(
        ["vx", "wz", "v_cmd", "w_cmd"], description="State input v (paper: [vx, wz])."
    )
    window: float = Field(
        10.0, gt=0, description="Association window, s: a state at t pairs with a snapshot at s "
        "when t is within this long of s, on the side given by `association`.",
    )
    association: Literal["history", "lookahead", "both"] = Field(
        "history", description="history: each snapshot with the states of the window before it "
        "(t in [s - window, s]; the paper and released code: the trajectory history is projected "
        "into each stored map); lookahead: t in [s, s + window] (the map the robot had before it "
        "drove there); both: |t - s| <= window.",
    )
    require_next_valid: bool = Field(True, description="Also need the next state's wheels valid.")
    label: Literal["smoothed", "filtered"] = Field("smoothed", description="Which xi is the label.")

    @field_validator("layers", "state_inputs")
    @classmethod
    def _nonempty_unique(cls, v: list[str]) -> list[str]:
        if not v or len(set(v)) != len(v):
            raise ValueError(f"expected a non-empty list without repeats, got {v}")
        return v


class DatasetConfig(_Section):
    """Splitting extracted samples into a dataset."""

    split: Literal["block", "random"] = Field("block", description="block = time blocks per bag.")
    fractions: tuple[float, float, float] = Field((0.8, 0.1, 0.1), description="train/val/test.")
    block_seconds: float = Field(10.0, gt=0, description="Length of a time block, s.")
    guard_seconds: float = Field(
        1.0, ge=0, description="block mode: drop samples whose state is this close to a boundary "
        "with a block of another split, s (near-identical neighbours must not leak).",
    )
    seed: int = Field(0, description="Seed of the split.")

    @field_validator("fractions")
    @classmethod
    def _sum_one(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if abs(sum(v) - 1.0) > 1e-6 or min(v) < 0:
            raise ValueError(f"fractions must be >= 0 and sum to 1, got {v}")
        return v


class PipelineConfig(_Section):
    """A whole pipeline: one robot, its bag layout, every stage."""

    name: str = Field("pipeline", description="Human name of this pipeline.")
    robot: RobotConfig = Field(default_factory=RobotConfig)
    frames: FramesConfig = Field(default_factory=FramesConfig)
    topics: TopicsConfig = Field(default_factory=TopicsConfig)
    extrinsics: dict[str, Transform] = Field(
        default_factory=dict,
        description="Base -> sensor-frame transforms by child frame name, used when the bag has "
        "no tf_static for that frame.",
    )
    odometry: OdometryConfig = Field(default_factory=OdometryConfig)
    traction: TractionConfig = Field(default_factory=TractionConfig)
    elevation: ElevationConfig = Field(default_factory=ElevationConfig)
    visual: VisualConfig = Field(default_factory=VisualConfig)
    snapshots: SnapshotConfig = Field(default_factory=SnapshotConfig)
    contacts: ContactConfig = Field(default_factory=ContactConfig)
    dataset: DatasetConfig = Field(default_factory=DatasetConfig)

    @model_validator(mode="after")
    def _consistent(self) -> PipelineConfig:
        if self.elevation.max_range <= self.elevation.min_range:
            raise ValueError("elevation.max_range must exceed elevation.min_range")
        return self

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict of every value (defaults included)."""
        return self.model_dump(mode="json")

    def hash(self) -> str:
        """Hash of the whole resolved config (short hex)."""
        return digest(self.to_dict())


def digest(obj: Any, default: Callable[[Any], Any] | None = None) -> str:
    """The project's short hash of a JSON-able value: the first 16 hex digits of the sha256 of
    its compact JSON with sorted keys. ``default`` is handed to :func:`json.dumps` for values
    JSON cannot write (e.g. ``str``). Config, provenance and cache hashes all use it, so the
    same content hashes the same wherever it is hashed."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=default)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def section_hash(cfg: PipelineConfig, sections: Iterable[str]) -> str:
    """Hash of the named top-level sections only, as a product handed exactly those (plain)
    sections hashes them; not itself a cache key (those come from :mod:`ctl_data.extract.cache`).
    Kept as the reference the tests hold the products' provenance hashes to, and to compare two
    configs section by section."""
    d = cfg.to_dict()
    return digest({s: d[s] for s in sorted(sections)})


def resolve_pipeline_path(path: str | Path | None) -> Path:
    """A pipeline path as given, or a name in ``pipelines/`` (``sim`` -> pipelines/sim.yaml)."""
    if path is None:
        return PIPELINES_DIR / "sim.yaml"
    p = Path(path)
    if p.exists():
        return p
    named = PIPELINES_DIR / f"{path}.yaml"
    if named.exists():
        return named
    raise ConfigError(f"pipeline {str(path)!r} not found (neither a file nor a name in "
                      f"{PIPELINES_DIR})")


def load_pipeline(
    path: str | Path | None = None, overrides: Sequence[str] | dict[str, Any] = ()
) -> PipelineConfig:
    """Load and validate a pipeline YAML, applying ``--set`` overrides first."""
    p = resolve_pipeline_path(path)
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f"pipeline {p}: cannot read: {err}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"pipeline {p}: top level must be a mapping")
    return pipeline_from_dict(data, overrides, source=str(p))


def pipeline_from_dict(
    data: dict[str, Any],
    overrides: Sequence[str] | dict[str, Any] = (),
    source: str = "pipeline",
) -> PipelineConfig:
    """Validate a pipeline given as a dict (e.g. the copy stored beside a dataset)."""
    data = json.loads(json.dumps(data))  # deep copy, plain types
    apply_overrides(data, overrides, PipelineConfig)
    return validate(PipelineConfig, data, source)
