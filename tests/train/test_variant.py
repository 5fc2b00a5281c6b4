"""proposed-epi, the memory-free variant beyond the paper (issue 12): recalls weighted by how
much T^{i-1} knows them (the members' disagreement against the noise they predict) instead of
tau's cut on the total variance, in T^i's adaptation term and in R^i's update. What makes it
differ from proposed happens, it keeps no data, and its seeds give the same numbers vectorised
or one by one."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from ctl_data.datasets import open_dataset
from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.errors import ConfigError
from ctl_data.train.checkpoints import StageCheckpoint, load_stage
from ctl_data.train.config import build_train_config
from ctl_data.train.continual import RunRequest, run_continual
from ctl_data.train.data import load_training_split
from ctl_data.train.ensemble import predict
from ctl_data.train.fit import sampler_for
from ctl_data.train.recall import RecallBatch, RecallStack
from ctl_data.train.registry import method_named
from ctl_data.train.stage import StageInputs, train_stage
from ctl_data.train.terms import (
    Previous,
    StageContext,
    StageTensors,
    below_tau,
    epistemic_weights,
    recall_consistency,
    weighted_recall_consistency,
)

#: The paper's schedule (no early stop, last weights kept), shortened in epochs only.
PAPER_SHORT = ["train.t_budget.max_epochs=60", "train.t_budget.check_every=20",
               "train.r_budget.max_epochs=40", "train.r_budget.check_every=20",
               "train.batch_size=64", "train.recall.loss=elbo", "train.recall.samples_saved=16"]


pytestmark = pytest.mark.usefixtures("one_thread")


def _batch(mu_members: list[list[float]], s2: list[float]) -> RecallBatch:
    """One seed, M members, n recalls of one output: member m's mean of recall j is
    ``mu_members[j][m]``, every member's variance of recall j ``s2[j]``."""
    mu = torch.tensor(mu_members).T[:, :, None]  # (M, n, 1)
    return RecallBatch(torch.zeros(1, len(s2), 3), mu, torch.tensor(s2)[None, :, None]
                       .expand_as(mu).clone())


def test_weights_follow_what_t_knows_not_the_noise() -> None:
    cfg = build_train_config("paper")
    spread = [-1.0, -0.5, 0.0, 0.5, 1.0]  # s2_epi = 0.5
    rb = _batch([[0.0] * 5,                # noisy, known: members agree, s2_ale 3 > tau
                 [0.1 * s for s in spread],  # quiet, known: s2_ale 0.05, s2_epi 0.005
                 spread],                  # quiet, unknown: s2_ale 0.05, s2_epi 0.5 (< tau)
                [3.0, 0.05, 0.05])
    keep = below_tau(rb, cfg)[0].tolist()
    w = epistemic_weights(rb, cfg)[0]
    # tau on s2_ale + s2_epi: removes the noisy recall T knows, keeps the one it does not
    assert keep == [False, True, True]
    assert float(w[0]) == 1.0
    assert float(w[1]) == pytest.approx(1.0 / 1.1)  # r = 0.1
    assert float(w[2]) == pytest.approx(1.0 / 11.0)  # r = 10
    # r is a ratio: scaling the targets (another environment's units) leaves w as it was,
    # while tau's decision flips
    big = _batch([[0.0] * 5, [0.3 * s for s in spread], [3.0 * s for s in spread]],
                 [27.0, 0.45, 0.45])
    torch.testing.assert_close(epistemic_weights(big, cfg), w[None])
    assert below_tau(big, cfg)[0].tolist() == [False, True, False]
    # epi_ratio: where the weight halves; large values weigh every recall ~1 (ngr)
    half = build_train_config("paper", ["train.method.epi_ratio=10"])
    assert float(epistemic_weights(rb, half)[0, 2]) == pytest.approx(0.5)
    flat = epistemic_weights(rb, build_train_config("paper", ["train.method.epi_ratio=1e6"]))
    assert float(flat.min()) > 0.9999


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "2e6"])
def test_epi_ratio_is_bounded(value: str) -> None:
    with pytest.raises(ConfigError, match="epi_ratio"):
        build_train_config("paper", [f"train.method.epi_ratio={value}"])


