"""The executor seam without Ray running: the local engine's per-job failures, the per-job
table, option checks, and the one-line error when Ray is chosen but not installed."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ctl_data.cli import data_app, train_app
from ctl_data.errors import BagError, ConfigError
from ctl_data.executor import ExecutorSpec, JobsFailed, failure_table, run_jobs, where


def _job(x: int) -> dict[str, object]:
    """A job that fails for some inputs (module level: the pool pickles it by name)."""
    if x == 2:
        raise BagError(f"bag {x}: truncated")
    if x == 3:
        raise ZeroDivisionError("division by zero\nsecond line")
    return {"x": x * 10, "where": where()}


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failing_job_fails_alone(workers: int) -> None:
    outcomes = run_jobs(_job, [1, 2, 3, 4], ["a", "b", "c", "d"],
                        ExecutorSpec("local", workers))
    assert [o.name for o in outcomes] == ["a", "b", "c", "d"]
    assert [o.ok for o in outcomes] == [True, False, False, True]
    assert outcomes[0].result is not None
    assert outcomes[0].result["x"] == 10
    assert outcomes[3].result is not None
    assert outcomes[3].result["x"] == 40
    assert outcomes[1].error == "bag 2: truncated"  # a domain error: its own message
    assert outcomes[2].error == "ZeroDivisionError: division by zero"  # one line
    assert isinstance(outcomes[1].exception, BagError)
    ran = outcomes[0].result["where"]
    assert isinstance(ran, dict)
    assert ran["executor"] == "local"
    assert ran == outcomes[0].where
    # one worker is this process; the pool's are others
    assert (ran["pid"] == os.getpid()) == (workers == 1)


def test_failure_table_lists_every_job() -> None:
    outcomes = run_jobs(_job, [1, 2], ["bags/a.mcap", "bags/b.mcap"], ExecutorSpec())
    table = failure_table(outcomes, lambda r: f"x={r['x']}")
    assert table[0].split() == ["bag", "status", "node", "result", "/", "why"]
    assert table[1].startswith("bags/a.mcap  ok")
    assert table[1].endswith("x=10")
    assert table[2].startswith("bags/b.mcap  FAILED")
    assert table[2].endswith("bag 2: truncated")


@pytest.mark.parametrize(("spec", "message"), [
    ({"kind": "spark"}, "--executor 'spark': expected one of local, ray"),
    ({"kind": "local", "address": "10.0.0.1:6379"}, "--ray-address is for --executor ray"),
    ({"kind": "local", "workers": 0}, "--workers must be >= 1, got 0"),
])
def test_spec_refuses_bad_options(spec: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match="^" + message.replace("(", r"\(")):
        ExecutorSpec(**spec)  # type: ignore[arg-type]


def test_extract_with_several_bad_bags_prints_the_table(tmp_path: Path) -> None:
    bad = [tmp_path / "a.mcap", tmp_path / "b.mcap"]
    for b in bad:
        b.write_bytes(b"not a bag")
    r = CliRunner().invoke(data_app, ["extract", *map(str, bad), "--out", str(tmp_path / "x"),
                                      "-q"])
    assert r.exit_code == 1
    lines = r.output.strip().splitlines()
    assert lines[0].split()[:2] == ["bag", "status"]
    assert [ln.split()[1] for ln in lines[1:3]] == ["FAILED", "FAILED"]
    assert lines[-1].startswith(f"error: 2 of 2 bags failed: {bad[0]}, {bad[1]}")


@pytest.mark.parametrize("args", [
    ["extract", "x.mcap", "--executor", "ray"],
    ["build-dataset", "d1=x.mcap", "--executor", "ray"],
    ["simulate", "--all", "bags", "--executor", "ray"],
])
def test_ray_not_installed_is_one_line(args: list[str], monkeypatch: pytest.MonkeyPatch,
                                       tmp_path: Path) -> None:
    from ctl_data.sim import recording

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    monkeypatch.chdir(tmp_path)
    (tmp_path / "x.mcap").write_bytes(b"")  # resolved before any job is sent
    monkeypatch.setattr(recording, "record", lambda *a, **k: pytest.fail("simulated"))
    r = CliRunner().invoke(data_app, args)
    assert r.exit_code == 1, r.output
    assert r.output.strip().splitlines()[-1] == (
        "error: --executor ray needs Ray, which is not installed: pip install 'ctl[ray]' "
        "(or `make setup`, which installs it)")


def test_ray_not_installed_trainer(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from ctl_data.datasets.synthetic import make_synthetic_dataset

    data = make_synthetic_dataset(tmp_path / "data", envs=1, n=60, seed=0)
    monkeypatch.setitem(sys.modules, "ray", None)
    r = CliRunner().invoke(train_app, ["continual", "--data", str(data), "--seq", "d1",
                                       "--method", "cm", "--seeds", "1", "--budget", "quick",
                                       "--out", str(tmp_path / "runs"), "--executor", "ray"])
    assert r.exit_code == 1, r.output
    assert r.output.strip().splitlines()[-1].startswith("error: --executor ray needs Ray")


def test_jobs_failed_is_a_domain_error() -> None:
    err = JobsFailed("1 of 2 bags failed", ["bag  status"])
    assert str(err) == "1 of 2 bags failed"
    assert err.table == ["bag  status"]
