"""proposed-seen (issue 12): proposed with v^r drawn where the robot drove in the past
environments (a histogram of the velocities carried in the checkpoint's meta) instead of
uniformly in the robot's limits. The histogram, the sampler, and the method end to end: it
differs from proposed at stage 2, keeps no data, and its recalls lie where d1 was driven."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from ctl_data.datasets import open_dataset
from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.errors import DatasetError
from ctl_data.train.checkpoints import MetaLimits, StageCheckpoint, load_stage
from ctl_data.train.config import build_train_config
from ctl_data.train.data import load_training_split, seen_velocities
from ctl_data.train.fit import sampler_for
from ctl_data.train.registry import method_named
from ctl_data.train.stage import StageInputs, train_stage

PAPER_SHORT = ["train.t_budget.max_epochs=40", "train.t_budget.check_every=20",
               "train.r_budget.max_epochs=40", "train.r_budget.check_every=20",
               "train.batch_size=64", "train.recall.loss=elbo", "train.recall.samples_saved=64"]
LIMITS = {"low": [0.0, -1.0], "high": [1.0, 1.0]}

pytestmark = pytest.mark.usefixtures("one_thread")


def test_histogram_gives_each_environment_an_equal_share() -> None:
    rng = np.random.default_rng(0)
    d1 = np.c_[rng.uniform(0.0, 0.25, 900), rng.uniform(-0.1, 0.1, 900)]
    d2 = np.c_[rng.uniform(0.75, 1.0, 100), rng.uniform(0.5, 1.0, 100)]
    one = seen_velocities(d1, LIMITS, bins=8)
    assert one["envs"] == 1
    # vx in [0, 0.25) -> bins 0-1; wz in [-0.1, 0.1] -> bins 3-4 of 8 over [-1, 1]
    assert {tuple(c) for c in one["cells"]} <= {(i, j) for i in (0, 1) for j in (3, 4)}
    assert sum(one["mass"]) == pytest.approx(1.0)
    two = seen_velocities(d2, {**LIMITS, "seen": one}, bins=8)
    assert two["envs"] == 2
    mass = dict(zip(map(tuple, two["cells"]), two["mass"], strict=True))
    # 900 rows against 100: each environment still holds half the mass
    assert sum(w for c, w in mass.items() if c[0] <= 1) == pytest.approx(0.5)
    assert sum(w for c, w in mass.items() if c[0] >= 6) == pytest.approx(0.5)
    # values outside the limits fall into the edge bins; the carried bins must match
    edge = seen_velocities(np.array([[5.0, -5.0]]), LIMITS, bins=8)
    assert edge["cells"] == [[7, 0]]
    with pytest.raises(DatasetError, match="4 bins carried, 8 asked"):
        seen_velocities(d2, {**LIMITS, "seen": seen_velocities(d1, LIMITS, bins=4)}, bins=8)
    with pytest.raises(DatasetError, match="seen velocities"):
        seen_velocities(np.zeros((0, 2)), LIMITS)
    # the meta schema checks it
    MetaLimits.model_validate({**LIMITS, "seen": two})
    with pytest.raises(ValidationError, match="sum to 1"):
        MetaLimits.model_validate({**LIMITS, "seen": {**two, "mass": [0.1] * len(two["mass"])}})


def test_seen_sampler_draws_only_where_the_robot_drove() -> None:
    rng = np.random.default_rng(1)
    d1 = np.c_[rng.uniform(0.0, 0.25, 500), rng.uniform(-0.1, 0.1, 500)]
    limits = {**LIMITS, "seen": seen_velocities(d1, LIMITS)}
    cfg = build_train_config("paper")
    mean, std = torch.tensor([0.5, 0.0]), torch.tensor([0.2, 0.4])
    seen = sampler_for(cfg.recall, limits, ["vx", "wz"], mean, std, "seen")
    raw = seen.sample_raw(4000, torch.Generator().manual_seed(0))
    # within the occupied cells (16 bins: vx bins 0-3 -> [0, 0.25); wz bins 7-8 -> [-0.125,
    # 0.125)), within the limits, the same draws from the same generator
    assert float(raw[:, 0].min()) >= 0.0
    assert float(raw[:, 0].max()) <= 0.25 + 1e-6
    assert float(raw[:, 1].abs().max()) <= 0.125 + 1e-6
    again = seen.sample_raw(4000, torch.Generator().manual_seed(0))
    assert torch.equal(raw, again)
    z = seen.sample(10, None, torch.Generator().manual_seed(0))
    torch.testing.assert_close(z * std + mean, seen.sample_raw(10, torch.Generator()
                                                               .manual_seed(0)))
    # the paper's sampler covers the limits; the method's mode overrides the config's
    uniform = sampler_for(cfg.recall, limits, ["vx", "wz"], mean, std).sample_raw(
        4000, torch.Generator().manual_seed(0))
    assert float(uniform[:, 1].abs().max()) > 0.9
    with pytest.raises(ValueError, match="seen"):
        sampler_for(cfg.recall, LIMITS, ["vx", "wz"], mean, std, "seen").sample_raw(4)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "data", envs=2, n=300, seed=4)


def _stage(folder: Path, index: int, env: str, envs: list[str], data: Path, method: str,
           prev: StageCheckpoint | None) -> dict:
    cfg = build_train_config("paper", PAPER_SHORT)
    stage = StageInputs(index, env, envs, data, open_dataset(data), cfg, method_named(method))
    return train_stage(stage, {0: folder}, {0: prev}, {}, f"[{method}] stage {index}")[0]


def test_proposed_seen_differs_from_proposed_and_recalls_where_d1_was_driven(
        data: Path, tmp_path: Path) -> None:
    spec = method_named("proposed-seen")
    assert spec.memory_free
    assert spec.velocity_sampling == "seen"
    assert not spec.in_all
    meta1 = _stage(tmp_path / "s1", 1, "d1", ["d1"], data, "proposed-seen", None)
    seen1 = meta1["velocity_limits"]["seen"]
    assert seen1["envs"] == 1
    ck1 = load_stage(tmp_path / "s1")
    assert ck1.meta["velocity_limits"]["seen"] == seen1
    # stage 1 trains as proposed's does (no recall is drawn before stage 2)
    _stage(tmp_path / "p1", 1, "d1", ["d1"], data, "proposed", None)
    t1 = {m: load_stage(tmp_path / m).ensemble.state_dict() for m in ("s1", "p1")}
    assert all(torch.equal(t1["s1"][k], t1["p1"][k]) for k in t1["s1"])
    metas = {m: _stage(tmp_path / m, 2, "d2", ["d1", "d2"], data, m, ck1)
             for m in ("proposed", "proposed-seen")}
    assert metas["proposed-seen"]["velocity_limits"]["seen"]["envs"] == 2
    t = {m: load_stage(tmp_path / m).ensemble.state_dict() for m in metas}
    assert any(not torch.equal(t["proposed"][k], t["proposed-seen"][k]) for k in t["proposed"])
    assert metas["proposed-seen"]["memory_bytes"]["data"] == 0
    # the histogram is memory beyond the parameters: counted for the seen sampler only
    seen2 = metas["proposed-seen"]["velocity_limits"]["seen"]
    hist = metas["proposed-seen"]["memory_bytes"]["histogram"]
    assert hist == 4 * len(seen2["cells"]) * 2 + 8 * len(seen2["mass"]) > 0
    assert metas["proposed"]["memory_bytes"]["histogram"] == 0
    mb = metas["proposed-seen"]["memory_bytes"]
    assert mb["total"] == mb["models"] + mb["data"] + hist
    assert not (tmp_path / "proposed-seen" / "memory.safetensors").exists()
    # what T^2 was adapted on: recalls of R^1 at d1's velocities (the stage-1 histogram)
    card = open_dataset(data)
    v1 = load_training_split(data, "d1", "train", card, ["vx", "wz"]).v
    sampler = sampler_for(ck1.config.recall, ck1.meta["velocity_limits"], ["vx", "wz"],
                          torch.from_numpy(ck1.norm.x_mean[16:]),
                          torch.from_numpy(ck1.norm.x_std[16:]), "seen")
    raw = sampler.sample_raw(2000, torch.Generator().manual_seed(0)).numpy()
    lim = ck1.meta["velocity_limits"]
    width = (np.asarray(lim["high"]) - np.asarray(lim["low"])) / 16
    lo, hi = v1.min(0) - width, v1.max(0) + width
    assert ((raw >= lo) & (raw <= hi)).all()
    json.dumps(metas["proposed-seen"]["velocity_limits"])  # meta stays plain JSON
