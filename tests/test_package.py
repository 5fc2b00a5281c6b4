"""The installable package: shipped pipelines and schemas are package data, and a built wheel,
installed into a fresh virtual environment, runs `ctl-data info` and `ctl-data extract` from a
folder that is not the repository."""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from ctl_data import __version__
from ctl_data.errors import ConfigError
from ctl_data.package_data import PIPELINES_DIR, SCHEMAS_DIR
from ctl_data.pipeline_file import load_pipeline, resolve_pipeline_path, shipped_pipelines
from tests.conftest import SimBags

REPO = Path(__file__).resolve().parents[1]


def test_shipped_files_are_package_data(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # not the repository's root, whose ./pipelines are these files
    assert {"jackal", "sim"} <= set(shipped_pipelines())
    assert {"gridmaps.json", "samples.json", "states.json"} <= \
        {f.name for f in SCHEMAS_DIR.iterdir()}
    assert resolve_pipeline_path("sim") == PIPELINES_DIR / "sim.yaml"
    assert resolve_pipeline_path(None) == PIPELINES_DIR / "sim.yaml"


def test_pipeline_names_and_paths(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # in the repository, pipelines/NAME.yaml is the shipped file itself (its one source)
    assert load_pipeline(REPO / "pipelines" / "jackal.yaml") == load_pipeline("jackal")
    monkeypatch.chdir(tmp_path)
    # elsewhere a path is a path: a shipped pipeline is named by its name
    with pytest.raises(ConfigError, match=r"pipeline 'pipelines/jackal.yaml' not found .*"
                                          r"shipped pipeline: jackal, .*sim"):
        load_pipeline("pipelines/jackal.yaml")
    (tmp_path / "pipelines").mkdir()
    (tmp_path / "pipelines" / "jackal.yaml").write_text("name: mine\n")
    assert load_pipeline("pipelines/jackal.yaml").name == "mine"
    with pytest.raises(ConfigError, match=r"pipeline 'other/sim.yaml' not found"):
        load_pipeline("other/sim.yaml")
    # a name is ./pipelines/NAME.yaml where there is one (init-pipeline --out writes there)
    with pytest.raises(ConfigError, match=r"pipeline 'mine' not found \(neither a file, nor "
                                          r"pipelines/mine.yaml here, nor a shipped"):
        load_pipeline("mine")
    (tmp_path / "pipelines" / "mine.yaml").write_text("name: my-robot\n")
    assert load_pipeline("mine").name == "my-robot"
    assert load_pipeline("jackal").name == "mine"  # ./pipelines/jackal.yaml before the shipped


def _fresh_venv(where: Path) -> Path:
    """A venv with no packages of its own that sees this interpreter's site-packages through a
    .pth file (plain paths: their own .pth files, e.g. an editable ctl's finder, stay inert),
    so nothing is downloaded. Returns its python."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(where)], check=True)
    py = where / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()"
                              "['purelib'])"], check=True, capture_output=True, text=True)
    ours = [p for p in [*site.getsitepackages(), sysconfig.get_paths()["purelib"]]
            if Path(p).is_dir()]
    Path(purelib.stdout.strip(), "_ctl_test_deps.pth").write_text("\n".join(dict.fromkeys(ours)))
    return py


def test_wheel_installs_and_runs_outside_the_repository(tmp_path: Path,
                                                        sim_bags: SimBags) -> None:
    # build from a copy of the sources (the checkout gets no build/ or egg-info)
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    for name in ("ctl_data", "pipelines", "schemas"):
        shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "--no-index", "-q", "-w", str(dist), str(src)], check=True)
    (wheel,) = dist.glob("*.whl")
    assert wheel.name == f"ctl-{__version__}-py3-none-any.whl"
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"ctl_data", f"ctl-{__version__}.dist-info"}  # no top-level cli module
    for f in ("cli/__init__.py", "cli/__main__.py", "pipelines/sim.yaml", "pipelines/jackal.yaml",
              "schemas/states.json", "schemas/gridmaps.json", "schemas/samples.json", "py.typed"):
        assert f"ctl_data/{f}" in names, f
    with zipfile.ZipFile(wheel) as z:
        entry = z.read(f"ctl-{__version__}.dist-info/entry_points.txt").decode()
        for f in ("pipelines/sim.yaml", "schemas/samples.json"):  # mapped in at build time
            assert z.read(f"ctl_data/{f}") == (REPO / f).read_bytes()
        packages = {n.rsplit("/", 1)[0] for n in names if n.endswith("/__init__.py")}
    assert "ctl-data = ctl_data.cli:data_app" in entry
    # every package of the checkout is in the wheel (pyproject.toml lists them)
    assert packages == {str(p.parent.relative_to(REPO)) for p in (REPO / "ctl_data").rglob(
        "__init__.py") if "__pycache__" not in p.parts}

    py = _fresh_venv(tmp_path / "venv")
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index",
                    "--ignore-installed", str(wheel)], check=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    run = {"cwd": elsewhere, "env": env, "capture_output": True, "text": True}
    where = subprocess.run([str(py), "-c", "import ctl_data, importlib.util; "
                            "print(ctl_data.__file__); print(importlib.util.find_spec('cli'))"],
                           check=True, **run)
    module, cli_spec = where.stdout.split()
    assert Path(module).is_relative_to(tmp_path / "venv")
    assert cli_spec == "None"

    bindir = py.parent
    bag = sim_bags.get("park", 8, seed=1)  # the one tests/extract uses
    info = subprocess.run([str(bindir / "ctl-data"), "info", str(bag)], **run)
    assert info.returncode == 0, info.stderr
    assert "/cmd_vel" in info.stdout
    ex = subprocess.run([str(bindir / "ctl-data"), "extract", str(bag), "--out", "out", "-q",
                         "--stages", "traction,elevation,snapshots,contacts",
                         "--set", "contacts.layers=[geo_trav]"], **run)
    assert ex.returncode == 0, ex.stderr
    assert "ran traction, gridmaps, contacts" in ex.stdout
    manifest = json.loads((elsewhere / "out" / "manifest.json").read_text())
    assert manifest["complete"]
    for table in ("states", "gridmaps", "samples"):
        assert (elsewhere / "out" / f"{table}.parquet").stat().st_size > 0
