"""The types of extraction that every part of it shares: the section views a product is handed,
what a product's run is given and returns, the bag topics it needs, and the plan for one bag.

A view is a frozen dataclass whose fields *are* the config sections handed to a stage (so a
stage cannot read any other one); :mod:`ctl_data.extract.products` names each product's view,
:mod:`ctl_data.extract.cache` hashes exactly the view a stage was handed, and
:mod:`ctl_data.extract.plan` fills a :class:`Plan`. This module imports none of them.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa

from ctl_data.config import (
    ContactConfig,
    ElevationConfig,
    FramesConfig,
    OdometryConfig,
    PipelineConfig,
    RobotConfig,
    SnapshotConfig,
    TopicsConfig,
    TractionConfig,
    Transform,
    VisualConfig,
)
from ctl_data.tables import SpilledTable

if TYPE_CHECKING:
    from ctl_data.bags import Bag
    from ctl_data.extract.bag_pass import BagPass
    from ctl_data.maps.mapper import GridMapper

# Field metadata of a section view: settings left out of the hash (resource knobs that do not
# change the output), and the stage without which the section is not handed at all (None).
HASH_EXCLUDE = "hash_exclude"
ONLY_WITH = "only_with"


@dataclass(frozen=True)
class TractionView:
    """What the traction stage reads (a :class:`ctl_data.traction.TractionSections`)."""

    topics: TopicsConfig
    odometry: OdometryConfig
    traction: TractionConfig


@dataclass(frozen=True)
class GridmapsView:
    """What the gridmap mapper and the bag pass feeding it read (a
    :class:`ctl_data.maps.MapperSections`). ``visual`` is None unless the visual stage runs;
    its thread count is a resource knob and its encoder-training settings are stood for by the
    encoder file's own hash, so neither is hashed."""

    topics: TopicsConfig
    frames: FramesConfig
    extrinsics: dict[str, Transform]
    elevation: ElevationConfig
    snapshots: SnapshotConfig
    visual: VisualConfig | None = field(default=None, metadata={
        ONLY_WITH: "visual",
        HASH_EXCLUDE: ("num_threads", "overlap", "device", "encoder_training")})

    def input_files(self) -> dict[str, str | None]:
        """What the stage reads besides the config, by content hash (for the cache), and the
        backbone precision ``visual.precision: auto`` resolves to on this machine."""
        if self.visual is None:
            return {}
        from ctl_data.visual.backbone import resolve_precision  # torch: only with visual

        return {"encoder": encoder_hash(self.visual),
                "precision": resolve_precision(self.visual.precision,
                                               device=self.visual.device)[0]}


@dataclass(frozen=True)
class ContactsView:
    """What the contacts stage reads (a :class:`ctl_data.contacts.ContactSections`)."""

    robot: RobotConfig
    frames: FramesConfig
    contacts: ContactConfig


@dataclass(frozen=True)
class ProductContext:
    """What a product's run is given besides its sections."""

    out_dir: Path
    bag_id: str
    source: str  # the bag path: error messages name it
    pipeline_hash: str  # this product's provenance hash (also what the manifest records)
    bag_pass: BagPass | None = None  # the finished pass over the bag, for products reading it
    mapper: GridMapper | None = None


@dataclass(frozen=True)
class StageOutput:
    """A product's table and what goes beside it: Parquet metadata and the manifest entry."""

    table: pa.Table | SpilledTable  # spilled: a long bag's gridmaps (ctl_data.tables)
    stats: dict[str, Any]
    summary: str  # for the log line, e.g. "120 states"
    metadata: dict[str, Any] = field(default_factory=dict)
    extra_fields: list[tuple[str, str]] = field(default_factory=list)
    manifest: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TopicNeed:
    """A bag topic a product (or an optional stage) reads."""

    key: str  # the config key naming the topic, e.g. "topics.cloud": errors name it for --set
    types: tuple[str, ...]  # the message types accepted (ctl_data.bags.decode)
    # None: a missing topic is an error. Otherwise the manifest's reason when a missing topic
    # skips the product (or stage), "{why}" standing for "topics.x is not set" / "no topic ...";
    # with --stages given the topic is required all the same (what was selected was asked for).
    skip: str | None = None

    def topic(self, cfg: PipelineConfig) -> str | None:
        value: object = cfg
        for part in self.key.split("."):
            value = getattr(value, part)
        return value if isinstance(value, str) else None

    def absent(self, cfg: PipelineConfig, bag: Bag) -> str | None:
        """Why the topic cannot be read from ``bag`` (None if it is there, of whatever type)."""
        topic = self.topic(cfg)
        if topic is None:
            return f"{self.key} is not set"
        return None if topic in bag.topics else f"no topic {topic} in the bag"


@dataclass(frozen=True)
class OptionalStage:
    """A stage of a product made only where its own topics are there (else skipped)."""

    name: str
    needs: tuple[TopicNeed, ...]


@dataclass
class Plan:
    """What to compute for one bag: products in table order, the stages they run with (the
    optional ``visual`` only where its inputs are there) and why others are skipped."""

    products: list[str] = field(default_factory=list)
    stages: set[str] = field(default_factory=set)
    skipped: dict[str, str] = field(default_factory=dict)
    config: PipelineConfig | None = None  # what the products are handed (set by plan_stages)
    # dotted key -> {"value": what the products are handed instead of the pipeline's, "why"}
    adjusted: dict[str, dict[str, Any]] = field(default_factory=dict)

    def __contains__(self, name: object) -> bool:
        return name in self.products


def encoder_hash(visual: VisualConfig) -> str | None:
    """Content hash of the encoder file(s) ``visual.encoder`` names (None if none)."""
    if visual.encoder is None:
        return None
    root = Path(visual.encoder)
    files = sorted(p for p in root.glob("*") if p.is_file()) if root.is_dir() else [root]
    h = hashlib.sha256()
    for p in files:
        if p.exists():
            h.update(p.name.encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]
