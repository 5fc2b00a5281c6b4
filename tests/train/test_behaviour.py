"""Behaviour of the trainer on small generated data (issue 12): the paper's schedule keeps the
last weights, T^1 is uncertain off the data, the tau filter removes recalls and then proposed and
ngr differ, recalled states are physically possible, and the configurable inputs, label timing,
recall losses and cm updates do what their names say."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from ctl_data.datasets import open_dataset
from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.errors import DatasetError
from ctl_data.train.checkpoints import StageCheckpoint, load_stage
from ctl_data.train.config import BudgetConfig, RecallConfig, build_train_config
from ctl_data.train.data import load_training_split, velocity_limits
from ctl_data.train.ensemble import VectorEnsemble, predict
from ctl_data.train.fit import _early_stopping_fit, sampler_for
from ctl_data.train.recall import (
    RecallBatch,
    RecallStack,
    recall,
    recall_loss,
    tau_filter,
)
from ctl_data.train.registry import method_named
from ctl_data.train.stage import StageInputs, train_stage
from ctl_data.train.terms import (
    Previous,
    StageContext,
    StageTensors,
    keep_all,
    replay_per_env,
    union_with_memory,
)

ALL_V = ["vx", "wz", "v_cmd", "w_cmd"]
#: The paper's schedule (no early stop, last weights kept), shortened in epochs only.
PAPER_SHORT = ["train.t_budget.max_epochs=60", "train.t_budget.check_every=20",
               "train.r_budget.max_epochs=40", "train.r_budget.check_every=20",
               "train.batch_size=64", "train.recall.loss=elbo", "train.recall.samples_saved=16"]


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "data", envs=2, n=300, seed=4)


def _stage(folder: Path, index: int, env: str, envs: list[str], data: Path, method: str,
           overrides: list[str], prev: StageCheckpoint | None) -> dict:
    cfg = build_train_config("paper", overrides)
    stage = StageInputs(index, env, envs, data, open_dataset(data), cfg, method_named(method))
    return train_stage(stage, {0: folder}, {0: prev}, {}, f"[{method}] stage {index}")[0]


@pytest.fixture(scope="module")
def stage1(data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("run") / "proposed" / "seed-0" / "stage-1-d1"
    _stage(folder, 1, "d1", ["d1"], data, "proposed", PAPER_SHORT, None)
    return folder


def test_paper_budget_keeps_the_last_weights() -> None:
    cfg = build_train_config("paper")
    assert not cfg.t_budget.restore_best
    assert not cfg.r_budget.restore_best
    assert build_train_config("quick").t_budget.restore_best
    # two seeds trained together: seed 0's validation gets worse after its 2nd check and it
    # stops at its 4th (patience 2); seed 1 improves every check and runs all 5 epochs
    vals = {0: [3.0, 1.0, 2.0, 4.0, 5.0], 1: [5.0, 4.0, 3.0, 2.0, 1.0]}
    for restore, want in ((False, [4.0, 5.0]), (True, [2.0, 5.0])):
        w = torch.nn.Linear(1, 2, bias=False)  # weight (2, 1): one row per seed
        with torch.no_grad():
            w.weight.fill_(0.0)
        checks = iter(range(5))
        seen_active: list[list[bool]] = []

        def epoch(active: list[bool], w: torch.nn.Linear = w,
                  seen: list[list[bool]] = seen_active) -> list[float]:
            seen.append(active)
            with torch.no_grad():
                w.weight += 1.0  # every row moves, stopped or not
            return [0.0, 0.0]

        def val(checks: Iterator[int] = checks) -> list[float]:
            i = next(checks)
            return [vals[0][i], vals[1][i]]

        budget = BudgetConfig(max_epochs=5, check_every=1, patience=2, restore_best=restore)
        res = _early_stopping_fit(w, 2, budget, epoch, val)
        assert [r.epochs for r in res] == [4, 5]
        assert [r.best_val for r in res] == [1.0, 1.0]
        assert len(res[0].train_losses) == 4
        assert seen_active[-1] == [False, True]
        assert w.weight.detach()[:, 0].tolist() == want


def test_t1_is_uncertain_off_the_data_and_the_filter_removes_such_recalls(
        stage1: Path, data: Path) -> None:
    ck = load_stage(stage1)
    assert ck.meta["traversability"]["epochs"] == 60  # never stopped early
    card = open_dataset(data)
    val = load_training_split(data, "d1", "val", card, ["vx", "wz"])
    real = ck.norm.x(val.x)
    g = torch.Generator().manual_seed(0)
    off = real[torch.randint(len(real), (1000,), generator=g)].clone()
    off[:, :16] = 6.0 * torch.randn(1000, 16, generator=g)  # independent features, far off d1
    tau = ck.config.method.tau
    s2_off = predict(ck.ensemble, off).s2.max(-1).values
    s2_real = predict(ck.ensemble, real).s2.max(-1).values
    assert float((s2_off >= tau).float().mean()) > 0.5
    assert float((s2_real < tau).float().mean()) > 0.9
    x = torch.cat([real, off])
    mu_m, s2_m = ck.ensemble(x)
    keep = tau_filter(RecallBatch(x[None], mu_m, s2_m), tau)[0]
    assert float(keep[:len(real)].float().mean()) > 0.9
    assert float(keep[len(real):].float().mean()) < 0.5


def test_proposed_and_ngr_differ_after_stage_2_when_the_filter_removed_something(
        stage1: Path, data: Path, tmp_path: Path) -> None:
    ck = load_stage(stage1)
    p = 16
    sampler = sampler_for(ck.config.recall, ck.meta["velocity_limits"], ck.columns["v_columns"],
                          torch.from_numpy(ck.norm.x_mean[p:]), torch.from_numpy(ck.norm.x_std[p:]))
    assert ck.recall is not None
    rb = recall(RecallStack.from_models([ck.recall]), ck.ensemble, sampler, 2000, None,
                [torch.Generator().manual_seed(0)])
    s2 = rb.moments.s2.max(-1).values[0]
    # a tau inside the recalls' variance range, so the filter removes some and keeps some
    tau = float(torch.quantile(s2, 0.5))
    over = [*PAPER_SHORT, f"train.method.tau={tau}"]
    metas = {m: _stage(tmp_path / m, 2, "d2", ["d1", "d2"], data, m, over, ck)
             for m in ("proposed", "ngr")}
    kept = metas["proposed"]["recall"]["recall_kept_fraction"]
    assert 0.0 < kept < 1.0
    assert metas["ngr"]["recall"]["recall_kept_fraction"] == 1.0
    a, b = load_stage(tmp_path / "proposed"), load_stage(tmp_path / "ngr")
    # Algorithm 1: T^2 uses R^1 only, the same for both; R^2 saw different recalls
    for t_a, t_b in zip(a.ensemble.state_dict().values(), b.ensemble.state_dict().values(),
                        strict=True):
        assert torch.equal(t_a, t_b)
    assert a.recall is not None
    assert b.recall is not None
    assert any(not torch.equal(r_a, r_b) for r_a, r_b in
               zip(a.recall.state_dict().values(), b.recall.state_dict().values(), strict=True))
    held = metas["proposed"]["recall"]["heldout"]
    assert set(held) == {"reconstruction", "mean_reference", "spread", "spread_ok", "mmd2",
                         "mmd2_threshold", "mmd_p", "mmd_rows", "indistinguishable"}
    assert 0.0 < held["mmd_p"] <= 1.0
    assert set(metas["proposed"]["recall"]["heldout_per_env"]) == {"d1", "d2"}
    # R^2 against d1 and d2's val rows pooled alike: neither environment's own numbers
    seen = metas["proposed"]["recall"]["heldout_seen"]
    assert set(seen) == set(held)
    per_env = metas["proposed"]["recall"]["heldout_per_env"]
    assert seen["mean_reference"] not in {q["mean_reference"] for q in per_env.values()}


def test_recalled_states_are_physically_possible(data: Path) -> None:
    card = open_dataset(data)
    d1 = load_training_split(data, "d1", "train", card, ALL_V)
    lim = velocity_limits(card, d1.v, ALL_V)
    low, high = np.asarray(lim["low"]), np.asarray(lim["high"])
    assert set(lim["ratios"]) == {"vx", "wz"}
    cfg = build_train_config("paper", ["train.v_columns=[vx,wz,v_cmd,w_cmd]"])
    mean, std = torch.zeros(4), torch.ones(4)
    raw = sampler_for(cfg.recall, lim, ALL_V, mean, std).sample(20000, generator=torch.Generator()
                                                         .manual_seed(1)).numpy()
    assert (raw >= low - 1e-6).all()
    assert (raw <= high + 1e-6).all()
    for name, (cmd, lo, hi) in lim["ratios"].items():
        i, j = ALL_V.index(name), ALL_V.index(cmd)
        big = np.abs(raw[:, j]) > 1e-3
        ratio = raw[big, i] / raw[big, j]
        clipped = (raw[big, i] <= low[i] + 1e-6) | (raw[big, i] >= high[i] - 1e-6)
        assert ((ratio >= lo - 1e-4) & (ratio <= hi + 1e-4) | clipped).all()
    # the data's own pairs lie inside the range the sampler uses (1-99%)
    r_data = d1.v[:, 0] / d1.v[:, 2]
    assert np.mean((r_data >= lim["ratios"]["vx"][1]) & (r_data <= lim["ratios"]["vx"][2])) > 0.9
    # the paper's two columns: uniform within the robot limits
    two = velocity_limits(card, d1.v[:, :2], ["vx", "wz"])
    assert two["ratios"] == {}
    paper = build_train_config("paper").recall
    raw2 = sampler_for(paper, two, ["vx", "wz"], mean[:2], std[:2]).sample(5000).numpy()
    assert (raw2 >= np.asarray(two["low"])).all()
    assert (raw2 <= np.asarray(two["high"])).all()


def test_inputs_and_label_timing(data: Path) -> None:
    card = open_dataset(data)
    two = load_training_split(data, "d1", "train", card, ["vx", "wz"])
    four = load_training_split(data, "d1", "train", card, ALL_V)
    assert two.v.shape[1] == 2
    assert four.v.shape[1] == 4
    np.testing.assert_array_equal(two.v, four.v[:, :2])
    np.testing.assert_array_equal(two.y, four.y)
    with pytest.raises(DatasetError, match="no velocity column"):
        load_training_split(data, "d1", "train", card, ["vx", "speed"])
    nxt = load_training_split(data, "d1", "train", card, ["vx", "wz"], "next")
    # synthetic rows are states 0.1 s apart (stamp = row index): the next state's label is the
    # label of row index + 1 of whatever split holds it; the last state has none
    import pyarrow as pa

    from ctl_data.datasets.read import load_split as rows
    every = pa.concat_tables([rows(card, "d1", s, ["stamp", "xi_x"]) for s in
                              ("train", "val", "test")])
    by_stamp = dict(zip(every.column("stamp").to_pylist(), every.column("xi_x").to_pylist(),
                        strict=True))
    tr = rows(card, "d1", "train", ["stamp", "xi_x"]).column("stamp").to_pylist()
    want = [by_stamp[s + 100_000_000] for s in tr if s + 100_000_000 in by_stamp]
    np.testing.assert_allclose(nxt.y[:, 0], np.asarray(want, dtype=np.float32))
    assert len(nxt) == len(want) >= len(two) - 1


def test_recall_losses_by_name() -> None:
    model = RecallStack(1, 4, 2, [8], latent=3, generators=[torch.Generator().manual_seed(0)])
    g = torch.Generator().manual_seed(2)
    phi, v = torch.randn(1, 16, 4, generator=g), torch.randn(1, 16, 2, generator=g)
    w = torch.ones(1, 16)
    losses = {}
    for name in ("released", "elbo", "infovae"):
        with torch.no_grad():
            losses[name] = float(recall_loss(model, phi, v, w, RecallConfig(loss=name),
                                             [torch.Generator().manual_seed(1)])[0])
    # the same noise in each (the reparameterisation draw, then the prior draw)
    g1 = torch.Generator().manual_seed(1)
    with torch.no_grad():
        mu, logvar = model.encode(phi, v)
        z = mu + torch.randn(16, 3, generator=g1) * torch.exp(0.5 * logvar)
        rec = model.decode(v, z)
    prior = torch.randn(16, 3, generator=g1)
    z, rec, mu, logvar, ph = z[0], rec[0], mu[0], logvar[0], phi[0]
    kl = float((0.5 * (mu**2 + logvar.exp() - 1.0 - logvar)).sum(-1).mean())
    se = (rec - ph) ** 2
    assert losses["elbo"] == pytest.approx(float(se.sum(-1).mean()) + kl, rel=1e-5)

    def k_mean(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:  # the released kernel
        return torch.exp(-((a[:, None] - b[None]) ** 2).mean(-1) / 6.0)
    mmd = float(k_mean(prior, prior).mean() + k_mean(z, z).mean() - 2 * k_mean(prior, z).mean())
    assert losses["released"] == pytest.approx(float(se.mean()) + kl + 99 / (16 * 15) * mmd,
                                               rel=1e-5)

    def k_sum(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.exp(-((a[:, None] - b[None]) ** 2).sum(-1) / 6.0)
    off = (k_sum(z, z).sum() - k_sum(z, z).diagonal().sum() + k_sum(prior, prior).sum()
           - k_sum(prior, prior).diagonal().sum())
    mmd_sum = float(off - 2.0 * k_sum(z, prior).sum() * 15 / 16)
    assert losses["infovae"] == pytest.approx(losses["elbo"] + 100 / (16 * 15) * mmd_sum,
                                              rel=1e-4, abs=1e-5)
    # weight 0 rows are left out: the loss over 16 rows with 6 zeroed = the loss over the 10
    half = torch.cat([torch.ones(1, 10), torch.zeros(1, 6)], 1)
    for name in ("released", "elbo", "infovae"):
        with torch.no_grad():
            masked = recall_loss(model, phi, v, half, RecallConfig(loss=name),
                                 [torch.Generator().manual_seed(1)])
        cut = _first_rows_loss(model, phi, v, name, 10)
        assert float(masked[0]) == pytest.approx(cut, rel=1e-4, abs=1e-5)


def _first_rows_loss(model: RecallStack, phi: torch.Tensor, v: torch.Tensor, name: str,
                     n: int) -> float:
    """The loss of the first n rows alone, with the noise the full batch would draw for them."""
    g = torch.Generator().manual_seed(1)
    eps, prior = torch.randn(16, 3, generator=g)[:n], torch.randn(16, 3, generator=g)[:n]
    with torch.no_grad():
        mu, logvar = model.encode(phi[:, :n], v[:, :n])
        z = mu + eps * torch.exp(0.5 * logvar)
        rec = model.decode(v[:, :n], z)
    z, mu, logvar = z[0], mu[0], logvar[0]
    se = (rec[0] - phi[0, :n]) ** 2
    kl = float((0.5 * (mu**2 + logvar.exp() - 1.0 - logvar)).sum(-1).mean())
    if name == "released":
        def k(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            return torch.exp(-((a[:, None] - b[None]) ** 2).mean(-1) / 6.0)
        mmd = float(k(prior, prior).mean() + k(z, z).mean() - 2 * k(prior, z).mean())
        return float(se.mean()) + kl + 99 / (n * (n - 1)) * mmd
    out = float(se.sum(-1).mean()) + kl
    if name == "infovae":
        def ks(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            return torch.exp(-((a[:, None] - b[None]) ** 2).sum(-1) / 6.0)
        off = (ks(z, z).sum() - ks(z, z).diagonal().sum() + ks(prior, prior).sum()
               - ks(prior, prior).diagonal().sum())
        out += 100 / (n * (n - 1)) * float(off - 2.0 * ks(z, prior).sum() * (n - 1) / n)
    return out


def test_cm_union_and_per_env_lambda() -> None:
    torch.manual_seed(0)
    d = [StageTensors(torch.randn(n, 3), torch.randn(n, 2), torch.zeros(1, 3), torch.zeros(1, 2),
                      1) for n in (10, 7, 5)]
    cfg = build_train_config("paper")
    mem = keep_all(keep_all({}, d[0], cfg), d[1], cfg)
    assert mem["stage"].tolist() == [0] * 10 + [1] * 7
    x, y = union_with_memory(Previous(memory=[mem]), d[2], cfg)
    assert len(x) == len(y) == 22
    torch.testing.assert_close(x[:17], mem["x"])
    torch.testing.assert_close(x[17:], d[2].train_x)
    released = build_train_config("paper", ["train.method.cm_update=per_env_lambda"])
    x, _ = union_with_memory(Previous(memory=[mem]), d[2], released)
    assert x is d[2].train_x
    # the released term: one NLL per past environment, summed
    ens = VectorEnsemble(3, 2, [4], members=4)  # 2 seeds x 2 members
    gens = [torch.Generator().manual_seed(0), torch.Generator().manual_seed(1)]
    ctx = StageContext(ens, ens, Previous(memory=[mem, mem]), d[2], released, None, gens)
    term = replay_per_env(ctx, d[2].train_x, torch.zeros(1), torch.zeros(1))
    assert isinstance(term, torch.Tensor)
    assert term.shape == (4,)
    assert replay_per_env(StageContext(ens, ens, Previous(memory=[mem, mem]), d[2], cfg, None,
                                       gens), d[2].train_x, torch.zeros(1), torch.zeros(1)) == 0.0


def test_checkpoint_records_its_inputs(stage1: Path) -> None:
    meta = json.loads((stage1 / "meta.json").read_text())
    assert meta["columns"]["v_columns"] == ["vx", "wz"]
    assert meta["config"]["v_columns"] == ["vx", "wz"]
    assert meta["config"]["label_timing"] == "same"
    assert load_stage(stage1).ensemble.in_dim == 18
