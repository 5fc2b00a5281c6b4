"""The products of extraction as one table: what each writes, reads and depends on, and how to run.

Each :class:`Product` names its file and schema, the ``--stages`` values that make it, the
frozen dataclass of config sections it is handed (:attr:`Product.sections`, a view of
:mod:`ctl_data.extract.views`: its fields *are* the sections, so a stage cannot read any
other one), the products it depends on, and the
function that runs it. Everything else derives from :data:`PRODUCTS`: ``STAGES``, ``FILES``,
the plan, the cache keys and the ``pipeline_hash`` stamped into each table
(:mod:`ctl_data.extract.cache` hashes exactly the view the stage was handed).

Inputs are declared too, and planning (:mod:`ctl_data.extract.plan`) only walks them:
:attr:`Product.needs` are the bag topics a product reads (:class:`TopicNeed`: the config key,
the accepted message types, and whether a missing topic skips the product, with the reason the
manifest records, or is always an error); :attr:`Product.optional` the stages made only where
their own topics are there (``visual``); :attr:`Product.check` a rule on the finished plan
(contacts on feature layers need the visual stage); :attr:`Product.fallback` what a product reads
instead when the plan lacks an optional input and ``--stages`` was not given (contacts on the
geometric layers only when there is no camera).

A product made from other products' files is one more entry here. One that reads the bag also
declares its topics in ``needs``, and the bag pass must feed it: :class:`~ctl_data.extract.
bag_pass.BagPass` reads its topics and collects or forwards their messages, and ``_bag_pass``
in :mod:`ctl_data.extract.run` builds that pass from the planned products' views.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from ctl_data import contacts
from ctl_data.bags import decode as dec
from ctl_data.config import PipelineConfig
from ctl_data.errors import ConfigError, StageError
from ctl_data.extract.bag_pass import odom_arrays, sensor_arrays
from ctl_data.extract.views import (
    ONLY_WITH,
    ContactsView,
    GridmapsView,
    OptionalStage,
    Plan,
    ProductContext,
    StageOutput,
    TopicNeed,
    TractionView,
)
from ctl_data.tables import read_table
from ctl_data.traction import estimate_traction

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

    from ctl_data.bags import Bag

log = logging.getLogger(__name__)

#: A product's view type (TractionView, ...): its entry's run and check take that view.
V = TypeVar("V", bound="DataclassInstance")


@dataclass(frozen=True)
class Product(Generic[V]):
    """One entry of the table (see the module doc), generic over its view type, so mypy checks
    that the entry's run and check take the view its sections build."""

    name: str  # the manifest's products key
    file: str
    schema: str
    stages: tuple[str, ...]  # the --stages values that make it together
    sections: type[V]  # a frozen dataclass whose fields are the config sections handed
    depends_on: tuple[str, ...]
    run: Callable[[V, ProductContext], StageOutput]
    needs: tuple[TopicNeed, ...] = ()  # bag topics, checked in this order
    optional: tuple[OptionalStage, ...] = ()  # of ``stages``: made without them when unavailable
    # a rule on the finished plan, given this product's view; raises to refuse the plan
    check: Callable[[V, Plan, Bag], None] | None = None
    # without --stages: config values to hand the product instead, so that it can run on what
    # the plan has (dotted key -> (value, why)); the manifest records them under "adjusted"
    fallback: Callable[[PipelineConfig, Plan], dict[str, tuple[Any, str]]] | None = None

    def __post_init__(self) -> None:
        if not set(self.optional_stages) <= set(self.stages):
            raise ValueError(f"product {self.name}: optional stages must be among its stages")

    @property
    def reads_bag(self) -> bool:
        """Fed by the single pass over the bag (it reads topics)."""
        return bool(self.needs)

    @property
    def optional_stages(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.optional)

    def section_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self.sections))

    def check_plan(self, cfg: PipelineConfig, plan: Plan, bag: Bag) -> None:
        """Run this product's :attr:`check` (if any) on the finished plan."""
        if self.check is not None:
            self.check(self.view(cfg, plan.stages), plan, bag)

    def view(self, cfg: PipelineConfig, stages: set[str]) -> V:
        """The sections of ``cfg`` this product reads, as its view (None where not handed)."""
        values = {f.name: (getattr(cfg, f.name)
                           if f.metadata.get(ONLY_WITH) in (None, *stages) else None)
                  for f in dataclasses.fields(self.sections)}
        return self.sections(**values)


def _run_traction(view: TractionView, ctx: ProductContext) -> StageOutput:
    assert ctx.bag_pass is not None
    odom_ns, odom, cmd_ns, cmd = odom_arrays(ctx.bag_pass)
    res = estimate_traction(odom_ns, odom, cmd_ns, cmd, view, source=ctx.source,
                            sensors=sensor_arrays(ctx.bag_pass))
    for line in res.stats.get("warnings", []):  # label quality: ctl_data/traction/quality.py
        log.warning("%s: traction: %s", ctx.bag_id, line)
    flags = res.stats["flags"]
    summary = f"{res.table.num_rows} states"
    if flags["moving_states"]:
        summary += f", {flags['flagged_share']:.0%} of the moving ones flagged"
    return StageOutput(res.table, res.stats, summary,
                       manifest={"clocks": ctx.bag_pass.clocks_used()})


