"""Table IV statistics: intervals, paired tests, the rows and the ranking (small, exact cases)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import ctl_data.nav.stats as stats
import ctl_data.nav.table as table
from ctl_data.nav.results import MethodResult, Summary, TrialResult


def test_wilson_matches_the_closed_form() -> None:
    lo, hi = stats.wilson(7, 10)
    assert (round(lo, 4), round(hi, 4)) == (0.3968, 0.8922)  # the textbook 7/10 interval
    assert stats.wilson(0, 10)[0] == 0.0
    assert stats.wilson(10, 10)[1] == pytest.approx(1.0)
    assert stats.wilson(0, 0) == (0.0, 1.0)


def test_two_stage_bootstrap_widens_with_disagreeing_seeds() -> None:
    same = np.array([[1, 0, 1, 0, 1, 0, 1, 0, 1, 0]] * 4)  # every seed: 5/10
    split = np.array([[1] * 10, [0] * 10, [1] * 10, [0] * 10])  # two good, two bad models
    a, b = stats.bootstrap_rate(same), stats.bootstrap_rate(split)
    assert a[0] < 0.5 < a[1]
    assert b[0] < 0.5 < b[1]
    assert (b[1] - b[0]) > 1.5 * (a[1] - a[0])  # the seeds' disagreement is counted
    assert stats.bootstrap_rate(split, seed=3) == stats.bootstrap_rate(split, seed=3)
    assert stats.bootstrap_rate(np.ones((3, 4))) == (1.0, 1.0)
    with pytest.raises(ValueError, match="non-empty"):
        stats.bootstrap_rate(np.zeros((0, 3)))


def test_exact_mcnemar_is_a_binomial_test_on_discordant_pairs() -> None:
    a = np.array([1, 1, 1, 1, 1, 1, 0, 0, 1, 1], bool)
    b = np.array([0, 0, 0, 0, 0, 0, 0, 0, 1, 1], bool)
    n10, n01, p = stats.mcnemar_exact(a, b)
    assert (n10, n01) == (6, 0)
    assert p == pytest.approx(2 / 2**6)
    assert stats.mcnemar_exact(a, a)[2] == 1.0
    _, _, p1 = stats.mcnemar_exact(np.array([1, 0], bool), np.array([0, 1], bool))
    assert p1 == 1.0


def test_sign_flip_is_exact_for_few_pairs_and_seeded_for_many() -> None:
    d = np.array([0.3, 0.2, 0.4, 0.1, 0.0])
    assert stats.sign_flip(d) == pytest.approx(2 / 16)  # only all + and all - reach it
    assert stats.sign_flip(np.zeros(5)) == 1.0
    big = np.r_[np.full(30, 0.2), np.full(10, -0.2)]
    p = stats.sign_flip(big, seed=1)
    assert p == stats.sign_flip(big, seed=1)
    assert 0.0 < p < 0.05


def test_paired_rows_repeat_a_reference_over_the_seeds() -> None:
    a, b = stats.paired(np.zeros((3, 4)), np.ones((1, 4)))
    assert a.shape == b.shape == (3, 4)
    with pytest.raises(ValueError, match="same pairs"):
        stats.paired(np.zeros((2, 3)), np.zeros((2, 4)))


def _trial(i: int, reached: bool, ood: float) -> TrialResult:
    return TrialResult(trial=i, reached=reached, time_to_goal_s=10.0 + i if reached else None,
                       path_length_m=12.0, ood_fraction=ood, entered_ood=ood > 0,
                       mean_slip_x=0.0, mean_slip_z=0.0, mean_s2=None, mean_r=None, map_r={},
                       final_distance_m=0.5, sim_s=12.0, fallbacks=0, path=[[0.0, 0.0]])


def _method(group: str, seed: int | None, goals: list[bool], ood: list[float],
            kind: str = "model") -> MethodResult:
    trials = [_trial(i, g, o) for i, (g, o) in enumerate(zip(goals, ood, strict=True))]
    s = Summary(trials=len(trials), goal_reached=sum(goals), ood_avoided=0,
                mean_time_to_goal_s=None, mean_path_length_m=12.0, mean_ood_fraction=0.0,
                mean_slip_x=0.0, mean_slip_z=0.0, mean_s2=None, mean_r=None, map_r={})
    return MethodResult(name=f"{group}/{seed}", kind=kind, info={"seed": seed}, trials=trials,
                        summary=s, group=group)


def test_rows_comparisons_and_ranking_of_a_small_table() -> None:
    n = 10
    methods = [_method("proposed", s, [True] * n, [0.0] * n) for s in (1, 0)]
    methods += [_method("wvn", s, [i < 2 for i in range(n)], [0.3] * n) for s in (0, 1)]
    methods += [_method("oracle", None, [True] * n, [0.0] * n, kind="oracle")]
    rows = table.group_rows(methods)
    assert [r.group for r in rows] == ["proposed", "wvn", "oracle"]
    p = rows[0]
    assert p.seeds == [0, 1]  # seed order, whatever the input order
    assert (p.goal.k, p.goal.n) == (20, 20)
    assert rows[1].goal.k == 4
    assert rows[1].ood_avoided.k == 0
    assert math.isclose(rows[1].mean_ood_fraction, 0.3)
    comps = table.comparisons(methods)
    goal_wvn = next(c for c in comps if c.b == "wvn" and c.measure == "goal")
    assert (goal_wvn.a_only, goal_wvn.b_only, goal_wvn.pairs) == (16, 0, 20)
    assert goal_wvn.p == pytest.approx(2 / 2**16, abs=1e-5)
    ood_wvn = next(c for c in comps if c.b == "wvn" and c.measure == "ood_avoided")
    assert ood_wvn.a_only == 20  # 2 / 2**20 = 1.9e-6: kept to 3 significant digits, not 0
    assert ood_wvn.p == pytest.approx(2 / 2**20, rel=1e-2)
    assert ood_wvn.p > 0
    oracle = next(c for c in comps if c.b == "oracle" and c.measure == "goal")
    assert oracle.pairs == 20
    assert oracle.p == 1.0
    text = table.ranking(rows, comps)
    assert text[0].startswith("Goal reached")
    # wvn's 4/20 interval reaches neither the focus nor the oracle (20/20 and 10/10)
    assert "proposed 1.00 ~ oracle 1.00 > wvn 0.20" in text[0]
    assert "goal vs wvn" in text[2]


def test_a_group_whose_models_drove_different_trials_is_refused() -> None:
    methods = [_method("proposed", 0, [True] * 3, [0.0] * 3),
               _method("proposed", 1, [True] * 2, [0.0] * 2)]
    with pytest.raises(ValueError, match="different numbers of trials"):
        table.group_rows(methods)
