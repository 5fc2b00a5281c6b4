"""The YAML reader: JSON types only, aliases and nesting bounded, UTF-8; for pipelines,
``--set`` values and ``--envs`` files alike, each refusal one line naming the source."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from ctl_data.cli import data_app
from ctl_data.datasets import load_envs_yaml
from ctl_data.errors import ConfigError
from ctl_data.overrides import parse_overrides
from ctl_data.pipeline_file import load_pipeline
from ctl_data.yamlio import MAX_DEPTH, MAX_NODES, load_yaml, read_yaml


def laughs(levels: int, width: int = 9) -> str:
    """'Billion laughs': each level an anchored list of ``width`` aliases of the one before."""
    lines = [f"l0: &l0 [{', '.join(['lol'] * width)}]"]
    for i in range(1, levels):
        lines.append(f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * width)}]")
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(("text", "match"), [
    ("d: 2024-01-01\n", r"src: line 1, column 4: a date/time '2024-01-01' is not a JSON value"),
    ("t: 2001-12-14 21:59:43.10 -5\n", r"a date/time '2001-12-14 21:59:43.10 -5'"),
    ("b: !!binary aGVsbG8=\n", r"!!binary data 'aGVsbG8=' is not a JSON value"),
    ("s: !!set {a, b}\n", r"a !!set is not a JSON value"),
    ("o: !!omap [a: 1]\n", r"an !!omap is not a JSON value"),
    ("x: !!python/object/apply:os.system [ls]\n", r"tag .*python/object/apply:os.system.* is "
     r"not allowed"),
    ("x: !custom 1\n", r"tag '!custom' is not allowed"),
    ("a: &a [1, *a]\n", r"src: line 1: alias \*a is inside its own anchor &a"),
    ("a: &a {b: *a}\n", r"alias \*a is inside its own anchor"),
    ("a: &a [1]\nb: &a [*a]\n", r"line 2: alias \*a is inside its own anchor"),
    ("x: " + "[" * (MAX_DEPTH + 1) + "]" * (MAX_DEPTH + 1) + "\n",
     rf"nested deeper than {MAX_DEPTH} levels"),
    (laughs(9), rf"expands to more than {MAX_NODES} nodes"),
    ("a: [1\n", r"src: not valid YAML: line 2, column 1: "),
    ("a: *nope\n", r"not valid YAML: .*undefined alias"),
])
def test_refused_by_name(text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as info:
        load_yaml(text, "src")
    assert "\n" not in str(info.value)


def test_json_data_and_small_aliases_load() -> None:
    text = "base: &b {x: 1, y: [1.5, .nan]}\nc: *b\nd: {<<: *b, x: 2}\ne: '2024-01-01'\nf: null\n"
    data = load_yaml(text, "src")
    assert data["c"]["x"] == 1
    assert data["d"] == {"x": 2, "y": data["base"]["y"]}
    assert data["e"] == "2024-01-01"
    assert data["f"] is None
    # exactly at the depth bound is fine (the top-level mapping is one level)
    deep = "x: " + "[" * (MAX_DEPTH - 1) + "]" * (MAX_DEPTH - 1)
    assert load_yaml(deep, "src") is not None


def test_billion_laughs_answers_at_once(tmp_path: Path) -> None:
    """The 464-byte pipeline of the report: refused on the event stream, nothing expanded
    (the refusal is after ~MAX_NODES counted nodes, whatever the document claims)."""
    p = tmp_path / "lol.yaml"
    p.write_text(laughs(10))
    assert p.stat().st_size < 700
    with pytest.raises(ConfigError, match=rf"pipeline {p}: line \d+: expands to more than"):
        load_pipeline(p)


def test_pipeline_file_refusals(tmp_path: Path) -> None:
    p = tmp_path / "p.yaml"
    p.write_bytes(b"name: caf\xe9\n")
    with pytest.raises(ConfigError, match=r"pipeline .*p\.yaml: line 1: not UTF-8 text \(byte "
                       r"0xe9 at offset 9\)"):
        load_pipeline(p)
    p.write_text("name: sim\nrobot: {height: 2024-05-01}\n")
    with pytest.raises(ConfigError, match=r"line 2, column 17: a date/time '2024-05-01'"):
        load_pipeline(p)
    p.write_text("name: &n [x, *n]\n")
    with pytest.raises(ConfigError, match=r"recursive structure"):
        load_pipeline(p)
    p.write_text("robot: " + "{a: " * 200 + "1" + "}" * 200 + "\n")
    with pytest.raises(ConfigError, match=r"nested deeper than"):
        load_pipeline(p)
    with pytest.raises(ConfigError, match=r"cannot read"):
        read_yaml(tmp_path / "missing.yaml")


def test_set_values_use_the_same_loader() -> None:
    with pytest.raises(ConfigError, match=r"--set name: value .*a date/time '2024-01-01'"):
        parse_overrides(["name=2024-01-01"])
    with pytest.raises(ConfigError, match=r"--set robot.height: .*recursive"):
        parse_overrides(["robot.height=&a [*a]"])
    assert parse_overrides(["traction.q=[1, 2]"]) == {"traction.q": [1, 2]}


def test_envs_file_refusals(tmp_path: Path) -> None:
    p = tmp_path / "envs.yaml"
    p.write_bytes(b"d1: bags/caf\xe9.mcap\n")
    with pytest.raises(ConfigError, match=r"--envs .*envs\.yaml: line 1: not UTF-8 text"):
        load_envs_yaml(p)
    p.write_text("d1: " + "[" * 500 + "]" * 500 + "\n")
    with pytest.raises(ConfigError, match=r"--envs .*: line 1: nested deeper than"):
        load_envs_yaml(p)
    p.write_text("d1: !!set {a}\n")
    with pytest.raises(ConfigError, match=r"--envs .*: line 1, column 5: a !!set"):
        load_envs_yaml(p)
    # and through the CLI: one error line, exit 1
    p.write_bytes(b"d1: \xff\n")
    r = CliRunner().invoke(data_app, ["build-dataset", "--envs", str(p), "--out",
                                      str(tmp_path / "ds")])
    assert r.exit_code == 1
    assert r.output.startswith("error: --envs "), r.output
    assert r.output.count("\n") == 1, r.output