def _stage(folder: Path, index: int, env: str, envs: list[str], data: Path, method: str,
           prev: StageCheckpoint | None, extra: tuple[str, ...] = ()) -> dict:
    cfg = build_train_config("paper", [*PAPER_SHORT, *extra])
    stage = StageInputs(index, env, envs, data, open_dataset(data), cfg, method_named(method))
    return train_stage(stage, {0: folder}, {0: prev}, {}, f"[{method}] stage {index}")[0]


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "data", envs=2, n=300, seed=4)


@pytest.fixture(scope="module")
def stage1(data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("run") / "proposed-epi" / "seed-0" / "stage-1-d1"
    _stage(folder, 1, "d1", ["d1"], data, "proposed-epi", None)
    return folder


def _context(ck: StageCheckpoint, data: Path, epi_ratio: float) -> StageContext:
    """A stage-2 context with T^1 as both the model and the teacher, and a copy of it moved a
    little as T^2 (so the adaptation term is not zero)."""
    card = open_dataset(data)
    cfg = build_train_config("paper", [*PAPER_SHORT, f"train.method.epi_ratio={epi_ratio}"])
    tr, val = load_training_split(data, "d2", "train", card, ["vx", "wz"]), \
        load_training_split(data, "d2", "val", card, ["vx", "wz"])
    d = StageTensors(ck.norm.x(tr.x), ck.norm.y(tr.y), ck.norm.x(val.x), ck.norm.y(val.y), 16)
    assert ck.recall is not None
    teacher = ck.ensemble.eval().requires_grad_(False)
    model = load_stage(ck.folder).ensemble
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(7)))
    prev = Previous(teacher, RecallStack.from_models([ck.recall]).eval(), [{}])
    sampler = sampler_for(cfg.recall, ck.meta["velocity_limits"], ["vx", "wz"],
                          torch.from_numpy(ck.norm.x_mean[16:]),
                          torch.from_numpy(ck.norm.x_std[16:]))
    return StageContext(model, teacher, prev, d, cfg, sampler, [torch.Generator().manual_seed(3)])


def test_the_adaptation_term_is_proposed_s_reweighted(stage1: Path, data: Path) -> None:
    ck = load_stage(stage1)
    xb = torch.zeros(5, 64, 18)
    plain = recall_consistency(_context(ck, data, 1.0), xb, xb, xb)
    # every recall weighing ~1: the same term as proposed (same recalls, same draws)
    flat = weighted_recall_consistency(_context(ck, data, 1e6), xb, xb, xb)
    assert isinstance(plain, torch.Tensor)
    assert isinstance(flat, torch.Tensor)
    torch.testing.assert_close(flat, plain, rtol=1e-4, atol=1e-6)
    # epi_ratio 1: the recalls T^1 is unsure of count less, and the term changes
    weighted = weighted_recall_consistency(_context(ck, data, 1.0), xb, xb, xb)
    assert isinstance(weighted, torch.Tensor)
    assert not torch.allclose(weighted, plain, rtol=1e-2)


def test_variant_differs_from_proposed_at_stage_2_and_keeps_no_data(
        stage1: Path, data: Path, tmp_path: Path) -> None:
    assert method_named("proposed-epi").memory_free
    ck = load_stage(stage1)
    metas = {m: _stage(tmp_path / m, 2, "d2", ["d1", "d2"], data, m, ck)
             for m in ("proposed", "ngr", "proposed-epi")}
    kept = {m: metas[m]["recall"]["recall_kept_fraction"] for m in metas}
    # the variant weighs recalls, it does not cut them: its kept fraction is the mean weight,
    # below proposed's (T^1 is unsure of recalls whose total variance is below tau)
    assert 0.0 < kept["proposed-epi"] < kept["proposed"] <= 1.0
    t = {m: load_stage(tmp_path / m).ensemble.state_dict() for m in metas}
    # Algorithm 1: proposed and ngr train the same T^2; the variant's weighted term does not
    assert all(torch.equal(t["proposed"][k], t["ngr"][k]) for k in t["proposed"])
    assert any(not torch.equal(t["proposed"][k], t["proposed-epi"][k]) for k in t["proposed"])
    # no past data kept: models only
    assert metas["proposed-epi"]["memory_bytes"]["data"] == 0
    assert not (tmp_path / "proposed-epi" / "memory.safetensors").exists()


