"""-v/-q on the commands of both apps: -v shows DEBUG records, -q hides INFO; errors: one line."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ctl_data import logs
from ctl_data.cli import data_app, train_app
from ctl_data.datasets.synthetic import make_synthetic_dataset
from tests.conftest import SimBags

TINY = ["--budget", "quick", "--set", "train.t_budget.max_epochs=2", "--set",
        "train.t_budget.check_every=1", "--set", "train.r_budget.max_epochs=2", "--set",
        "train.r_budget.check_every=1", "--set", "train.batch_size=64"]
runner = CliRunner()


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "data", envs=2, n=200, seed=1)


@pytest.fixture
def bag(sim_bags: SimBags) -> Path:
    return sim_bags.get("park", 8, seed=1)  # the one tests/extract uses


def _continual(data: Path, out: Path, *flags: str, before: tuple[str, ...] = ()) -> str:
    res = runner.invoke(train_app, [*before, "continual", "--data", str(data), "--seq", "d1..d2",
                                    "--method", "wvn", "--seeds", "1", "--out", str(out), *TINY,
                                    *flags])
    assert res.exit_code == 0, res.output
    return res.output


def test_train_default_verbose_quiet(data: Path, tmp_path: Path) -> None:
    default = _continual(data, tmp_path / "a")
    assert "[wvn seed 0] stage 2 d2: T 2 ep" in default  # INFO
    assert "T validation NLL per check" not in default  # DEBUG
    verbose = _continual(data, tmp_path / "b", "-v")
    assert "[wvn seed 0] stage 2 d2: T validation NLL per check" in verbose
    assert "ctl-train continual: ctl " in verbose
    for quiet in (_continual(data, tmp_path / "c", "-q"),
                  _continual(data, tmp_path / "d", before=("--quiet",))):
        assert "stage 1 d1" not in quiet
        assert "done in" not in quiet
    assert _continual(data, tmp_path / "e", before=("-v",)).count("T validation NLL") == 2


def test_data_verbose_and_quiet(bag: Path, tmp_path: Path) -> None:
    r = runner.invoke(data_app, ["info", str(bag), "-v"])
    assert r.exit_code == 0
    assert "ctl-data info: ctl " in r.output
    assert "ctl-data info:" not in runner.invoke(data_app, ["info", str(bag)]).output

    shown = runner.invoke(data_app, ["extract", str(bag), "--stages", "traction", "--out",
                                     str(tmp_path / "a")])
    assert shown.exit_code == 0
    assert "park: traction:" in shown.output
    for args in (["extract", str(bag), "--stages", "traction", "--out", str(tmp_path / "b"),
                  "-q"],
                 ["-q", "extract", str(bag), "--stages", "traction", "--out",
                  str(tmp_path / "c")]):
        hidden = runner.invoke(data_app, args)
        assert hidden.exit_code == 0, hidden.output
        assert "park: traction:" not in hidden.output
        assert "ran traction" in hidden.output


def test_error_is_still_one_line(tmp_path: Path) -> None:
    for flags in ([], ["-q"]):
        r = runner.invoke(data_app, ["info", str(tmp_path / "nope.mcap"), *flags])
        assert r.exit_code == 1
        assert r.output.startswith("error: ")
        assert len(r.output.strip().splitlines()) == 1


def test_in_process_run_leaves_logging_as_it_was(data: Path, tmp_path: Path) -> None:
    before = logging.getLogger("ctl_data").level, len(logging.getLogger().handlers)
    _continual(data, tmp_path / "a", "-q")
    assert (logging.getLogger("ctl_data").level, len(logging.getLogger().handlers)) == before
    assert logs.current() == logs.Verbosity()


def test_demo_steps_are_log_records(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from ctl_data.demo.__main__ import Steps

    with caplog.at_level(logging.INFO, logger="ctl_data.demo"):
        Steps(tmp_path).run("say nothing", [sys.executable, "-c", "pass"])
    assert "[1] say nothing" in caplog.text
    assert "$ python" in caplog.text


def test_demo_logs_under_the_project_logger_when_run_as_main() -> None:
    """`python -m ctl_data.demo` runs the module as ``__main__``: a logger named after
    ``__name__`` would sit outside the loggers -v/-q configure, and its INFO lines (the steps,
    where the report is) would vanish from `make demo`."""
    from ctl_data import logs
    from ctl_data.demo import __main__ as demo_main

    assert any(demo_main.log.name == n or demo_main.log.name.startswith(n + ".")
               for n in logs.PROJECT_LOGGERS)
    assert demo_main.log.name != "ctl_data.demo.__main__"


def test_workers_inherit_levels_only_from_a_configured_process() -> None:
    """A library caller that never configured logging gets quiet workers; a command line's
    workers log at its levels."""
    from ctl_data import logs

    logs.reset()
    assert logs.worker_verbosity() is None
    logs.init_worker(None)  # what such a worker runs: installs nothing
    assert not any(isinstance(h, logs._Stderr) for h in logging.getLogger().handlers)
    try:
        logs.configure(logs.Verbosity(verbose=1))
        assert logs.worker_verbosity() == logs.Verbosity(verbose=1)
    finally:
        logs.reset()


def test_log_lines_under_progress_bars_go_through_tqdm(monkeypatch: pytest.MonkeyPatch) -> None:
    """With tqdm loaded, a record is written with tqdm.write (which redraws live bars below it)
    rather than straight onto the stream, where it would cut a bar in half."""
    from tqdm import tqdm

    from ctl_data import logs

    written: list[str] = []
    monkeypatch.setattr(tqdm, "write", lambda s, file=None, **_: written.append(s))
    try:
        logs.configure(logs.Verbosity())
        logging.getLogger("ctl_data.test").info("a line between bar updates")
    finally:
        logs.reset()
    assert written == ["a line between bar updates"]
