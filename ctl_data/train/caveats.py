"""What makes a run's numbers mean little, found before the report states them.

A small real dataset gives statistics that look like results and are not: an NLL over a
handful of test rows, splits far from the fractions asked for, a first stage that did not fit
(every later forgetting number is measured from it), a training loss that ran away, R's spread
or reconstruction ratio divided by a feature's near-zero variance (a spread of millions, a
percentage of 10^16 %). Each check gives a :class:`Caveat`: what is wrong, with its numbers,
and what to do. The report puts them at its top and shows no degenerate number in its tables
(:func:`degenerate_ratio`, :func:`degenerate_spread`); the run's log repeats them as warnings.

The thresholds are module constants: they flag what cannot be a measurement, not what is merely
poor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ctl_data.datasets import Dataset
from ctl_data.layout import SPLITS

#: A split with fewer rows than this gives an NLL or a coverage too noisy to compare.
MIN_SPLIT_ROWS = 50
#: A split whose share of its environment's rows is off its fraction by more than this part
#: of the fraction (and by more than MIN_FRACTION_GAP) is far from what was asked for.
FRACTION_TOLERANCE = 0.5
MIN_FRACTION_GAP = 0.02
#: The first stage did not fit when its test coverage of the 95% interval is below this, or its
#: test NLL lies more than FIT_GAP_NATS above its val NLL.
MIN_FIRST_COVERAGE = 0.5
FIT_GAP_NATS = 2.0
#: A training loss (mean over the last epoch) above this has run away.
MAX_TRAIN_LOSS = 1e4
#: R's spread (std of recalled / real phi) above this divides by a feature that barely varies.
MAX_SPREAD = 100.0
#: Predicting the mean (the sum of the features' variances) below this is no reference.
MIN_MEAN_REFERENCE = 1e-6


@dataclass(frozen=True)
class Caveat:
    """A finding that limits what the run's numbers say: ``what`` (with the numbers) and
    ``todo`` (what to do about it)."""

    what: str
    todo: str

    def line(self) -> str:
        return f"{self.what} {self.todo}"


def degenerate_spread(value: float | None) -> bool:
    return value is not None and (not math.isfinite(value) or value > MAX_SPREAD)


def degenerate_ratio(reference: float | None) -> bool:
    """Whether a ratio over the predict-the-mean ``reference`` is no number to show."""
    return reference is not None and (not math.isfinite(reference)
                                      or reference < MIN_MEAN_REFERENCE)


def split_caveats(card: Dataset, envs: list[str]) -> list[Caveat]:
    """Splits of ``envs`` with too few rows, or far from the card's split fractions."""
    out: list[Caveat] = []
    split_cfg = card.card.get("split") or {}
    fractions = split_cfg.get("fractions")
    for env in dict.fromkeys(envs):
        info = card.card["envs"].get(env)
        counts = (info or {}).get("samples")
        if not isinstance(counts, dict):
            continue
        small = [f"{s} {counts[s]}" for s in SPLITS if s in counts and counts[s] < MIN_SPLIT_ROWS]
        if small:
            out.append(Caveat(
                f"{env} has splits of a handful of rows ({', '.join(small)}; at least "
                f"{MIN_SPLIT_ROWS} are needed for an NLL or a coverage to compare), so its "
                "numbers below are noise.",
                "Record more driving there (more drives for a bag split), or rebuild the "
                "dataset with shorter split blocks (dataset.block_seconds) so each split gets "
                "more of them."))
        total = sum(int(counts.get(s, 0)) for s in SPLITS)
        if not isinstance(fractions, list) or len(fractions) != len(SPLITS) or total == 0:
            continue
        off = [f"{s} {counts.get(s, 0) / total:.2f} (asked {f:.2f})"
               for s, f in zip(SPLITS, fractions, strict=True)
               if abs(counts.get(s, 0) / total - f) > max(FRACTION_TOLERANCE * f,
                                                           MIN_FRACTION_GAP)]
        if off:
            mode = split_cfg.get("split", "the")
            if mode == "bag":  # whole drives dealt by count: a drive of many rows tips it
                why, fix = ("whole drives are dealt by count, and they differ in rows",
                            "Record more drives, or drives of more similar length, so the "
                            "test split holds what its fraction says.")
            else:
                why, fix = ("few blocks fall unevenly",
                            "Rebuild the dataset with shorter split blocks "
                            "(dataset.block_seconds) or more driving, so the test split "
                            "holds what its fraction says.")
            out.append(Caveat(
                f"{env}'s splits are far from their fractions: {', '.join(off)} of "
                f"{total} rows ({mode} split; {why}).", fix))
    return out


