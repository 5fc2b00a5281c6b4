"""Which products to make for one bag: the ``--stages`` selection, closed over dependencies,
checked against the bag's topics before any work starts.

Nothing here names a product or a topic: what each product reads and when a missing topic
skips it are declared in :data:`~ctl_data.extract.products.PRODUCTS`. As the table stands,
odometry and commands are always required; point clouds and the camera are optional (a missing
one skips what needs it, with the reason in the manifest) unless ``--stages`` was given: then
what it selects must have its topics. Without ``--stages`` a product may also narrow its own
config to what the plan can feed (:attr:`~ctl_data.extract.products.Product.fallback`: contacts
read the geometric layers only when the camera is missing); :attr:`Plan.config` is then the
config the products are handed and :attr:`Plan.adjusted` says what changed and why."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from ctl_data.bags import Bag
from ctl_data.config import PipelineConfig
from ctl_data.errors import ConfigError
from ctl_data.extract.products import BY_NAME, PRODUCTS, STAGES
from ctl_data.extract.views import Plan, TopicNeed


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


def _unmet(cfg: PipelineConfig, bag: Bag, needs: tuple[TopicNeed, ...],
           explicit: bool) -> str | None:
    """The skip reason when a skippable topic of ``needs`` is missing (never with ``explicit``:
    --stages asked for it); otherwise every topic is required, in order, and None returned."""
    if not explicit:
        for need in needs:
            if need.skip is not None and (why := need.absent(cfg, bag)) is not None:
                return need.skip.format(why=why)
    for need in needs:
        bag.require(need.topic(cfg), need.key, need.types)
    return None


def plan_stages(cfg: PipelineConfig, bag: Bag, requested: list[str] | None) -> Plan:
    """Decide the products, checking every input topic before any work starts.

    Walks :data:`~ctl_data.extract.products.PRODUCTS` in order: a product whose dependency is
    skipped is skipped for the same reason; else its topics are checked (:func:`_unmet`), then
    those of each optional stage that was asked for. The products' checks run on the result."""
    explicit = requested is not None
    names, want = _wanted(requested)
    plan = Plan()
    why_not: dict[str, str] = {}  # skipped product -> why
    for p in PRODUCTS:
        if p.name not in names:
            continue
        lost = [d for d in p.depends_on if d not in plan]
        why = why_not[lost[0]] if lost else _unmet(cfg, bag, p.needs, explicit)
        if why is not None:
            why_not[p.name] = why
            plan.skipped.update(dict.fromkeys(p.stages, why))
            continue
        plan.products.append(p.name)
        plan.stages |= set(p.stages) - set(p.optional_stages)
        for opt in p.optional:
            if opt.name in want:
                why = _unmet(cfg, bag, opt.needs, explicit)
                if why is None:
                    plan.stages.add(opt.name)
                else:
                    plan.skipped[opt.name] = why
    plan.config = cfg
    for p in PRODUCTS:
        if p.name in plan and not explicit and p.fallback is not None:
            for key, (value, why) in p.fallback(plan.config, plan).items():
                plan.config = _with(plan.config, key, value)
                plan.adjusted[key] = {"value": value, "why": why}
    for p in PRODUCTS:
        if p.name in plan:
            p.check_plan(plan.config, plan, bag)
    return plan


def _with(cfg: PipelineConfig, key: str, value: Any) -> PipelineConfig:
    """A copy of ``cfg`` with the dotted ``key`` set (validated on assignment)."""
    out = cfg.model_copy(deep=True)
    *path, last = key.split(".")
    node: Any = out
    for part in path:
        node = getattr(node, part)
    setattr(node, last, value)
    return out
