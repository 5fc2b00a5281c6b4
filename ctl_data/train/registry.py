"""The continual methods, one entry each: the proposed update and the five baselines
(method.md section 6).

Everything that differs between methods is a field of :class:`Method`: the extra loss term of
T^i's update, the memory carried between stages, whether a recall model R is trained and which
recalls it keeps, and what the report says about the method. The trainer, the config, the
``--method`` parsing and the report read this table, so adding a method is adding one entry
(:func:`register`), with its term in :mod:`ctl_data.train.terms` if it needs a new one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from torch import Generator, Tensor

from ctl_data.errors import ConfigError
from ctl_data.train import terms
from ctl_data.train.config import TrainConfig
from ctl_data.train.recall import RecallBatch

#: ``term(ctx, xb, mu, s2)``: the extra loss per member (weight lambda) of one step of T^i in a
#: stage i > 1, with ``xb`` the members' input batches and ``mu, s2`` T^i's outputs on them
#: (S*M members of S seeds, seed major; the term is (S*M,)).
ExtraLoss = Callable[[terms.StageContext, Tensor, Tensor, Tensor], Tensor | float]
#: ``update(memory, d^i, cfg, generator)``: one seed's memory to carry into stage i + 1 (random
#: draws from the seed's generator).
MemoryUpdate = Callable[[dict[str, Tensor], terms.StageTensors, TrainConfig, Generator | None],
                        dict[str, Tensor]]
#: ``training_set(prev, d^i, cfg)``: the (x, y) T^i is trained on, when not d^i alone.
TrainingSet = Callable[[terms.Previous, terms.StageTensors, TrainConfig], tuple[Tensor, Tensor]]
#: ``keep(recall_batch, cfg)``: mask (S, n) of the recalls of R^{i-1} that train R^i, or their
#: weights in [0, 1] (a float tensor).
RecallFilter = Callable[[RecallBatch, TrainConfig], Tensor]
#: What the extra term does, for listings: none, distillation (T^{i-1} on d^i's inputs),
#: adaptation (T^{i-1} on recalls of R^{i-1}) or replay (kept data).
TermKind = Literal["none", "distillation", "adaptation", "replay"]


@dataclass(frozen=True)
class Method:
    """One continual method."""

    name: str
    label: str
    reference: str
    term_kind: TermKind
    extra_loss: ExtraLoss | None = None
    memory_update: MemoryUpdate | None = None
    #: What T^i trains on instead of d^i alone (cm: the union with its memory).
    training_set: TrainingSet | None = None
    uses_recall: bool = False
    recall_filter: RecallFilter | None = None
    #: Report note on which recalls train R^i (methods that use recall).
    recall_kept: str = ""
    #: The filter's weights are rescaled to mean 1 over each seed's recall batch before they
    #: weight R's loss: they change which recalls train R^i, not the recalls' share of its
    #: batch (False: weight 0 removes a recall, as tau's cut; the kept fraction is the mean
    #: weight before any rescaling).
    redistribute_recalls: bool = False
    #: Keeps every past sample: the report checks it has the lowest forgetting.
    upper_bound: bool = False
    #: The recall sampler's mode for this method (``recall.velocity_sampling`` when None).
    velocity_sampling: Literal["limits", "batch", "seen"] | None = None
    #: Run by ``--method all``; False for a method beyond the paper's six (run when named, so
    #: ``all``, the demo and the claim check keep the paper's set and its cost).
    in_all: bool = True

    def __post_init__(self) -> None:
        if not self.name or "," in self.name or self.name == "all" or self.name != \
                self.name.strip():
            raise ConfigError(f"method name {self.name!r}: must be non-empty, without commas "
                              "or surrounding spaces, and not 'all'")
        if (self.extra_loss is None) != (self.term_kind == "none"):
            raise ConfigError(f"method {self.name!r}: term_kind {self.term_kind!r} does not "
                              "match its extra_loss")
        if not self.uses_recall and (self.recall_filter is not None or self.recall_kept
                                     or self.redistribute_recalls):
            raise ConfigError(f"method {self.name!r}: a recall filter needs uses_recall")

    @property
    def memory_free(self) -> bool:
        """Keeps no data between stages (only models)."""
        return self.memory_update is None


_REGISTRY: dict[str, Method] = {}


def register(method: Method) -> Method:
    """Add a method; its name must be new."""
    if method.name in _REGISTRY:
        raise ConfigError(f"method {method.name!r} is already registered")
    _REGISTRY[method.name] = method
    return method


def unregister(name: str) -> None:
    """Remove a method (tests that register a temporary one)."""
    _REGISTRY.pop(name, None)


def registered() -> tuple[Method, ...]:
    """Every method, in registration order (the order of ``--method all``, which leaves out
    those without ``in_all``, and of the report)."""
    return tuple(_REGISTRY.values())


def method_names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def lookup(name: str) -> Method | None:
    """The method named so, or None (a stored run may name one no longer registered)."""
    return _REGISTRY.get(name)


def method_named(method: str | Method) -> Method:
    """Resolve a name (or pass a method through); an unknown name is a ConfigError."""
    if isinstance(method, Method):
        return method
    found = _REGISTRY.get(method)
    if found is None:
        raise ConfigError(f"unknown method {method!r} (known: {', '.join(_REGISTRY)})")
    return found


def parse_methods(text: str) -> list[str]:
    """``--method``: ``all`` (every method with ``in_all``), or a comma list of registered
    names; the names, in order.

    Raises:
        ConfigError: a name is not registered, or ``text`` names none.
    """
    names = [n.strip() for n in text.split(",") if n.strip()]
    if names == ["all"]:
        return [n for n, m in _REGISTRY.items() if m.in_all]
    bad = [n for n in names if n not in _REGISTRY]
    if bad or not names:
        raise ConfigError(f"--method {text!r}: unknown {', '.join(bad) or 'empty'} "
                          f"(known: {', '.join(_REGISTRY)}, all)")
    return names


for _method in (
    Method("proposed", "Uncertainty-aware generative replay", "paper IV.E-F, Algorithm 1",
           "adaptation", terms.recall_consistency, uses_recall=True,
           recall_filter=terms.below_tau, recall_kept="below tau under T^{i-1}"),
    Method("ngr", "Naive generative rehearsal", "paper V.C", "adaptation",
           terms.recall_consistency, uses_recall=True, recall_kept="all"),
    Method("lwf", "Learning without forgetting", "paper V.C", "distillation",
           terms.distillation_kl),
    Method("wvn", "Fast adaptation", "paper V.C", "none"),
    Method("imost", "Incremental buffer replay", "paper V.C", "replay", terms.replay_cluster,
           terms.keep_novel_clusters),
    Method("cm", "Complete memory", "paper V.C", "replay", terms.replay_per_env, terms.keep_all,
           training_set=terms.union_with_memory, upper_bound=True),
    Method("proposed-epi", "Epistemic-weighted generative replay",
           "this project (issue 12, docs/train.md)", "adaptation",
           terms.weighted_recall_consistency, uses_recall=True,
           recall_filter=terms.epistemic_weights,
           recall_kept="weighted 1 / (1 + (s2_epi / s2_ale) / epi_ratio) under T^{i-1}, "
           "rescaled to mean 1, also in T^i's adaptation term", redistribute_recalls=True,
           in_all=False),
    Method("proposed-seen", "Uncertainty-aware generative replay at seen velocities",
           "this project (issue 12, docs/train.md)", "adaptation", terms.recall_consistency,
           uses_recall=True, recall_filter=terms.below_tau,
           recall_kept="below tau under T^{i-1}; v^r from the histogram of the velocities "
           "driven before", velocity_sampling="seen", in_all=False),
    # the other corner of the 2 x 2 of sampler x filter (issue 26): ngr's unfiltered recall
    # with proposed-seen's sampler, so the seen sampler's gain and tau's can be told apart
    Method("ngr-seen", "Naive generative rehearsal at seen velocities",
           "this project (issue 26, docs/train.md)", "adaptation", terms.recall_consistency,
           uses_recall=True, recall_kept="all; v^r from the histogram of the velocities driven "
           "before", velocity_sampling="seen", in_all=False),
):
    register(_method)
