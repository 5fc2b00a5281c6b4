"""Bad paths and names at the CLI: one `error:` line naming the path, exit 1, nothing written;
and the last guard, which turns an unforeseen exception into one line (-v: the traceback)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ctl_data.cli import data_app
from ctl_data.datasets import load_envs_yaml, parse_env_args
from ctl_data.datasets.inputs import resolve_sources
from ctl_data.errors import ConfigError
from tests.conftest import SimBags

runner = CliRunner()


def one_error_line(r: object, *needles: str) -> None:
    out = r.output  # type: ignore[attr-defined]
    assert r.exit_code == 1, out  # type: ignore[attr-defined]
    assert out.startswith("error: "), out
    assert out.count("\n") == 1, out
    for n in needles:
        assert n in out, out


@pytest.mark.parametrize("command", ["info", "extract"])
def test_folder_without_metadata_yaml(tmp_path: Path, sim_bags: SimBags, command: str) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    one_error_line(runner.invoke(data_app, [command, str(empty)]),
                   f"{empty}: folder without metadata.yaml is not a rosbag2 bag",
                   "holds no bag file")
    holder = tmp_path / "holder"
    holder.mkdir()
    shutil.copy(sim_bags.get("park", 8, seed=1), holder / "park.mcap")
    one_error_line(runner.invoke(data_app, [command, str(holder)]),
                   "it holds park.mcap: give that file")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metadata.yaml").write_text("rosbag2_bagfile_information: [\n")
    one_error_line(runner.invoke(data_app, [command, str(broken)]),
                   f"{broken}: cannot read bag (rosbag2)")


def test_extract_out_is_a_file(tmp_path: Path, sim_bags: SimBags) -> None:
    bag = sim_bags.get("park", 8, seed=1)
    target = tmp_path / "taken"
    target.write_text("keep me")
    one_error_line(runner.invoke(data_app, ["extract", str(bag), "--out", str(target)]),
                   f"--out {target}: exists and is not a folder")
    assert target.read_text() == "keep me"
    # several bags: each bag's folder under --out is checked too
    (tmp_path / "many").mkdir()
    (tmp_path / "many" / "b").write_text("x")
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    a.symlink_to(bag)
    b.symlink_to(bag)
    one_error_line(runner.invoke(data_app, ["extract", str(a), str(b), "--out",
                                            str(tmp_path / "many")]),
                   "many/b: exists and is not a folder")


@pytest.mark.parametrize("name", ["...mcap", "..mcap", "bad\nname.mcap", "tab\there.mcap"])
def test_bag_names_that_cannot_name_a_folder(tmp_path: Path, sim_bags: SimBags,
                                             name: str) -> None:
    src = tmp_path / "src"
    src.mkdir()
    bag = src / name
    bag.symlink_to(sim_bags.get("park", 8, seed=1))
    out = src / "out"
    r = runner.invoke(data_app, ["extract", str(bag), "--out", str(tmp_path / "x" / "out")])
    one_error_line(r, "which cannot name its output folder", "rename the bag")
    # the default --out (extracted/<id>) and build-dataset are refused the same way
    r = runner.invoke(data_app, ["build-dataset", f"d1={bag}", "--out", str(out)])
    one_error_line(r, "cannot name its output folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]
    assert sorted(p.name for p in src.iterdir()) == [name]


def test_env_names_with_newline_or_separator_refused(tmp_path: Path) -> None:
    for name in ("d1\nx", "d1/x", "..", "d1\\x", "d 1"):
        with pytest.raises(ConfigError, match=r"environment name .* must be letters"):
            parse_env_args([f"{name}=a.mcap"])
    with pytest.raises(ConfigError, match=r"environment name 'd1\\n' must be letters"):
        resolve_sources({"d1\n": ["a.mcap"]})  # the library call: `$` let it through
    p = tmp_path / "envs.yaml"
    p.write_text('"d1\\n": a.mcap\n')
    with pytest.raises(ConfigError, match=r"--envs .*environment name 'd1\\n'"):
        load_envs_yaml(p)


def test_unexpected_exception_is_one_line_and_traceback_with_v(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import ctl_data.bags

    def broken(path: object) -> None:
        raise RuntimeError("something\nnobody foresaw")

    monkeypatch.setattr(ctl_data.bags, "bag_info", broken)
    r = runner.invoke(data_app, ["info", str(tmp_path)])
    one_error_line(r, "error: unexpected RuntimeError: something nobody foresaw",
                   "rerun with -v for the traceback")
    r = runner.invoke(data_app, ["info", "-v", str(tmp_path)])
    assert r.exit_code == 1
    assert "unexpected RuntimeError" in r.output
    assert "Traceback (most recent call last)" in r.output
    assert "raise RuntimeError" in r.output
    # usage errors stay click's own (exit 2)
    assert runner.invoke(data_app, ["info"]).exit_code == 2
