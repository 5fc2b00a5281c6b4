"""Table IV over training seeds: a row per method (its seeds pooled), proposed's paired
comparisons against every other row, and the ranking the intervals support.

The statistics are :mod:`ctl_data.nav.stats`; this module arranges the per-checkpoint results of
a run (:class:`~ctl_data.nav.results.MethodResult`, one per trained model or reference) into
``(seeds, pairs)`` outcome matrices per group and writes the rows of ``nav.json``.
"""

from __future__ import annotations

import numpy as np

import ctl_data.nav.stats as stats
from ctl_data.nav.results import Comparison, GroupRow, MethodResult, RateRow

#: The method every other row is compared with (the paper's).
FOCUS = "proposed"


def _rate_row(r: stats.Rate) -> RateRow:
    return RateRow(k=r.k, n=r.n, rate=round(r.rate, 4),
                   bootstrap=[round(v, 4) for v in r.bootstrap],
                   wilson=[round(v, 4) for v in r.wilson])


def outcome_matrices(methods: list[MethodResult]) -> dict[str, dict[str, np.ndarray]]:
    """Per group: ``goal``, ``avoided``, ``ood`` (fraction), ``time`` (NaN where no goal) as
    (seeds, pairs) matrices, rows in seed order; and ``seeds`` (S,)."""
    groups: dict[str, list[MethodResult]] = {}
    for m in methods:
        groups.setdefault(m.group or m.name, []).append(m)
    out: dict[str, dict[str, np.ndarray]] = {}
    for g, ms in groups.items():
        ms = sorted(ms, key=lambda m: (m.info.get("seed") is None, m.info.get("seed") or 0))
        pairs = [sorted(m.trials, key=lambda t: t.trial) for m in ms]
        n = {len(p) for p in pairs}
        if len(n) != 1:
            raise ValueError(f"group {g}: its models drove different numbers of trials")
        out[g] = {
            "goal": np.array([[t.reached for t in p] for p in pairs], bool),
            "avoided": np.array([[not t.entered_ood for t in p] for p in pairs], bool),
            "ood": np.array([[t.ood_fraction for t in p] for p in pairs], np.float64),
            "time": np.array([[np.nan if t.time_to_goal_s is None else t.time_to_goal_s
                               for t in p] for p in pairs], np.float64),
            "length": np.array([[t.path_length_m for t in p] for p in pairs], np.float64),
            "seeds": np.array([m.info.get("seed") for m in ms], dtype=object),
        }
    return out


def group_rows(methods: list[MethodResult], seed: int = 0) -> list[GroupRow]:
    """One row per group, in the order the groups first appear."""
    mats = outcome_matrices(methods)
    kinds = {(m.group or m.name): m.kind for m in methods}
    rows = []
    for g, o in mats.items():
        ood_lo, ood_hi = stats.bootstrap_rate(o["ood"], seed)
        t = o["time"][np.isfinite(o["time"])]
        rows.append(GroupRow(
            group=g, kind=kinds[g], seeds=[None if s is None else int(s) for s in o["seeds"]],
            trials=int(o["goal"].shape[1]),
            goal=_rate_row(stats.rate(o["goal"], seed)),
            ood_avoided=_rate_row(stats.rate(o["avoided"], seed)),
            mean_ood_fraction=round(float(o["ood"].mean()), 4),
            ood_fraction_bootstrap=[round(ood_lo, 4), round(ood_hi, 4)],
            mean_time_to_goal_s=round(float(t.mean()), 2) if len(t) else None,
            mean_path_length_m=round(float(o["length"].mean()), 3)))
    return rows


def _p(p: float) -> float:
    """A p-value to 3 significant digits (rounding to decimals wrote 24 vs 0 discordant pairs,
    p = 1.2e-7, as 0)."""
    return float(f"{p:.3g}")


def comparisons(methods: list[MethodResult], focus: str = FOCUS, seed: int = 0
                ) -> list[Comparison]:
    """``focus`` against every other group on the same (seed, pair) trials: exact McNemar on
    goal reached and OoD avoided, a sign-flip permutation test on the OoD path fraction."""
    mats = outcome_matrices(methods)
    if focus not in mats:
        return []
    out = []
    fa = mats[focus]
    for g, o in mats.items():
        if g == focus:
            continue
        for measure, key in (("goal", "goal"), ("ood_avoided", "avoided")):
            a, b = stats.paired(fa[key], o[key])
            n10, n01, p = stats.mcnemar_exact(a, b)
            out.append(Comparison(a=focus, b=g, measure=measure, pairs=int(a.size),
                                  a_mean=round(float(a.mean()), 4),
                                  b_mean=round(float(b.mean()), 4), a_only=n10, b_only=n01,
                                  test="exact McNemar (two-sided)", p=_p(p)))
        a, b = stats.paired(fa["ood"], o["ood"])
        p = stats.sign_flip(a - b, seed)
        out.append(Comparison(a=focus, b=g, measure="ood_fraction", pairs=int(a.size),
                              a_mean=round(float(a.mean()), 4), b_mean=round(float(b.mean()), 4),
                              a_only=None, b_only=None,
                              test="sign-flip permutation of the mean difference (two-sided)",
                              p=_p(p)))
    return out


def hull(r: RateRow) -> tuple[float, float]:
    """The interval the ranking uses: the hull of the two-stage bootstrap interval (which keeps
    a model's trials together but collapses to a point at a rate of 0 or 1) and the Wilson
    interval (never a point, but too narrow when the seeds differ)."""
    return (min(r.bootstrap[0], r.wilson[0]), max(r.bootstrap[1], r.wilson[1]))


def _ranked(rows: list[GroupRow], measure: str) -> list[str]:
    get = (lambda r: r.goal) if measure == "goal" else (lambda r: r.ood_avoided)
    order = sorted(rows, key=lambda r: -get(r).rate)
    groups = stats.overlapping([hull(get(r)) for r in order])
    parts = []
    for grp in groups:
        names = [f"{order[i].group} {get(order[i]).rate:.2f}" for i in grp]
        parts.append(" ~ ".join(names) if len(names) > 1 else names[0])
    return parts


def ranking(rows: list[GroupRow], comps: list[Comparison], alpha: float = 0.05) -> list[str]:
    """Sentences for the top of nav.md: the order each rate's intervals support (``>`` where
    two neighbours' intervals (:func:`hull`) do not overlap, ``~`` where they do), and the
    paired tests of the focus method that reach ``alpha``."""
    lines = []
    for measure, label in (("goal", "Goal reached"), ("ood_avoided", "OoD avoided")):
        parts = _ranked(rows, measure)
        lines.append(f"{label}, by rate (95 % intervals, the hull of the two-stage bootstrap "
                     f"and Wilson; `~`: intervals overlap, `>`: they do not): "
                     + " > ".join(parts) + ".")
    sig = [c for c in comps if c.p < alpha]
    if comps:
        if sig:
            lines.append("Paired tests of " + comps[0].a + " that reach p < "
                         f"{alpha}: " + "; ".join(
                             f"{c.measure} vs {c.b} ({c.a_mean:.2f} vs {c.b_mean:.2f}, "
                             f"p = {c.p:.3g})" for c in sig) + ".")
        else:
            lines.append(f"No paired test of {comps[0].a} against another row reaches p < "
                         f"{alpha} ({len(comps)} tests): on these trials it cannot be told apart "
                         "from the others.")
    return lines