def test_noisy_environment_t_knows_keeps_its_weight(stage1: Path, data: Path,
                                                     tmp_path: Path) -> None:
    """After stage 2, d2 is known to T^2 but noisier than tau in d1's units: tau removes d2's
    inputs as recalls as it removes inputs far off the data; the weights keep d2's."""
    ck1 = load_stage(stage1)
    _stage(tmp_path / "s2", 2, "d2", ["d1", "d2"], data, "proposed-epi", ck1)
    ck = load_stage(tmp_path / "s2")
    card = open_dataset(data)
    x = ck.norm.x(load_training_split(data, "d2", "val", card, ["vx", "wz"]).x)
    g = torch.Generator().manual_seed(0)
    off = x.clone()
    off[:, :16] = 6.0 * torch.randn(len(x), 16, generator=g)
    cfg = ck.config
    # tau between d2's noise (in d1's units) and d1's: the case where the two rules disagree
    ale = predict(ck.ensemble, x).s2_ale.max(-1).values
    tau = float(torch.quantile(ale, 0.25))
    cut = build_train_config("paper", [f"train.method.tau={tau}"])
    mu_m, s2_m = ck.ensemble(torch.cat([x, off]))
    rb = RecallBatch(torch.cat([x, off])[None], mu_m.detach(), s2_m.detach())
    keep, w = below_tau(rb, cut)[0], epistemic_weights(rb, cfg)[0]
    n = len(x)
    # tau treats the noisy environment T^2 was trained on like inputs far off every
    # environment (removes most of both); the weights tell them apart
    assert float(keep[:n].float().mean()) <= 0.25
    assert float(keep[n:].float().mean()) <= 0.25
    assert float(w[:n].mean()) > 2.0 * float(w[n:].mean())


def test_vectorised_seeds_equal_per_seed_runs(tmp_path: Path) -> None:
    data = make_synthetic_dataset(tmp_path / "data", envs=3, n=300, seed=3)
    cfg = build_train_config("quick", [
        "train.t_budget.max_epochs=6", "train.t_budget.check_every=1",
        "train.t_budget.patience=2", "train.t_budget.restore_best=true",
        "train.r_budget.max_epochs=6", "train.r_budget.check_every=1",
        "train.r_budget.patience=1", "train.batch_size=64", "train.recall.samples_saved=16",
        "train.recall.loss=elbo"])
    runs = {mode: run_continual(RunRequest(data, ["d1", "d2", "d3"], ["proposed-epi"],
                                           [0, 1, 2], cfg, out=tmp_path / "runs", run_id=mode,
                                           seed_mode=mode))
            for mode in ("vectorised", "per-seed")}
    files = {mode: sorted(run.rglob("*.safetensors")) for mode, run in runs.items()}
    rel = [str(f.relative_to(runs["vectorised"])) for f in files["vectorised"]]
    assert rel == [str(f.relative_to(runs["per-seed"])) for f in files["per-seed"]]
    assert not any(r.endswith("memory.safetensors") for r in rel)
    for a, b in zip(files["vectorised"], files["per-seed"], strict=True):
        ta, tb = load_file(str(a)), load_file(str(b))
        assert ta.keys() == tb.keys()
        for k in ta:
            assert torch.equal(ta[k], tb[k]), f"{a} {k}"
    metrics = {mode: json.loads((run / "metrics.json").read_text())["methods"]
               for mode, run in runs.items()}
    assert metrics["vectorised"] == metrics["per-seed"]
    kept = [json.loads(f.read_text())["recall"]["recall_kept_fraction"]
            for f in sorted(runs["vectorised"].rglob("stage-[23]-*/meta.json"))]
    assert len(kept) == 6
    assert len(set(kept)) > 1
    assert all(0.0 < k < 1.0 and not math.isnan(k) for k in kept)
