"""The linear terrain-class probe: spatial split, logistic fit, cells from gridmaps snapshots."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from bench.probe import cells_from_gridmaps, run_probe, spatial_split, truth_class_at


def test_probe_separable_classes_and_spatial_split() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 40, (3000, 2))
    cls = (xy[:, 0] > 20).astype(int) * 5 + (xy[:, 1] > 20)  # classes 0, 1, 5, 6
    lat = np.stack([cls == 0, cls == 1, cls == 5], 1) + 0.2 * rng.normal(size=(3000, 3))
    test = spatial_split(xy, 4.0, 0.3, seed=1)
    keys = np.floor(xy / 4.0)
    for k in np.unique(keys[test], axis=0)[:20]:  # a held-out block is wholly held out
        assert test[(keys == k).all(axis=1)].all()
    r = run_probe(lat, cls, test)
    assert r.classes == [0, 1, 5, 6]
    assert r.accuracy > 0.95
    assert r.majority_baseline < 0.5
    assert 0.15 < r.n_test / len(cls) < 0.45


def test_cells_from_gridmaps_dedup_and_truth() -> None:
    res, rows, cols = 0.5, 2, 2
    feat = [[1.0, np.nan, 3.0, 4.0], [9.0, 8.0, 7.0, 6.0]]
    table = pa.table({
        "stamp": [1, 2], "center_x": [0.5, 1.0], "center_y": [0.5, 0.5],
        "resolution": [res, res], "rows": [rows, rows], "cols": [cols, cols],
        "is_valid": [[1.0, 1.0, 1.0, 0.0], [1.0, 1.0, 1.0, 1.0]],
        "feat_0": feat, "feat_1": feat, "feat_2": feat,
    })
    xy, lat = cells_from_gridmaps(table, 3)
    # snapshot 1 cells centred at x in {0.25, 0.75}, snapshot 2 at {0.75, 1.25}; y in {0.25, 0.75}
    got = {(round(float(x), 2), round(float(y), 2)): float(v)
           for (x, y), v in zip(xy, lat[:, 0], strict=True)}
    assert got == {(0.25, 0.25): 1.0, (0.75, 0.25): 9.0, (1.25, 0.25): 8.0,
                   (0.25, 0.75): 3.0, (0.75, 0.75): 7.0, (1.25, 0.75): 6.0}
    truth = {"classes": np.array([[0, 1], [2, 3]], np.uint8), "resolution": np.array(1.0),
             "origin": np.array([0.0, 0.0])}
    np.testing.assert_array_equal(truth_class_at(truth, np.array([0.2, 0.9, 5.0]),
                                                 np.array([0.1, 0.2, 5.0])), [0, 1, 3])
