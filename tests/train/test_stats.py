"""Statistics over seeds (ctl_data.train.stats) and the calibration numbers of metrics.json."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from ctl_data.errors import DatasetError
from ctl_data.train import stats
from ctl_data.train.ensemble import Normaliser, VectorEnsemble
from ctl_data.train.evaluate import read_metrics
from ctl_data.train.metrics import calibration, fm_mean_last, paired_comparisons


def test_describe_mean_std_and_interval() -> None:
    vals = [1.0, 2.0, 3.0, 4.0, None, 10.0]
    d = stats.describe(vals)
    assert d["n"] == 5
    assert d["mean"] == pytest.approx(4.0)
    assert d["std"] == pytest.approx(np.std([1, 2, 3, 4, 10], ddof=1))
    lo, hi = d["ci95"]
    assert min(1, 2, 3, 4, 10) <= lo < d["mean"] < hi <= 10
    # seeded: the same values give the same interval
    assert stats.describe(vals)["ci95"] == d["ci95"]


def test_describe_edge_cases() -> None:
    assert stats.describe([]) == {"n": 0, "mean": None, "std": None, "ci95": None}
    assert stats.describe([None, float("nan")])["n"] == 0
    one = stats.describe([2.5])
    assert one == {"n": 1, "mean": 2.5, "std": 0.0, "ci95": [2.5, 2.5]}
    same = stats.describe([1.0, 1.0, 1.0])
    assert same["ci95"] == [1.0, 1.0]
    assert same["std"] == 0.0


def test_bootstrap_interval_covers_the_mean_of_normal_samples() -> None:
    rng = np.random.default_rng(5)
    hits = 0
    for _ in range(60):
        x = rng.normal(3.0, 1.0, size=20).tolist()
        lo, hi = stats.bootstrap_interval(x, seed=1)  # type: ignore[misc]
        hits += lo <= 3.0 <= hi
    # a 95% interval of 20 normal samples: most of 60 intervals hold the true mean
    assert 48 <= hits <= 60


def test_bootstrap_interval_narrows_with_more_seeds() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(0, 1, size=200)
    lo3, hi3 = stats.bootstrap_interval(x[:5].tolist())  # type: ignore[misc]
    lo200, hi200 = stats.bootstrap_interval(x.tolist())  # type: ignore[misc]
    assert hi200 - lo200 < hi3 - lo3


def test_wilcoxon_against_scipy_and_edge_cases() -> None:
    from scipy.stats import wilcoxon

    d = [0.5, 1.2, -0.1, 0.8, 0.9, 1.5, 0.3, 0.7, 1.1, 0.2]
    assert stats.wilcoxon_p(d) == pytest.approx(wilcoxon(d).pvalue)
    assert stats.wilcoxon_p(d) < 0.01  # nine of ten positive
    assert stats.wilcoxon_p([0.0, 0.0, 0.0]) == 1.0
    assert stats.wilcoxon_p([]) is None
    # symmetric differences: no evidence either way
    assert stats.wilcoxon_p([-1.0, 1.0, -2.0, 2.0, -3.0, 3.0]) > 0.5


def test_paired_uses_common_seeds_in_order() -> None:
    a = {"0": 1.0, "1": 2.0, "2": 5.0, "10": 3.0, "3": None}
    b = {"0": 0.5, "1": 1.0, "2": 1.0, "10": 1.0, "3": 1.0, "4": 9.0}
    p = stats.paired(a, b)
    assert p["seeds"] == ["0", "1", "2", "10"]
    assert p["n"] == 4
    assert p["mean"] == pytest.approx((0.5 + 1.0 + 4.0 + 2.0) / 4)
    assert p["wilcoxon_p"] is not None
    assert 0 < p["wilcoxon_p"] <= 1


def test_matrix_and_paired_matrix_cells() -> None:
    m0 = [[1.0, 2.0], [None, 4.0]]
    m1 = [[3.0, 2.0], [None, 6.0]]
    cells = stats.matrix([m0, m1])
    assert cells[1][0] is None
    assert cells[0][0]["mean"] == 2.0  # type: ignore[index]
    assert cells[1][1]["mean"] == 5.0  # type: ignore[index]
    pm = stats.paired_matrix({"0": m0, "1": m1}, {"0": m1, "1": m0})
    assert pm[0][0]["mean"] == 0.0  # type: ignore[index]
    assert pm[0][0]["n"] == 2  # type: ignore[index]
    assert pm[1][0] is None
    assert stats.series([[1.0, None], [3.0]])[1] is None
    assert stats.series([[1.0, 2.0], [3.0]])[1]["n"] == 1  # type: ignore[index]


def test_fmt() -> None:
    assert stats.fmt(None) == "–"
    assert stats.fmt(stats.describe([1.0])) == "1.00"
    text = stats.fmt(stats.describe([1.0, 2.0, 3.0]))
    assert text.startswith("2.00 ± 1.00 [")
    assert text.endswith("]")
    assert stats.fmt(stats.describe([1.0, 2.0]), interval=False) == "1.50 ± 0.71"
    assert stats.fmt_p(0.5) == "0.500"
    assert stats.fmt_p(1e-5) == "1.0e-05"


def test_fm_mean_last_and_paired_comparisons() -> None:
    fm = [[None, 0.2, 0.4], [None, None, 0.6], [None, None, None]]
    assert fm_mean_last(fm) == pytest.approx(0.5)
    assert fm_mean_last([[None]]) is None
    nll = [[1.0, 1.0, 1.0], [None, 1.0, 1.0], [None, None, 1.0]]

    def seed(x: float) -> dict:
        return {"nll": nll, "fm": [[None, x, x], [None, None, x], [None, None, None]]}

    methods = {"proposed": {"seeds": {"0": seed(0.1), "1": seed(0.2)}},
               "wvn": {"seeds": {"0": seed(0.5), "1": seed(0.9)}}}
    out = paired_comparisons(methods)
    assert list(out) == ["proposed-wvn"]
    assert out["proposed-wvn"]["fm"][0][2]["mean"] == pytest.approx(-0.55)
    assert out["proposed-wvn"]["fm_mean_last"]["mean"] == pytest.approx(-0.55)
    assert paired_comparisons({"wvn": methods["wvn"]}) == {}


def _ensemble(noise_scale: float) -> tuple[VectorEnsemble, Normaliser]:
    """An ensemble that predicts mu = 0 and s2 = softplus(bias) + 1e-5 everywhere."""
    torch.manual_seed(0)
    ens = VectorEnsemble(3, 2, [4], members=3)
    with torch.no_grad():
        for p in ens.parameters():
            p.zero_()
        # softplus(b) = noise_scale ** 2
        ens.b_var.fill_(math.log(math.expm1(noise_scale ** 2)))
    norm = Normaliser(np.zeros(3, np.float32), np.ones(3, np.float32), np.zeros(2, np.float32),
                      np.ones(2, np.float32))
    return ens, norm


def test_calibration_coverage_of_a_known_gaussian() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20000, 3)).astype(np.float32)
    y = rng.normal(size=(20000, 2)).astype(np.float32)  # N(0, 1) targets
    ens, norm = _ensemble(1.0)
    cal = calibration(ens, norm, x, y)
    assert cal["coverage95"] == pytest.approx(0.95, abs=0.01)
    assert cal["s2_epi_median"] == pytest.approx(0.0, abs=1e-9)
    assert cal["s2_ale_median"] == pytest.approx(1.0, rel=1e-3)
    assert cal["nll"] == pytest.approx(0.5 * math.log(2 * math.pi) + 0.5, abs=0.02)
    # an over-confident model (s = 0.5 for unit noise) covers ~68% (|z| <= 0.98)
    tight = calibration(*_ensemble(0.5), x, y)
    assert tight["coverage95"] == pytest.approx(0.673, abs=0.015)
    assert tight["nll"] > cal["nll"]


def test_read_metrics_checks_the_format(tmp_path: Path) -> None:
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps({"format_version": "2.0", "envs": [], "methods": {}}))
    assert read_metrics(path)["envs"] == []
    path.write_text(json.dumps({"format_version": "3.0", "envs": [], "methods": {}}))
    with pytest.raises(DatasetError, match=r"metrics\.json: written with run metrics format v3\.0"):
        read_metrics(path)
    path.write_text(json.dumps({"envs": [], "methods": {}}))  # unversioned = 1.0
    with pytest.raises(DatasetError, match=r"v1\.0"):
        read_metrics(path)
    path.write_text("{")
    with pytest.raises(DatasetError, match="cannot read"):
        read_metrics(path)
