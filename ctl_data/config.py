"""Typed pipeline config: what a robot is, where its data is in a bag, and every stage parameter.

A pipeline is a YAML file (the shipped ones are ``pipelines/*.yaml``), found, read and
validated by :mod:`ctl_data.pipeline_file`: an unknown key or a bad value is a
:class:`~ctl_data.errors.ConfigError` naming the dotted key. Any key can be overridden from the
command line with ``--set dotted.key=value`` (the value is parsed as YAML; the engine is
:mod:`ctl_data.overrides`, shared with the train config).

Each product is handed only the sections it reads, and its cache key and provenance hash are
derived from exactly those (:mod:`ctl_data.extract.products`, :mod:`ctl_data.extract.cache`), so
changing the elevation parameters does not redo the traction stage. :func:`digest` is the one
short hash they, and :meth:`PipelineConfig.hash`, are computed with.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from ctl_data.overrides import ConfigSection
from ctl_data.robot_config import (
    FramesConfig,
    OdometryConfig,
    RobotConfig,
    TopicsConfig,
    Transform,
)

#: Most cells a side of the elevation map: its layers take about 200 bytes a cell (height,
#: variance, counts, stamps, latents, and the geometric-traversability window sums), so 1024 a
#: side is about 200 MB.
MAX_MAP_CELLS = 1024
#: Most cells a side of a snapshot: every snapshot keeps rows x cols x layers float32 values
#: (128 x 128 x 7 layers: 0.46 MB, 3.3 GB per hour at 2 Hz).
MAX_SNAPSHOT_CELLS = 128
#: Seeds are handed to numpy and torch, which take 0 .. 2^32 - 1.
MAX_SEED = 2**32 - 1



class TractionConfig(ConfigSection):
    """Traction EKF + RTS smoother (method.md section 1)."""

    rate_hz: float = Field(
        10.0, ge=0.1, le=1000, description="Filter clock, Hz (dt = 1 / rate_hz), 0.1 to 1000: "
        "the states table has rate_hz rows per second of odometry.")
    p0: list[float] = Field(
        [0.01] * 5 + [1.0, 1.0], description="Initial covariance diagonal, 7 states, each in "
        "(0, 1e6]."
    )
    q: list[float] = Field(
        [0.05] * 5 + [0.3, 0.3], description="Process noise diagonal, 7 states, each in (0, 1e6]."
    )
    r: list[float] = Field([0.05] * 5, description="Odometry noise diagonal: x, y, psi, vx, wz, "
                           "each in (0, 1e6].")
    r_xi: float = Field(10.0, gt=0, le=1e6,
                        description="Noise of the dead-band pseudo-measurement (at most 1e6).")
    deadband: float = Field(0.05, ge=0, le=10, description="|cmd| below this: traction "
                            "unobservable (m/s, rad/s; at most 10).")
    deadband_pull: bool = Field(True, description="Inside the dead-band, pull xi towards 1.")
    zero_innovation_rows: bool = Field(
        False, description="Outside the dead-band, also apply the released code's zero-innovation "
        "traction rows (they only shrink P).",
    )
    stale_cmd_timeout: float = Field(0.5, gt=0, le=60, description="Older commands count as "
                                     "zero, s (at most 60).")
    actuator_tau_v: float = Field(
        0.0, ge=0, le=10, description="First-order lag of the forward speed behind the command, "
        "s (0: none, as in the paper; at most 10). The filter is driven by the lagged command."
    )
    actuator_tau_w: float = Field(0.0, ge=0, le=10, description="Same for the yaw rate, s.")
    walk_before_motion: bool = Field(
        True, description="Traction random-walk step before the motion step (vx_k = xi_k v_k, as "
        "the label means); false: after it, as filterpy's plain Q (vx_k = xi_(k-1) v_k)."
    )
    clip_reverse: bool = Field(False, description="Clip measured vx >= 0 for the filter "
                               "(released code); off: reversing is labelled |vx| / |v_cmd|.")
    smoother: bool = Field(True, description="Run the RTS smoother over the EKF pass.")
    max_gap: float = Field(
        1.0, gt=0, le=60, description="Odometry gap (s) that splits the recording, and the "
        "backward step beyond which time is a clock reset (refused); at most 60 s: across a "
        "gap the filter would run on interpolated odometry.")
    max_bad_fraction: float = Field(
        0.05, ge=0, le=1, description="Fraction of NaN/inf messages tolerated (skipped) per topic."
    )
    measured_motion: Literal["odom", "imu"] = Field(
        "odom", description="What measures the true motion: odom (topics.odom's pose and twist, "
        "against topics.cmd as the command) or imu (the yaw rate of topics.imu, and the ground "
        "speed of topics.gps where set, against topics.cmd, e.g. the wheel odometry, which may "
        "be topics.odom itself). See docs/traction.md.")
    imu_yaw_axis: Literal["x", "y", "z", "-x", "-y", "-z"] = Field(
        "z", description="The IMU gyro axis (sign first) that is the robot's yaw rate (a rotated "
        "mount puts it on another axis).")
    r_imu_wz: float = Field(
        0.0025, gt=0, le=1e6, description="Variance of the IMU yaw rate averaged over one filter "
        "step, (rad/s)^2 (at most 1e6).")
    r_gps_speed: float = Field(
        0.06, gt=0, le=1e6, description="Variance of one GPS ground-speed estimate (a line fit "
        "over traction.gps_window), (m/s)^2; applied at every state in the window, so each "
        "state's measurement gets this times gps_window x rate_hz (its samples are not "
        "independent).")
    gps_window: float = Field(
        2.0, gt=0, le=60, description="Seconds of GPS fixes one ground-speed estimate is fitted "
        "over (at least 3 fixes), at most 60.")
    gps_max_var: float = Field(
        25.0, gt=0, le=1e6, description="Fixes whose horizontal position variance (m^2) is above "
        "this, or with no fix (status < 0), are not used.")
    # The drive, measured per bag by init-pipeline (docs/traction.md "The drive")
    actuator_delay_v: float = Field(0.0, ge=0, le=5, description="Dead time of the forward "
                                    "speed behind the command, s (then actuator_tau_v).")
    actuator_delay_w: float = Field(0.0, ge=0, le=5, description="Same for the yaw rate, s.")
    reachable_v: float | None = Field(None, gt=0, le=100, description="Fastest forward speed "
                                      "reached, m/s (null: no limit); beyond: saturated_x.")
    reachable_w: float | None = Field(None, gt=0, le=100, description="Fastest yaw rate "
                                      "reached turning on the spot, rad/s (null: no limit).")
    reachable_shape: Literal["wheels", "axes"] = Field("wheels", description="wheels: |v|/"
                                                       "reachable_v + |w|/reachable_w <= 1; axes.")
    saturation: Literal["limit", "drop"] = Field("limit", description="limit: label against the "
                                                 "reachable command; drop: leave out (excluded).")
    stale_cmd_hold: bool = Field(True, description="Keep a stale command while the robot keeps "
                                 "moving on it (cmd_held); false: zero.")

    @field_validator("p0", "q")
    @classmethod
    def _seven(cls, v: list[float]) -> list[float]:
        if len(v) != 7 or any(not 0 < x <= 1e6 for x in v):
            raise ValueError(f"expected 7 values in (0, 1e6], got {v}")
        return v

    @field_validator("r")
    @classmethod
    def _five(cls, v: list[float]) -> list[float]:
        if len(v) != 5 or any(not 0 < x <= 1e6 for x in v):
            raise ValueError(f"expected 5 values in (0, 1e6], got {v}")
        return v


class GeoTravConfig(ConfigSection):
    """Analytic geometric traversability (slope, step, roughness)."""

    window: int = Field(3, le=51, description="Side of the square window (cells), odd, 3 to 51 "
                        "(the window sums are computed per cell).")
    slope_crit: float = Field(0.6, gt=0, le=1.5708,
                              description="Slope (rad) at which geo_trav reaches 0, up to pi/2.")
    step_crit: float = Field(0.25, gt=0, le=10,
                             description="Step height (m) at which geo_trav is 0, at most 10.")
    rough_crit: float = Field(0.08, gt=0, le=10,
                              description="Roughness (m) at which geo_trav is 0, at most 10.")
    weights: tuple[float, float, float] = Field(
        (0.4, 0.3, 0.3), description="Weights of slope, step, roughness penalties, each 0 to "
        "1000 with a positive sum (only their ratios matter)."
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
        if min(v) < 0 or max(v) > 1000 or sum(v) <= 0:
            raise ValueError(f"weights must be in [0, 1000] with a positive sum, got {v}")
        return v


class ElevationConfig(ConfigSection):
    """Elevation grid map (method.md section 2)."""

    resolution: float = Field(
        0.25, ge=0.001, le=100, description="Cell size, m (1 mm to 100 m); size / resolution "
        f"is at most {MAX_MAP_CELLS} cells (memory: about 200 bytes a cell).")
    size: float = Field(20.0, gt=0, le=10_000,
                        description="Side of the rolling window, m (at most 10 km).")
    min_range: float = Field(0.3, ge=0, le=10_000,
                             description="Drop points closer than this to the sensor, m.")
    max_range: float = Field(8.0, gt=0, le=10_000, description="Drop points farther than this, m.")
    height_band: tuple[float, float] = Field(
        (-2.0, 1.0), description="Keep points with base-frame z in this band, m (low < high, "
        "within +-1000)."
    )
    voxel_size: float = Field(0.05, ge=0, le=100,
                              description="Voxel down-sampling size, m (0: off; at most 100).")
    voxel_min_points: int = Field(30000, ge=0, le=10**9,
                                  description="Down-sample clouds larger than this.")
    noise_model: Literal["stereo", "lidar"] = Field(
        "stereo", description="Point noise: stereo s2 = a + b r^2, lidar s2 = a + b r."
    )
    noise_a: float = Field(1e-4, ge=0, le=1e3, description="Variance constant term, m^2.")
    noise_b: float = Field(4e-4, ge=0, le=1e3,
                           description="Variance range term: s2 = a + b r^2.")
    outlier_sigma: float = Field(2.5, gt=0, le=1e3,
                                 description="Mahalanobis gate on cell height.")
    max_variance: float = Field(0.01, gt=0, le=1e6,
                                description="is_valid needs variance below this, m^2.")
    outlier_variance: float = Field(
        0.01, ge=0, le=1e6, description="Added to a cell's variance when most of one cloud's "
        "points in it are outliers, so the map can follow a real height change, m^2.",
    )
    drift_variance: float = Field(
        0.0, ge=0, le=1e6,
        description="Added per second to every observed cell's variance (0: off), m^2/s."
    )
    footprint_radius: float = Field(
        0.0, ge=0, le=10, description="Fuse the ground under the robot: the disc of this radius "
        "(m, at most 10: a robot's footprint) around the robot frame at its z = 0, at each "
        "cloud's pose, for a sensor that never sees the ground (a planar laser). 0: off.",
    )
    geo_trav: GeoTravConfig = Field(default_factory=GeoTravConfig)

    @field_validator("height_band")
    @classmethod
    def _band(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not -1000 <= v[0] < v[1] <= 1000:
            raise ValueError(f"height_band must be (low, high) with -1000 <= low < high <= "
                             f"1000, got {v}")
        return v

    @model_validator(mode="after")
    def _cells(self) -> ElevationConfig:
        n = round(self.size / self.resolution)
        if n > MAX_MAP_CELLS:
            raise ValueError(
                f"size / resolution = {self.size:g} / {self.resolution:g} = {n} cells a side, "
                f"more than {MAX_MAP_CELLS} (the map would take about {n * n * 200 / 1e9:.1f} "
                "GB); raise elevation.resolution or lower elevation.size")
        return self


class EncoderTrainingConfig(ConfigSection):
    """How `ctl-train encoder` samples patch tokens from bags and fits the latent encoder."""

    every_k: int = Field(5, ge=1, le=10**6, description="Use every k-th image of each bag.")
    tokens_per_image: int = Field(64, ge=1, le=10_000,
                                  description="Patch tokens drawn from each image.")
    max_tokens: int = Field(
        100_000, ge=16, le=1_000_000, description="Token reservoir size (bounds memory: at most "
        "1e6 tokens, 1.5 GB of 384-dim float32).")
    epochs: int = Field(30, ge=1, le=10_000,
                        description="Autoencoder epochs over the token sample.")
    batch_size: int = Field(512, ge=1, le=1_000_000, description="Autoencoder mini-batch, tokens.")
    lr: float = Field(1e-3, gt=0, le=10, description="Adam learning rate (cosine-annealed).")
    val_fraction: float = Field(0.1, gt=0, lt=1, description="Held-out tokens for the error.")
    seed: int = Field(0, ge=0, le=MAX_SEED, description="Seed of token sampling, split and "
                      "training (0 .. 2^32 - 1, as numpy and torch take).")


class VisualConfig(ConfigSection):
    """DINOv2 features compressed to a few latent dimensions (method.md section 2)."""

    backbone: Literal["dinov2_vits14", "dinov2_vits14_reg", "random-vit"] = Field(
        "dinov2_vits14_reg", description="Backbone; random-vit = seeded random init, for tests."
    )
    weights: str | None = Field(
        None, description="Local Hugging Face snapshot folder or Meta .pth of the backbone."
    )
    encoder: str | None = Field(None, description="Folder of a trained latent encoder.")
    latent_dim: int = Field(3, ge=1, le=384, description="Latent dimensions p (at most the "
                            "backbone's 384 token dimensions).")
    image_size: tuple[int, int] = Field(
        (224, 308), description="Backbone input (H, W), multiples of 14 up to 1120 (80 patches a "
        "side: attention memory grows with the square of the patch count).")
    batch_size: int = Field(4, ge=1, le=256, description="Images per backbone batch.")
    num_threads: int = Field(2, ge=1, le=1024,
                             description="torch.set_num_threads for the backbone.")
    overlap: bool = Field(
        True, description="Run the backbone on a worker thread while the bag pass goes on "
        "(decode, elevation, the next images): a resource setting, the outputs are the same "
        "bits either way.")
    device: Literal["cpu", "cuda"] = Field(
        "cpu", description="Where the backbone runs: cuda on a GPU where the process has one "
        "(an --executor ray task asks the cluster for one when it has GPUs), else the CPU.")
    precision: Literal["fp32", "bf16", "auto"] = Field(
        "auto", description="Backbone arithmetic: fp32, bf16 (autocast: matrix products in "
        "bfloat16, norms and softmax in fp32), or auto (the default) = bf16 where the CPU has "
        "native bfloat16 (AVX512_BF16 or AMX), fp32 elsewhere. The precision used is recorded "
        "in the outputs; fp32 for visual layers that are the same bits on every machine."
    )
    fusion: Literal["exponential", "mean"] = Field("exponential", description="Cell fusion.")
    alpha: float = Field(0.3, gt=0, le=1, description="Weight of a new latent (exponential).")
    seed: int = Field(0, ge=0, le=MAX_SEED,
                      description="Seed of the random-vit backbone (0 .. 2^32 - 1).")
    rate_hz: float = Field(
        2.0, gt=0, le=1000, description="Images per second through the backbone (the clouds in "
        "between update the elevation only); at 1 m/s, 2 Hz still sees every cell several times."
    )
    encoder_training: EncoderTrainingConfig = Field(default_factory=EncoderTrainingConfig)

    @field_validator("image_size")
    @classmethod
    def _multiple_of_14(cls, v: tuple[int, int]) -> tuple[int, int]:
        if v[0] % 14 or v[1] % 14 or min(v) <= 0 or max(v) > 1120:
            raise ValueError(f"image_size must be positive multiples of 14 up to 1120, got {v}")
        return v


class SnapshotConfig(ConfigSection):
    """Local submaps stored for wheel-contact lookup."""

    rate_hz: float = Field(
        2.0, gt=0, le=100, description="Snapshot rate, Hz, at most 100 (faster than the clouds "
        "that change the map, later snapshots would repeat it).")
    size: float = Field(
        3.0, gt=0, le=1000, description="Side of the square submap, m; size / "
        f"elevation.resolution is at most {MAX_SNAPSHOT_CELLS} cells (every snapshot is kept "
        "until the table is written).")
    max_gap: float = Field(
        1.0, gt=0, le=60, description="Odometry gap, s (at most 60), that stops the snapshot "
        "clock: no snapshot is taken inside a longer gap (clouds stamped inside it are dropped "
        "and counted) and it restarts with the odometry after it; odometry going back by more "
        "than this is a clock reset and refused. So snapshots follow the data, not the span "
        "of its stamps.")


class ContactConfig(ConfigSection):
    """Wheel-contact samples (method.md section 3)."""

    layers: list[str] = Field(
        ["geo_trav", "feat_0", "feat_1", "feat_2"], description="Layers read at each wheel."
    )
    state_inputs: list[Literal["vx", "wz", "v_cmd", "w_cmd"]] = Field(
        ["vx", "wz", "v_cmd", "w_cmd"], description="State input v (paper: [vx, wz])."
    )
    window: float = Field(
        10.0, gt=0, le=600, description="Association window, s (at most 600: the pairs grow "
        "with it): a state at t pairs with a snapshot at s when t is within this long of s, on "
        "the side given by `association`.",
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


class DatasetConfig(ConfigSection):
    """Splitting extracted samples into a dataset."""

    split: Literal["block", "state", "bag", "random"] = Field(
        "block", description="block: time blocks per bag dealt to the splits; state: states "
        "(every row of a state on one side); bag: whole bags (drives), at least one per split; "
        "random: rows (the paper's; in-sample: rows of one state land in train and test).")
    dedupe: bool = Field(
        True, description="Collapse the rows of one state with identical features (phi, v, "
        "xi), one per snapshot of its window, to one row counting them in column views.")
    fractions: tuple[float, float, float] = Field((0.8, 0.1, 0.1), description="train/val/test.")
    block_seconds: float = Field(
        10.0, ge=0.1, le=86_400, description="Length of a time block, s (0.1 s to a day).")
    guard_seconds: float = Field(
        1.0, ge=0, le=3600, description="block mode: drop samples whose state is this close to a "
        "boundary with a block of another split, s (near-identical neighbours must not leak).",
    )
    seed: int = Field(0, ge=0, le=MAX_SEED, description="Seed of the split (0 .. 2^32 - 1).")

    @field_validator("fractions")
    @classmethod
    def _sum_one(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if abs(sum(v) - 1.0) > 1e-6 or min(v) < 0:
            raise ValueError(f"fractions must be >= 0 and sum to 1, got {v}")
        return v


class PipelineConfig(ConfigSection):
    """A whole pipeline: one robot, its bag layout, every stage."""

    name: str = Field("pipeline", description="Human name of this pipeline.")
    robot: RobotConfig = Field(default_factory=RobotConfig)
    frames: FramesConfig = Field(default_factory=FramesConfig)
    topics: TopicsConfig = Field(default_factory=TopicsConfig)
    extrinsics: dict[str, Transform] = Field(
        default_factory=dict,
        description="Base -> sensor-frame transforms by child frame name; each replaces the "
        "bag's tf edge of that frame (an override), or adds it where the bag has none.",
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
        cells = round(self.snapshots.size / self.elevation.resolution)
        if cells > MAX_SNAPSHOT_CELLS:
            layers = 4 + self.visual.latent_dim
            raise ValueError(
                f"snapshots.size / elevation.resolution = {self.snapshots.size:g} / "
                f"{self.elevation.resolution:g} = {cells} cells a side, more than "
                f"{MAX_SNAPSHOT_CELLS} (each snapshot would take "
                f"{cells * cells * layers * 4 / 1e6:.1f} MB); lower snapshots.size")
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
