"""Seeds as a batch dimension: all seeds of a method in one vectorised model give the same
numbers as one run per seed, bit for bit (checkpoint tensors, metas, metrics), also when the
seeds stop early at different epochs and the tau filter keeps different recalls per seed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.train.config import build_train_config
from ctl_data.train.continual import RunRequest, run_continual
from ctl_data.train.ensemble import VectorEnsemble, stack_ensembles
from ctl_data.train.recall import RecallCVAE, RecallStack

#: Short, with early stopping per check (seeds stop at different epochs) and a tau that removes
#: some recalls (kept fractions differ by seed).
SHORT = ["train.t_budget.max_epochs=8", "train.t_budget.check_every=1",
         "train.t_budget.patience=2", "train.t_budget.restore_best=true",
         "train.r_budget.max_epochs=8", "train.r_budget.check_every=1",
         "train.r_budget.patience=1", "train.batch_size=64", "train.recall.samples_saved=16",
         "train.method.tau=0.8", "train.recall.loss=elbo"]


pytestmark = pytest.mark.usefixtures("one_thread")


def _tensors(run: Path) -> dict[str, dict[str, torch.Tensor]]:
    return {str(f.relative_to(run)): load_file(str(f)) for f in sorted(run.rglob("*.safetensors"))}


def _metas(run: Path) -> dict[str, dict]:
    out = {}
    for f in sorted(run.rglob("meta.json")):
        meta = json.loads(f.read_text())
        for k in ("seconds", "parent"):
            meta.pop(k)
        out[str(f.relative_to(run))] = meta
    return out


def test_vectorised_seeds_equal_per_seed_runs(tmp_path: Path) -> None:
    data = make_synthetic_dataset(tmp_path / "data", envs=2, n=300, seed=3)
    cfg = build_train_config("quick", SHORT)
    runs = {}
    # blocks of 2 seeds (jobs (0, 1) and (2,)): what --seed-block spreads over a cluster
    for name, mode, block in (("vectorised", "vectorised", None), ("per-seed", "per-seed", None),
                              ("blocks", "vectorised", 2)):
        runs[name] = run_continual(RunRequest(data, ["d1", "d2"], ["proposed", "imost"],
                                              [0, 1, 2], cfg, out=tmp_path / "runs",
                                              run_id=name, seed_mode=mode, seed_block=block))
    assert _tensors(runs["blocks"]).keys() == _tensors(runs["vectorised"]).keys()
    for name, tensors in _tensors(runs["blocks"]).items():
        for k, t in tensors.items():
            assert torch.equal(t, _tensors(runs["vectorised"])[name][k]), f"blocks {name} {k}"
    assert _metas(runs["blocks"]) == _metas(runs["vectorised"])
    vec, per = _tensors(runs["vectorised"]), _tensors(runs["per-seed"])
    assert vec.keys() == per.keys()
    assert len(vec) > 10
    for name, tensors in vec.items():
        assert tensors.keys() == per[name].keys()
        for k, t in tensors.items():
            assert torch.equal(t, per[name][k]), f"{name} {k}"
    m_vec, m_per = _metas(runs["vectorised"]), _metas(runs["per-seed"])
    assert m_vec == m_per
    for mode, run in runs.items():
        assert json.loads((run / "metrics.json").read_text())["methods"] == \
            json.loads((runs["vectorised"] / "metrics.json").read_text())["methods"], mode
    # the cases the equality has to survive did occur: seeds stopped at different epochs, and
    # the filter kept different fractions per seed (and not all)
    t_epochs = {m["traversability"]["epochs"] for m in m_vec.values()}
    r_epochs = {m["recall"]["epochs"] for m in m_vec.values() if m["recall"]}
    assert len(t_epochs | r_epochs) > 1
    kept = [m["recall"]["recall_kept_fraction"] for m in m_vec.values()
            if m["recall"] and "recall_kept_fraction" in m["recall"]]
    assert len(set(kept)) > 1
    assert min(kept) < 1.0
    # seeds differ from each other
    a = vec["proposed/seed-0/stage-1-d1/traversability.safetensors"]
    b = vec["proposed/seed-1/stage-1-d1/traversability.safetensors"]
    assert any(not torch.equal(a[k], b[k]) for k in a)
    # a resume that finds stage 2 finished for seeds 0 and 2 trains seed 1 alone: same numbers
    (runs["vectorised"] / "proposed" / "seed-1" / "stage-2-d2" / "meta.json").unlink()
    run_continual(RunRequest(data, ["d1", "d2"], ["proposed", "imost"], [0, 1, 2], cfg,
                             out=tmp_path / "runs", run_id="vectorised", resume=True))
    again = _tensors(runs["vectorised"])
    for name, tensors in vec.items():
        for k, t in tensors.items():
            assert torch.equal(t, again[name][k]), f"{name} {k}"
    assert _metas(runs["vectorised"]) == m_vec


def test_stacks_round_trip() -> None:
    torch.manual_seed(0)
    ens = [VectorEnsemble(5, 2, [4, 3], members=3) for _ in range(2)]
    stack = stack_ensembles(ens)
    x = torch.randn(7, 5)
    mu, s2 = stack(x)
    for s, e in enumerate(ens):
        back = stack.slice(3 * s, 3)
        for p, q in zip(back.parameters(), e.parameters(), strict=True):
            assert torch.equal(p, q)
        mu_e, s2_e = e(x)
        torch.testing.assert_close(mu[3 * s:3 * s + 3], mu_e)
        torch.testing.assert_close(s2[3 * s:3 * s + 3], s2_e)
    recs = [RecallCVAE(4, 2, [6, 5], latent=3) for _ in range(2)]
    rs = RecallStack.from_models(recs)
    phi, v = torch.randn(2, 7, 4), torch.randn(2, 7, 2)
    mu_z, _ = rs.encode(phi, v)
    for s, r in enumerate(recs):
        torch.testing.assert_close(mu_z[s], r.encode(phi[s], v[s])[0])
        back_r = rs.model(s)
        for p, q in zip(back_r.parameters(), r.parameters(), strict=True):
            assert torch.equal(p, q)


@pytest.mark.parametrize("rows", [99, 128, 37])
def test_a_seed_gives_the_same_bits_whatever_is_stacked_beside_it(rows: int) -> None:
    """Seed s of a ten-seed stack computes mu, s2 and every gradient bit for bit as the seed's
    ensemble alone, also where members x rows x outputs is not a multiple of 32 (F.softplus's
    scalar tail made seed 0 of a ten-seed run differ from a one-seed run: docs/train.md)."""
    torch.manual_seed(0)
    alone = [VectorEnsemble(4, 2, [16, 16], members=5) for _ in range(10)]
    stack = stack_ensembles(alone)
    x = torch.randn(rows, 4) * 3
    mu, s2 = stack(x)
    w = torch.randn(2, 50, rows, 2)
    (mu * w[0] + s2 * w[1]).sum().backward()
    for s in (0, 3, 9):
        e = alone[s]
        mu_e, s2_e = e(x)
        (mu_e * w[0, 5 * s:5 * s + 5] + s2_e * w[1, 5 * s:5 * s + 5]).sum().backward()
        assert torch.equal(mu[5 * s:5 * s + 5], mu_e)
        assert torch.equal(s2[5 * s:5 * s + 5], s2_e)
        for p, q in zip(stack.parameters(), e.parameters(), strict=True):
            assert p.grad is not None
            assert q.grad is not None
            assert torch.equal(p.grad[5 * s:5 * s + 5], q.grad)
