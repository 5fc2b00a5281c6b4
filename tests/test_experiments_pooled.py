"""The claim check's 2 x 2 of sampler x filter and its pooling over worlds
(experiments/claim_pooled.py), on hand-made metrics."""

from __future__ import annotations

from typing import Any

import pytest

from experiments import claim_pooled


def _metrics(fm_d1: dict[str, list[float]]) -> dict[str, Any]:
    """Two environments: fm[0][1] is FM on d1 after d2 (also the mean FM)."""
    return {"envs": ["d1", "d2"], "methods": {
        m: {"seeds": {str(s): {"fm": [[None, v], [None, None]]} for s, v in enumerate(vals)}}
        for m, vals in fm_d1.items()}}


def test_sampler_and_filter_effects_pooled_over_worlds() -> None:
    # the sampler lowers FM by 1.0 in both filter cells, the filter changes nothing
    w = {"ngr": [3.0, 4.0], "proposed": [3.0, 4.0], "ngr-seen": [2.0, 3.0],
         "proposed-seen": [2.0, 3.0], "wvn": [5.0, 5.0]}
    parts = [claim_pooled.per_seed(_metrics(w), "a/"), claim_pooled.per_seed(_metrics(w), "b/")]
    values = claim_pooled.merge(parts)
    assert set(values["ngr"]["fm_d1_after_last"]) == {"a/0", "a/1", "b/0", "b/1"}
    out = claim_pooled.sampler_filter(values)["fm_d1_after_last"]
    assert out["sampler_effect"]["mean"] == pytest.approx(-1.0)
    assert out["sampler_effect"]["pairs"] == 4
    assert out["filter_effect"]["mean"] == pytest.approx(0.0)
    assert out["interaction"]["mean"] == pytest.approx(0.0)
    assert out["means"]["proposed-seen"] == pytest.approx(2.5)
    paired = claim_pooled.paired_to_reference(values)
    assert paired["proposed-wvn"]["fm_d1_after_last"]["mean"] == pytest.approx(-1.5)


def test_a_missing_cell_gives_no_2x2() -> None:
    values = claim_pooled.per_seed(_metrics({"ngr": [1.0], "proposed": [1.0]}))
    assert claim_pooled.sampler_filter(values) == {}
