"""Progress of ``ctl-train continual``: a tqdm bar with an ETA over (stage, seeds, epoch), and
every epoch's losses as DEBUG records (``-v``).

The bar counts epochs: each stage of a job adds its budgets' ``max_epochs`` (T's, and R's for a
method with a recall model); a phase that stops early is advanced by the epochs it did not run,
so the total stays the one planned and the ETA only shortens. The fit loop reports each epoch
(:func:`epoch_end`) and the end of a phase (:func:`phase_end`) to the stage the job is in
(:func:`stage`); a phase's name (T, then R) follows the order a stage trains them in.

Where the bar is: one bar for the whole run where the jobs run in this process (``--workers 1``,
:func:`run_bar`); one bar per job, at its own row, in worker processes (``--workers N``); none
for Ray tasks (their stderr reaches the driver as log lines, not a terminal). Whether it is
shown: ``--progress`` shows it, ``--no-progress`` hides it; by default it is shown where stderr
is a terminal and ``-q`` is not given (:func:`wanted`), so a log file or a CI log gets the one
line per stage and seed instead of bar redraws.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from ctl_data import logs

if TYPE_CHECKING:
    from tqdm import tqdm

log = logging.getLogger(__name__)


def wanted(flag: bool | None) -> bool:
    """``--progress`` (True) / ``--no-progress`` (False) as given; by default (None) a bar where
    stderr is a terminal and the command is not ``-q``."""
    if flag is not None:
        return flag
    return not logs.current().quiet and sys.stderr.isatty()


class EpochBar:
    """A tqdm bar of epochs on stderr, or nothing (``enabled`` False)."""

    def __init__(self, enabled: bool, total: int, desc: str, position: int = 0) -> None:
        self.bar: tqdm[Any] | None = None
        if enabled and total > 0:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, unit="epoch", position=position,
                            file=sys.stderr, dynamic_ncols=True, leave=True, mininterval=0.5,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n}/{total} epochs "
                            "[{elapsed}<{remaining}]{postfix}")

    def advance(self, epochs: int) -> None:
        if self.bar is not None and epochs > 0:
            self.bar.update(epochs)

    def show(self, text: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(text, refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


@dataclass
class _Stage:
    """The stage a job is training: its log tag, its phases' names and ``max_epochs``, which
    phase is running, and the bar it moves."""

    tag: str
    phases: list[tuple[str, int]]
    bar: EpochBar
    phase: int = 0
    last: list[float] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.phases[min(self.phase, len(self.phases) - 1)][0]


#: The bar of the whole run where its jobs run in this process (``run_bar``).
_run: EpochBar | None = None
#: The stage being trained in this process (``stage``).
_stage: _Stage | None = None


@contextmanager
def run_bar(enabled: bool, total: int, desc: str) -> Iterator[None]:
    """One bar of ``total`` epochs for every job run in this process while it is open."""
    global _run
    bar = EpochBar(enabled, total, desc)
    _run = bar if bar.bar is not None else None
    try:
        yield
    finally:
        _run = None
        bar.close()


@contextmanager
def job_bar(enabled: bool, total: int, desc: str, position: int) -> Iterator[EpochBar]:
    """The run's bar where one is open in this process, else a bar of this job's own."""
    if _run is not None:
        yield _run
        return
    bar = EpochBar(enabled, total, desc, position)
    try:
        yield bar
    finally:
        bar.close()


@contextmanager
def stage(tag: str, phases: list[tuple[str, int]], bar: EpochBar) -> Iterator[None]:
    """Report the epochs of the fit loops run inside to ``bar``, as stage ``tag`` with these
    phases (name, max epochs) in the order they train; what a phase leaves undone when the
    stage ends (a method without it, an error) is advanced then."""
    global _stage
    current = _Stage(tag, phases, bar)
    _stage = current
    bar.show(f"{tag} {current.name}")
    try:
        yield
    finally:
        _stage = None
        bar.advance(sum(n for _, n in phases[current.phase:]))


def epoch_end(epoch: int, max_epochs: int, train: list[float], val: list[float] | None,
              active: list[bool]) -> None:
    """One epoch of a fit loop ended: its mean training loss per seed, the validation loss per
    seed where it was a check epoch; ``active``: the seeds still training."""
    cur = _stage
    if cur is not None:
        cur.bar.advance(1)
        cur.last = train
    if log.isEnabledFor(logging.DEBUG):
        where = f"{cur.tag} {cur.name}" if cur is not None else "fit"
        shown = " ".join(f"{v:.4g}" if a else "-" for v, a in zip(train, active, strict=False))
        checked = "" if val is None else " | val " + " ".join(f"{v:.4g}" for v in val)
        log.debug(f"{where} epoch {epoch}/{max_epochs}: train {shown}{checked}")


def phase_end(epochs: int, max_epochs: int) -> None:
    """A fit loop ended after ``epochs`` of its ``max_epochs`` (early stopping): the bar skips
    the rest, and the stage's next phase starts."""
    cur = _stage
    if cur is None:
        return
    cur.bar.advance(max_epochs - epochs)
    if cur.phase < len(cur.phases):
        cur.phase += 1
    if cur.phase < len(cur.phases):
        cur.bar.show(f"{cur.tag} {cur.name}")