def _check_traction(view: TractionView, plan: Plan, bag: Bag) -> None:
    """What measures the motion: the IMU (and GPS) topics where traction.measured_motion=imu;
    with the odometry, one topic cannot be both the command and the measured motion."""
    t = view.topics
    if view.traction.measured_motion == "imu":
        if t.imu is None:
            raise ConfigError(f"{bag.path}: traction.measured_motion=imu needs topics.imu (a "
                              "sensor_msgs/Imu whose yaw rate measures the turns); set it with "
                              "--set topics.imu=/your/imu")
        bag.require(t.imu, "topics.imu", dec.IMU_TYPES)
        if t.gps is not None:
            bag.require(t.gps, "topics.gps", dec.GPS_TYPES)
    elif t.cmd == t.odom:
        raise ConfigError(
            f"{bag.path}: topics.cmd and topics.odom are both {t.odom}: the command and the "
            "measured motion would be one series (traction 1 by construction). A bag without a "
            "command can take its wheel odometry as the command against other sensors: "
            "--set traction.measured_motion=imu --set topics.imu=/your/imu (and topics.gps where "
            "it has a NavSatFix), or give the velocity command: --set topics.cmd=/your/cmd")


def _run_gridmaps(view: GridmapsView, ctx: ProductContext) -> StageOutput:
    assert ctx.mapper is not None
    assert ctx.bag_pass is not None
    mres = ctx.mapper.finish()
    feats = [n for n in mres.table.column_names if n.startswith("feat_")]
    return StageOutput(
        mres.table, {**mres.stats, **ctx.bag_pass.counts}, f"{mres.table.num_rows} snapshots",
        metadata={f"map.{k}": v for k, v in (mres.metadata or {}).items()},
        extra_fields=[(n, "list<float32>") for n in feats],
        manifest={"metadata": mres.metadata, "visual": view.visual is not None,
                  "frames": ctx.bag_pass.frames_used(), "clocks": ctx.bag_pass.clocks_used()},
    )


def _run_contacts(view: ContactsView, ctx: ProductContext) -> StageOutput:
    states = read_table(ctx.out_dir / FILES["traction"], "states")
    grids = read_table(ctx.out_dir / FILES["gridmaps"], "gridmaps")
    res = contacts.wheel_samples(states, grids, view, bag_id=ctx.bag_id,
                                 pipeline_hash=ctx.pipeline_hash)
    return StageOutput(res.table, res.stats, f"{res.table.num_rows} samples",
                       metadata=res.metadata, extra_fields=res.extra_fields)


def _check_contacts(view: ContactsView, plan: Plan, bag: Bag) -> None:
    """Feature layers are read from the maps' visual stage: refuse a plan without it."""
    feats = [layer for layer in view.contacts.layers if layer.startswith("feat_")]
    if feats and "visual" not in plan.stages:
        why = plan.skipped.get("visual", "the visual stage is not selected")
        raise StageError(
            f"{bag.path}: contacts.layers has {', '.join(feats)} but {why}; add the visual "
            "stage, or read geometry only: --set 'contacts.layers=[geo_trav]'"
        )


def _contacts_geometry_only(cfg: PipelineConfig, plan: Plan) -> dict[str, tuple[Any, str]]:
    """No camera (the visual stage skipped for a missing topic): read the geometric layers."""
    layers = cfg.contacts.layers
    geo = [layer for layer in layers if not layer.startswith("feat_")]
    why = plan.skipped.get("visual")
    if why is None or not geo or geo == layers:
        return {}
    return {"contacts.layers": (geo, f"{why}; the wheel contacts read {', '.join(geo)} only")}


# odometry is read by every product fed by the bag (traction labels; poses for the maps)
ODOM = TopicNeed("topics.odom", dec.ODOM_TYPES)
NO_FEATURES = "{why}: feature layers are absent"

PRODUCTS = (  # no annotation: mypy infers each entry's view type and checks its run and check
    Product("traction", "states.parquet", "states", ("traction",), TractionView, (),
            _run_traction, needs=(ODOM, TopicNeed("topics.cmd", dec.CMD_TYPES)),
            check=_check_traction),
    Product("gridmaps", "gridmaps.parquet", "gridmaps", ("elevation", "visual", "snapshots"),
            GridmapsView, (), _run_gridmaps,
            needs=(ODOM, TopicNeed("topics.cloud", dec.CLOUD_TYPES,
                                   skip="{why} (point clouds are needed for the gridmaps)")),
            optional=(OptionalStage("visual", (
                TopicNeed("topics.image", dec.IMAGE_TYPES, skip=NO_FEATURES),
                TopicNeed("topics.camera_info", dec.CAMERA_INFO_TYPES, skip=NO_FEATURES))),)),
    Product("contacts", "samples.parquet", "samples", ("contacts",), ContactsView,
            ("traction", "gridmaps"), _run_contacts, check=_check_contacts,
            fallback=_contacts_geometry_only),
)
BY_NAME: dict[str, Product[Any]] = {p.name: p for p in PRODUCTS}
FILES = {p.name: p.file for p in PRODUCTS}
STAGES = tuple(s for p in PRODUCTS for s in p.stages)  # the --stages values, in pipeline order
