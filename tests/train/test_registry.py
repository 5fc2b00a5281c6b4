"""The method registry: a seventh method is one entry, and the trainer and report follow it."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ctl_data.cli import train_app
from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.errors import ConfigError
from ctl_data.train import registry
from ctl_data.train.registry import Method, method_named, parse_methods, register, unregister

TINY = ["--budget", "quick", "--set", "train.t_budget.max_epochs=2", "--set",
        "train.t_budget.check_every=1", "--set", "train.r_budget.max_epochs=2", "--set",
        "train.r_budget.check_every=1", "--set", "train.batch_size=64", "--set",
        "train.recall.samples_saved=16"]
SIX = ["proposed", "ngr", "lwf", "wvn", "imost", "cm"]


@pytest.fixture
def toys() -> Iterator[tuple[Method, Method]]:
    """Copies of proposed (recall, filter) and cm (memory, upper bound) under new names."""
    recall_toy = dataclasses.replace(method_named("proposed"), name="toyrecall",
                                     label="Toy recall", recall_kept="toy filter")
    memory_toy = dataclasses.replace(method_named("cm"), name="toymem", label="Toy memory")
    register(recall_toy)
    register(memory_toy)
    try:
        yield recall_toy, memory_toy
    finally:
        unregister("toyrecall")
        unregister("toymem")


def test_six_methods_and_their_fields() -> None:
    assert list(registry.method_names()) == [*SIX, "proposed-epi", "proposed-seen", "ngr-seen"]
    # the variant beyond the paper runs when named: ``all`` is the paper's six
    assert parse_methods("all") == SIX
    assert parse_methods("proposed,proposed-epi") == ["proposed", "proposed-epi"]
    assert [m.name for m in registry.registered() if m.uses_recall] == \
        ["proposed", "ngr", "proposed-epi", "proposed-seen", "ngr-seen"]
    assert [m.name for m in registry.registered() if m.memory_free] == \
        ["proposed", "ngr", "lwf", "wvn", "proposed-epi", "proposed-seen", "ngr-seen"]
    assert [m.name for m in registry.registered() if m.upper_bound] == ["cm"]
    assert method_named("proposed").recall_filter is not None
    assert method_named("ngr").recall_filter is None
    assert method_named("wvn").extra_loss is None
    assert method_named("wvn").term_kind == "none"


def test_bad_entries_are_refused() -> None:
    cm = method_named("cm")
    with pytest.raises(ConfigError, match="already registered"):
        register(cm)
    for bad in ("all", "a,b", " x", ""):
        with pytest.raises(ConfigError, match="method name"):
            dataclasses.replace(cm, name=bad)
    with pytest.raises(ConfigError, match="term_kind"):
        dataclasses.replace(cm, term_kind="none")
    with pytest.raises(ConfigError, match="needs uses_recall"):
        dataclasses.replace(cm, recall_kept="x")
    with pytest.raises(ConfigError, match=r"unknown method 'nope' \(known: proposed, ngr"):
        method_named("nope")


def test_a_registered_method_is_one_entry(toys: tuple[Method, Method], tmp_path: Path) -> None:
    assert parse_methods("all") == [*SIX, "toyrecall", "toymem"]
    data = make_synthetic_dataset(tmp_path / "data", envs=2, n=300, seed=3)
    res = CliRunner().invoke(train_app, [
        "continual", "--data", str(data), "--seq", "d1..d2", "--method",
        "proposed,toyrecall,cm,toymem", "--seeds", "1", "--out", str(tmp_path / "runs"),
        "--run-id", "r", *TINY])
    assert res.exit_code == 0, res.output
    assert "[toyrecall seed 0] stage 2 d2" in res.output
    run = tmp_path / "runs" / "r"
    metrics = json.loads((run / "metrics.json").read_text())["methods"]
    # the copies run the same code with the same seeds: the same numbers as their originals
    assert metrics["toyrecall"] == metrics["proposed"]
    assert metrics["toymem"] == metrics["cm"]
    stage = run / "toyrecall" / "seed-0" / "stage-2-d2"
    assert (stage / "recall.safetensors").exists()
    assert json.loads((stage / "meta.json").read_text())["recall"]["recall_kept_fraction"] >= 0
    assert (run / "toymem" / "seed-0" / "stage-2-d2" / "memory.safetensors").exists()
    report = (run / "report.md").read_text()
    assert "| toyrecall |" in report
    assert "| toymem |" in report
    assert "proposed: below tau under T^{i-1}; ngr: all; toyrecall: toy filter" in report
    assert "Toy memory (toymem) " in report
    assert "Complete memory (cm) " in report
    free = report.split("methods that keep no data (", 1)[1].split(")", 1)[0]
    assert set(free.split(", ")) == {"proposed", "toyrecall"}
    assert "(No recall PCA" not in report
    assert (run / "recall_pca.png").exists()


def test_unregistered_method_is_unknown_again(toys: tuple[Method, Method]) -> None:
    unregister("toymem")
    assert "toymem" not in parse_methods("all")
    with pytest.raises(ConfigError, match="unknown toymem"):
        parse_methods("cm,toymem")


def test_methods_command_lists_the_registry(toys: tuple[Method, Method]) -> None:
    res = CliRunner().invoke(train_app, ["methods"])
    assert res.exit_code == 0, res.output
    names = [line.split()[0] for line in res.output.splitlines()[1:]]
    assert names == [*SIX, "proposed-epi", "proposed-seen", "ngr-seen", "toyrecall", "toymem"]
    epi = next(line for line in res.output.splitlines() if line.startswith("proposed-epi "))
    assert "Epistemic-weighted generative replay" in epi
    assert epi.split()[-1] == "no"  # not run by --method all