def _mean(stat: Any) -> float | None:
    v = (stat or {}).get("mean") if isinstance(stat, dict) else None
    return float(v) if isinstance(v, int | float) else None


def first_stage_caveats(metrics: dict[str, Any]) -> list[Caveat]:
    """A first stage that did not fit: low coverage on its test split, or a test NLL far above
    its val NLL (forgetting is measured from these numbers)."""
    out = []
    for name, entry in metrics["methods"].items():
        first = entry["summary"].get("first_stage") or {}
        if not first:
            continue
        env = first["env"]
        test_nll, val_nll = _mean(first["test"]["nll"]), _mean(first["val"]["nll"])
        cover = _mean(first["test"]["coverage95"])
        why = []
        if cover is not None and cover < MIN_FIRST_COVERAGE:
            why.append(f"its 95% interval covers {cover:.2f} of the test values")
        if test_nll is not None and val_nll is not None and test_nll - val_nll > FIT_GAP_NATS:
            why.append(f"test NLL {test_nll:.2f} against val NLL {val_nll:.2f}")
        if why:
            out.append(Caveat(
                f"{name}'s first stage did not fit {env}: {'; '.join(why)} (mean over "
                "seeds; z-scored units). Forgetting is measured from it, so the forgetting "
                "numbers below mean little.",
                f"Check {env}'s split sizes, train longer (--budget paper or "
                "train.t_budget.max_epochs) and compare train, val and test in the "
                "calibration table; a test split unlike train and val needs more driving "
                "of that terrain."))
    return out


def training_caveats(metas: dict[str, list[dict[str, Any]]]) -> list[Caveat]:
    """Stages whose training loss ran away (``metas``: method -> one seed's stage metas)."""
    out = []
    for name, stages in metas.items():
        bad = []
        for m in stages:
            losses = (m.get("traversability") or {}).get("train_losses") or []
            last = losses[-1] if losses else None
            if isinstance(last, int | float) and (not math.isfinite(last)
                                                  or last > MAX_TRAIN_LOSS):
                bad.append(f"stage {m['stage']} {m['env']}: {last:.3g}")
        if bad:
            out.append(Caveat(
                f"{name}'s training loss of T ran away ({'; '.join(bad)}; seed "
                f"{stages[0]['seed']}, the NLL plus lambda times the method's term, mean over "
                "the last epoch).",
                "Look for features far outside the first environment's range in the card "
                "(_card.json, envs.*.features): z-scored with its constants they become huge; "
                "otherwise lower train.method.lam or train.lr."))
    return out


def recall_caveats(metrics: dict[str, Any]) -> list[Caveat]:
    """R's spread and reconstruction ratio that divide by a feature's near-zero variance."""
    out = []
    envs = metrics["envs"]
    for name, entry in metrics["methods"].items():
        s = entry["summary"]
        spread = [(envs[j], _mean(v)) for j, v in enumerate(s.get("recall_spread") or [])
                  if j < len(envs)]
        bad = [f"{e} {v:.3g}" for e, v in spread if degenerate_spread(v)]
        refs = [(envs[j], _mean(v)) for j, v in enumerate(s.get("recall_mean_reference") or [])
                if j < len(envs)]
        flat = [f"{e} {v:.2g}" for e, v in refs if degenerate_ratio(v)]
        if bad or flat:
            parts = ([f"spread {', '.join(bad)}"] if bad else []) + \
                ([f"predict-the-mean reference {', '.join(flat)}"] if flat else [])
            out.append(Caveat(
                f"{name}'s recall numbers divide by a feature that barely varies in an "
                f"environment's val split ({'; '.join(parts)}): not a measurement of R, and "
                "left out of the tables.",
                "Drop constant layers from contacts.layers, or give the environment more "
                "varied driving; the card's envs.*.features lists each feature's std."))
    return out


def run_caveats(card: Dataset | None, envs: list[str], metrics: dict[str, Any],
                metas: dict[str, list[dict[str, Any]]]) -> list[Caveat]:
    """Every caveat of a run, the dataset's first (``card`` None: the dataset is not there)."""
    found = split_caveats(card, envs) if card is not None else []
    return found + first_stage_caveats(metrics) + training_caveats(metas) + \
        recall_caveats(metrics)


def rows_in_test(card: Dataset | None, env: str) -> int | None:
    """The rows of ``env``'s test split the card records (None: unknown)."""
    if card is None:
        return None
    counts = (card.card["envs"].get(env) or {}).get("samples")
    n = counts.get("test") if isinstance(counts, dict) else None
    return int(n) if isinstance(n, int) else None
