"""Which products to make for one bag: the ``--stages`` selection, closed over dependencies,
checked against the bag's topics before any work starts."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from ctl_data.bags import Bag
from ctl_data.bags import decode as dec
from ctl_data.config import PipelineConfig
from ctl_data.errors import ConfigError, StageError
from ctl_data.extract.products import BY_NAME, PRODUCTS, STAGES


@dataclass
class Plan:
    """What to compute for one bag: products in table order, the stages they run with (the
    optional ``visual`` only where its inputs are there) and why others are skipped."""

    products: list[str] = field(default_factory=list)
    stages: set[str] = field(default_factory=set)
    skipped: dict[str, str] = field(default_factory=dict)

    def __contains__(self, name: object) -> bool:
        return name in self.products


def parse_stages(text: str | Sequence[str] | None) -> list[str] | None:
    """``"traction,elevation"`` -> list; ``None`` = every stage the bag has inputs for."""
    if text is None:
        return None
    items = text.split(",") if isinstance(text, str) else list(text)
    names = [s.strip() for s in items if s.strip()]
    bad = [s for s in names if s not in STAGES]
    if bad:
        raise ConfigError(
            f"--stages: unknown stage(s) {', '.join(bad)} (known: {', '.join(STAGES)})"
        )
    return names


def _wanted(requested: list[str] | None) -> tuple[list[str], set[str]]:
    """Products (table order) and stages selected, closed over what they depend on: a
    product's required stages run whenever any of its stages is asked for."""
    asked = set(requested) if requested is not None else set(STAGES)
    names = {p.name for p in PRODUCTS if asked & set(p.stages)}
    for p in reversed(PRODUCTS):  # dependencies come earlier in the table
        if p.name in names:
            names |= set(p.depends_on)
    stages = set(asked)
    for name in names:
        p = BY_NAME[name]
        stages |= set(p.stages) - set(p.optional_stages)
    return [p.name for p in PRODUCTS if p.name in names], stages


def plan_stages(cfg: PipelineConfig, bag: Bag, requested: list[str] | None) -> Plan:
    """Decide the products, checking every input topic before any work starts."""
    explicit = requested is not None
    names, want = _wanted(requested)
    plan = Plan()
    # odometry is needed by every stage (traction labels; poses for the maps)
    bag.require(cfg.topics.odom, "topics.odom", dec.ODOM_TYPES)
    topics = bag.topics
    if "traction" in names:
        bag.require(cfg.topics.cmd, "topics.cmd", dec.TWIST_TYPES)
        plan.products.append("traction")
        plan.stages.add("traction")
    if "gridmaps" in names:
        cloud = cfg.topics.cloud
        if explicit or (cloud is not None and cloud in topics):
            bag.require(cloud, "topics.cloud", dec.CLOUD_TYPES)
            plan.products.append("gridmaps")
            plan.stages |= {"elevation", "snapshots"}
        else:
            why = "topics.cloud is not set" if cloud is None else f"no topic {cloud} in the bag"
            for s in ("elevation", "visual", "snapshots", "contacts"):
                plan.skipped[s] = f"{why} (point clouds are needed for the gridmaps)"
    if "gridmaps" in plan and "visual" in want:
        image, info = cfg.topics.image, cfg.topics.camera_info
        have = image is not None and image in topics and info is not None and info in topics
        if (explicit and "visual" in (requested or [])) or have:
            bag.require(image, "topics.image", dec.IMAGE_TYPES)
            bag.require(info, "topics.camera_info", dec.CAMERA_INFO_TYPES)
            plan.stages.add("visual")
        else:
            missing = image if image is None or image not in topics else info
            key = "topics.image" if missing == image else "topics.camera_info"
            plan.skipped["visual"] = (
                f"{key} is not set" if missing is None else f"no topic {missing} in the bag"
            ) + ": feature layers are absent"
    contacts = BY_NAME["contacts"]
    if "contacts" in names and all(d in plan for d in contacts.depends_on):
        plan.products.append("contacts")
        plan.stages.add("contacts")
    feats = [layer for layer in cfg.contacts.layers if layer.startswith("feat_")]
    if "contacts" in plan and feats and "visual" not in plan.stages:
        why = plan.skipped.get("visual", "the visual stage is not selected")
        raise StageError(
            f"{bag.path}: contacts.layers has {', '.join(feats)} but {why}; add the visual "
            "stage, or read geometry only: --set 'contacts.layers=[geo_trav]'"
        )
    return plan
