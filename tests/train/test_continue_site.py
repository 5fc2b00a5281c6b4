"""``continual --from`` on a dataset of a new site only, from a runs folder moved elsewhere:
end to end through ``ctl-train``; parents named relative to the run; old absolute parents."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ctl_data.checked import write_manifest
from ctl_data.cli import train_app
from ctl_data.config import PipelineConfig
from ctl_data.datasets import build_dataset
from ctl_data.train.checkpoints import lineage
from tests.datasets.test_build import make_folder

pytestmark = pytest.mark.usefixtures("one_thread")
runner = CliRunner()
TINY = ["--budget", "quick", *(x for k in ("t_budget", "r_budget") for x in (
    "--set", f"train.{k}.max_epochs=2", "--set", f"train.{k}.check_every=1")),
    "--set", "train.recall.samples_saved=8"]
FROM = "r1/proposed/seed-0/stage-2-d2"


def invoke(*args: object):  # type: ignore[no-untyped-def]
    return runner.invoke(train_app, [str(a) for a in args])


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Datasets of the first sites (d1, d2) and of a new one (d6 only), built apart, and a run
    over d1..d2 moved from where it was trained to another runs folder."""
    root = tmp_path_factory.mktemp("site")
    ex = root / "extracted"
    cfg = PipelineConfig()
    build_dataset(root / "old", {"d1": [make_folder(ex, "park_01"),
                                        make_folder(ex, "park_02", t0=500.0)],
                                 "d2": [make_folder(ex, "river_01", 40.0, speed=0.8)]}, cfg)
    build_dataset(root / "new", {"d6": [make_folder(ex, "sand_01", 40.0, speed=0.3)]}, cfg)
    res = invoke("continual", "--data", root / "old", "--seq", "d1..d2", "--method", "proposed",
                 "--seeds", "1", "--out", root / "trained", "--run-id", "r1", *TINY)
    assert res.exit_code == 0, res.output
    assert "epochs [" not in res.output  # stderr is not a terminal: no bar unless --progress
    shutil.move(root / "trained", root / "moved")  # another machine's runs folder
    return {"new": root / "new", "runs": root / "moved"}


def test_new_site_from_a_moved_run(site: dict[str, Path]) -> None:
    runs = site["runs"]
    res = invoke("continual", "--data", site["new"], "--seq", "d6", "--from", runs / FROM,
                 "--out", runs, "--run-id", "r2", "--progress", "-v", *TINY)
    assert res.exit_code == 0, res.output
    # the bar over (stage, seeds, epoch) with its ETA, and each epoch's losses at -v
    assert "r2: 1 job(s): 100%" in res.output
    assert "4/4 epochs [" in res.output
    assert "proposed seed 0 stage 3 d6 T epoch 1/2: train " in res.output
    assert "proposed seed 0 stage 3 d6 R epoch 2/2: train " in res.output
    stage = runs / "r2" / "proposed" / "seed-0" / "stage-3-d6"
    meta = json.loads((stage / "meta.json").read_text())
    assert meta["parent"] == "../r1/proposed/seed-0/stage-2-d2"
    assert meta["envs_seen"] == ["d1", "d2", "d6"]
    assert [m["stage"] for m in lineage(stage)] == [1, 2, 3]
    m = json.loads((runs / "r2" / "metrics.json").read_text())
    earlier = json.loads((runs / "r1" / "metrics.json").read_text())
    assert m["envs"] == ["d1", "d2", "d6"]
    assert m["continued"] == {"run": "r1", "earlier_stages": 2,
                              "earlier_source": "r1/metrics.json, the run it continues",
                              "new_stages": [3], "scored_envs": ["d6"],
                              "not_scored_envs": ["d1", "d2"]}
    s, e = m["methods"]["proposed"]["seeds"]["0"], earlier["methods"]["proposed"]["seeds"]["0"]
    for key in ("nll", "coverage95", "s2_epi_median"):
        assert [row[:2] for row in s[key][:2]] == [row[:2] for row in e[key]], key
    assert s["nll"][2][2] is not None  # the new stage, scored on the new site
    assert s["nll"][0][2] is None  # no d1 test split in this dataset
    assert s["coverage95"][2][2] is not None
    assert s["first_stage"] == e["first_stage"]
    report = (runs / "r2" / "report.md").read_text()
    assert "This run continues run `r1` after its stage 2 (d2)" in report
    assert "Stage 3 (d6) is new" in report
    assert "| method | d1 (earlier) | d2 (earlier) | d6 |" in report
    assert "The dataset has no data of d1, d2" in report


def test_without_the_earlier_metrics_and_with_old_absolute_parents(site: dict[str, Path],
                                                                   tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    shutil.copytree(site["runs"] / "r1", runs / "r1")
    (runs / "r1" / "metrics.json").unlink()
    # as ctl wrote parents before: an absolute path, here of a machine the run has left
    ck = runs / FROM
    meta = json.loads((ck / "meta.json").read_text())
    meta["parent"] = "/elsewhere/runs/r1/proposed/seed-0/stage-1-d1"
    del meta["envs_seen"]
    (ck / "meta.json").write_text(json.dumps(meta))
    write_manifest(ck, ["meta.json"])  # as an older ctl wrote it: the parent is under test
    assert [m["stage"] for m in lineage(ck)] == [1, 2]  # found beside it
    res = invoke("continual", "--data", site["new"], "--seq", "d6", "--from", ck, "--out", runs,
                 "--run-id", "r3", *TINY)
    assert res.exit_code == 0, res.output
    m = json.loads((runs / "r3" / "metrics.json").read_text())
    assert m["continued"]["earlier_source"].startswith("r1/metrics.json is not there")
    s = m["methods"]["proposed"]["seeds"]["0"]
    assert s["nll"][0][0] is not None  # from stage 1's meta.json
    assert s["coverage95"][0][0] is None
    # stage 1 gone too: the environments before stage 2 are unknown
    shutil.rmtree(runs / "r1" / "proposed" / "seed-0" / "stage-1-d1")
    res = invoke("continual", "--data", site["new"], "--seq", "d6", "--from", ck, "--out", runs,
                 "--run-id", "r4", *TINY)
    assert res.exit_code == 1
    assert "stage 2's parent /elsewhere/runs/r1/proposed/seed-0/stage-1-d1 is not there" \
        in res.output
    assert not (runs / "r4").exists()


def test_help_says_method_is_required() -> None:
    res = invoke("continual", "--help")
    assert res.exit_code == 0
    text = " ".join(res.output.split())
    assert "--method is required unless continuing with --from" in text
    assert "--progress" in text
