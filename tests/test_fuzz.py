"""Fuzzing the CLI: seeded, bounded mutations of simulated bags, configs and checkpoints.

Every mutated input must give exit 0, or exit 1 with exactly one ``error:`` line (the last one)
and no traceback; outputs already there must be left as they were, and a failed run must leave
no temporary file and no file its manifest does not vouch for. The mutations are drawn from
:data:`SEED` (a failure names its case, rerun it alone with ``-k``), and bounded (a few dozen
cases, a few seconds each at most) so the module stays well under a minute.

The input half of issue 16 added: pipeline texts with bytes that are not UTF-8 and YAML that
builds non-JSON values (dates, ``!!binary``, ``!!set``, aliases, deep nesting); ``--set``
values of inf, nan, dates and recursive aliases; one line for a YAML syntax error; and mutated
PointCloud2 and CameraInfo messages (their layout fields against their data), decoded directly
and through ``extract``.
"""

from __future__ import annotations

import json
import random
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from typer.testing import CliRunner, Result

from ctl_data.atomic import TMP_TAG, file_sha256
from ctl_data.cli import data_app, train_app
from ctl_data.datasets.synthetic import make_synthetic_dataset
from ctl_data.package_data import PIPELINES_DIR
from tests.conftest import SimBags

SEED = 16
runner = CliRunner()
CAMERA = ("/camera/color/image_raw/compressed", "/camera/color/camera_info",
          "/camera/depth/color/points")
TINY = ["--budget", "quick", "--set", "train.t_budget.max_epochs=2", "--set",
        "train.t_budget.check_every=1", "--set", "train.r_budget.max_epochs=2", "--set",
        "train.r_budget.check_every=1", "--set", "train.batch_size=64", "--set",
        "train.recall.samples_saved=8"]
#: Values a mutated config key or meta.json field gets (JSON types only: see the module doc).
VALUES: list[Any] = [None, "", "abc", "d1", -1, 0, 1, 2.5, -1e-9, 1e12, 10**30, True, [],
                     [1, "a"], [[]], {}, {"x": 1}, "1.0", [0.0] * 3]
#: ``--set`` right-hand sides (parsed as YAML by the CLI).
SET_VALUES = ["abc", "-1", "0", "1e12", "[1, 2]", "{a: 1}", "null", "''", "true", "[]",
              "-0.0", "1e-300", "[[1]]", "'1.0'", ".inf", "-.inf", ".nan", "[1, .nan]",
              "2024-01-01", "!!binary aGk=", "!!set {a}", "&a [*a]", "[" * 80 + "]" * 80]
#: Pieces spliced into a pipeline text: non-JSON YAML, aliases, nesting, non-UTF-8 bytes.
YAML_PIECES = ["2024-01-01", "!!binary aGk=", "!!set {a, b}", "&a [1, *a]", "*nope",
               "[" * 100 + "]" * 100, ".nan", ".inf", "!!python/name:os.system", "\xe9",
               "\xff\xfe", "&x {a: 1}", "<<: *x"]

#: Every error, a YAML syntax error included, is one line.
MULTILINE_YAML_ERRORS = False


def _ok_or_one_error(res: Result, case: str, multiline_ok: bool = False) -> str | None:
    """Exit 0, or exit 1 with one ``error:`` line last and no traceback; the error line."""
    exc = res.exception
    assert exc is None or isinstance(exc, SystemExit), f"{case}: traceback: {exc!r}"
    assert "Traceback" not in res.output, f"{case}: {res.output}"
    if res.exit_code == 0:
        return None
    assert res.exit_code == 1, f"{case}: exit {res.exit_code}: {res.output}"
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    errors = [i for i, ln in enumerate(lines) if ln.startswith("error")]
    if multiline_ok and len(errors) == 1 and lines[errors[0]].startswith("error: "):
        return lines[errors[0]]
    assert errors == [len(lines) - 1], f"{case}: {res.output}"
    assert lines[-1].startswith("error: "), f"{case}: {res.output}"
    return lines[-1]


def _leaves(obj: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    """Paths to every value in nested dicts and lists (containers included)."""
    if path:
        yield path
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _leaves(v, (*path, i))


def _mutate_tree(obj: Any, rng: random.Random) -> tuple[Any, str]:
    """A copy of ``obj`` with one value replaced, one key removed or one key added."""
    out = json.loads(json.dumps(obj))
    paths = list(_leaves(out))
    path = rng.choice(paths)
    parent = out
    for p in path[:-1]:
        parent = parent[p]
    kind = rng.choice(["replace", "replace", "delete", "add"])
    if kind == "delete":
        del parent[path[-1]]
        return out, f"delete {'.'.join(map(str, path))}"
    if kind == "add" and isinstance(parent, dict):
        parent[f"fuzz_{rng.randrange(100)}"] = rng.choice(VALUES)
        return out, f"add a key beside {'.'.join(map(str, path))}"
    value = rng.choice(VALUES)
    parent[path[-1]] = json.loads(json.dumps(value))
    return out, f"{'.'.join(map(str, path))} = {value!r}"


def _flip(data: bytes, rng: random.Random, n: int, start: int = 0) -> bytes:
    raw = bytearray(data)
    for _ in range(n):
        i = rng.randrange(start, len(raw))
        raw[i] ^= rng.randrange(1, 256)
    return bytes(raw)


def _no_temporaries(*folders: Path) -> None:
    for f in folders:
        if f.exists():
            left = [p for p in f.rglob("*") if TMP_TAG in p.name]
            assert not left, left


# ---------------------------------------------------------------- bags

@pytest.fixture(scope="module")
def odom_bag(sim_bags: SimBags) -> Path:
    """A small simulated bag without camera and cloud (odometry, commands, tf)."""
    return sim_bags.without(sim_bags.get("park", 4, seed=3), *CAMERA)


def _bag_cases(bag: Path, rng: random.Random, n: int) -> Iterator[tuple[str, bytes]]:
    data = bag.read_bytes()
    for i in range(n):
        if i % 3 == 2:
            cut = rng.randrange(0, len(data))
            yield f"truncated at {cut} of {len(data)}", data[:cut]
        else:
            k = rng.choice([1, 4, 20, 200])
            yield f"{k} flipped byte(s) #{i}", _flip(data, rng, k)


def test_mutated_bags(odom_bag: Path, tmp_path: Path) -> None:
    rng = random.Random(SEED)
    good = tmp_path / "good"
    res = runner.invoke(data_app, ["extract", str(odom_bag), "--out", str(good), "--stages",
                                   "traction", "-q"])
    assert res.exit_code == 0, res.output
    before = {p.name: p.read_bytes() for p in good.iterdir()}
    failed = 0
    for i, (case, data) in enumerate(_bag_cases(odom_bag, rng, 12)):
        bag = tmp_path / f"m{i}" / odom_bag.name
        bag.parent.mkdir()
        bag.write_bytes(data)
        _ok_or_one_error(runner.invoke(data_app, ["info", str(bag)]), f"info, {case}")
        if i % 2:  # extraction reads every message: half of the cases
            continue
        out = tmp_path / f"out{i}"
        res = runner.invoke(data_app, ["extract", str(bag), "--out", str(out), "--stages",
                                       "traction", "-q"])
        if _ok_or_one_error(res, f"extract, {case}") is not None:
            failed += 1
        # whole files only: each table there is vouched for by the manifest's sha256
        manifest = json.loads((out / "manifest.json").read_text()) if \
            (out / "manifest.json").exists() else {"products": {}}
        vouched = {e["file"]: e["sha256"] for e in manifest["products"].values()}
        for p in out.glob("*.parquet") if out.exists() else []:
            assert vouched.get(p.name) == file_sha256(p), f"{case}: {p}"
        _no_temporaries(out, tmp_path / f"m{i}")
        # the mutated bag into the good folder: refused with nothing touched, or (flipped
        # bytes that keep the time span and the message counts: the same bag to the cheap
        # fingerprint) up to date with its tables as they were
        res = runner.invoke(data_app, ["extract", str(bag), "--out", str(good), "--stages",
                                       "traction", "-q"])
        now = {p.name: p.read_bytes() for p in good.iterdir()}
        if _ok_or_one_error(res, f"extract into another bag's folder, {case}") is None:
            assert "ran nothing" in res.output, case
            now["manifest.json"] = before["manifest.json"]  # it records the bag's new path
            (good / "manifest.json").write_bytes(before["manifest.json"])
        assert now == before, case
    assert failed >= 1  # the campaign did reach the error paths


# ---------------------------------------------------------------- clouds and cameras

def _mutate_cloud(msg: Any, rng: random.Random) -> tuple[Any, str]:
    """One PointCloud2 with one or two layout fields changed (the data kept, or cut)."""
    import dataclasses

    changes = []
    for _ in range(rng.choice([1, 1, 2])):
        what = rng.choice(["point_step", "row_step", "width", "height", "is_bigendian",
                           "offset", "datatype", "data"])
        if what == "offset":
            f = rng.randrange(len(msg.fields))
            fields = list(msg.fields)
            fields[f] = dataclasses.replace(fields[f], offset=rng.choice(
                [0, 1, 3, 13, msg.point_step - 1, msg.point_step, 2**31]))
            msg = dataclasses.replace(msg, fields=fields)
            changes.append(f"{fields[f].name}.offset={fields[f].offset}")
        elif what == "datatype":
            f = rng.randrange(len(msg.fields))
            fields = list(msg.fields)
            fields[f] = dataclasses.replace(fields[f], datatype=rng.choice([0, 1, 2, 5, 8, 9]))
            msg = dataclasses.replace(msg, fields=fields)
            changes.append(f"{fields[f].name}.datatype={fields[f].datatype}")
        elif what == "data":
            cut = rng.randrange(len(msg.data))
            msg = dataclasses.replace(msg, data=msg.data[:cut])
            changes.append(f"data cut to {cut}")
        elif what == "is_bigendian":
            msg = dataclasses.replace(msg, is_bigendian=not msg.is_bigendian)
            changes.append(f"is_bigendian={msg.is_bigendian}")
        else:
            old = getattr(msg, what)
            value = rng.choice([0, 1, old - 1, old + 3, old * 2, old // 2, 2**31])
            msg = dataclasses.replace(msg, **{what: value})
            changes.append(f"{what}={value}")
    return msg, ", ".join(changes)


def _mutate_camera(msg: Any, rng: random.Random) -> tuple[Any, str]:
    import dataclasses

    import numpy as np

    what = rng.choice(["width", "height", "k"])
    if what == "k":
        k = np.array(msg.k, dtype=np.float64)
        k[rng.choice([0, 2, 4, 5])] = rng.choice([0.0, -1.0, float("nan"), float("inf"), 1e300])
        return dataclasses.replace(msg, k=k), f"k={k.tolist()}"
    value = rng.choice([0, 1, 2**31 - 1])
    return dataclasses.replace(msg, **{what: value}), f"{what}={value}"


@pytest.fixture(scope="module")
def camera_bag(sim_bags: SimBags) -> Path:
    return sim_bags.get("park", 4, seed=3)


def _first(bag: Path, topic: str, n: int) -> list[tuple[int, Any, str]]:
    from ctl_data.bags import open_bag

    out = []
    with open_bag(bag) as b:
        for _, msgtype, log_ns, msg in b.messages([topic]):
            out.append((log_ns, msg, msgtype))
            if len(out) == n:
                break
    return out


def _decoded(fn: Any, *args: Any) -> tuple[Any, str | None]:
    """``fn(*args)`` and None, or None and the MessageError's text (any other exception
    propagates: the fuzz case fails)."""
    from ctl_data.errors import MessageError

    try:
        return fn(*args), None
    except MessageError as err:
        return None, str(err)


def test_mutated_cloud_and_camera_messages(camera_bag: Path) -> None:
    """Layout fields of real messages changed: a decoded cloud or a MessageError naming the
    stamp, never another exception; same for CameraInfo."""
    from ctl_data.bags import decode as dec

    rng = random.Random(SEED + 5)
    clouds = _first(camera_bag, CAMERA[2], 3)
    refused = 0
    for i in range(60):
        log_ns, msg, _ = clouds[i % len(clouds)]
        bad, case = _mutate_cloud(msg, rng)
        cloud, err = _decoded(dec.pointcloud2, bad, log_ns)
        if err is not None:
            assert "point cloud at stamp" in err, f"{case}: {err}"
            assert "\n" not in err
            refused += 1
            continue
        assert cloud.xyz.ndim == 2, case
        assert cloud.xyz.shape[1] == 3, case
    assert refused >= 30
    (_, info, _), = _first(camera_bag, CAMERA[1], 1)
    for _ in range(12):
        bad, case = _mutate_camera(info, rng)
        model, err = _decoded(dec.camera_info, bad)
        if err is not None:
            assert "camera_info of frame" in err, f"{case}: {err}"
            continue
        assert model.width > 0, case
        assert model.height > 0, case


def test_mutated_clouds_through_extract(camera_bag: Path, tmp_path: Path) -> None:
    """A bag whose 5th cloud has a broken layout: one error line naming the bag, the topic
    and the stamp, and nothing written."""
    from mcap.reader import make_reader

    from ctl_data.bags.writer import McapBagWriter

    rng = random.Random(SEED + 6)
    refused = 0
    for i in range(3):
        bag = tmp_path / f"c{i}" / camera_bag.name
        bag.parent.mkdir()
        case = ""
        with open(camera_bag, "rb") as fh, McapBagWriter(bag, compression="none") as w:
            seen = 0
            for schema, channel, m in make_reader(fh).iter_messages(log_time_order=True):
                assert schema is not None
                w.add_topic(channel.topic, schema.name,
                            latched="offered_qos_profiles" in channel.metadata)
                if channel.topic != CAMERA[2] or seen != 4:
                    seen += channel.topic == CAMERA[2]
                    w.write_raw(channel.topic, m.log_time, m.data)
                    continue
                seen += 1
                msg, case = _mutate_cloud(w.typestore.deserialize_cdr(m.data, schema.name), rng)
                w.write(channel.topic, m.log_time, msg)
        out = tmp_path / f"out{i}"
        res = runner.invoke(data_app, ["extract", str(bag), "--out", str(out), "--stages",
                                       "traction,elevation,snapshots,contacts", "--set",
                                       "contacts.layers=[geo_trav]", "-q"])
        line = _ok_or_one_error(res, f"extract, cloud {case}")
        if line is not None:
            refused += 1
            assert f"{bag}: topic {CAMERA[2]}: point cloud at stamp" in line, line
            assert not list(out.glob("*.parquet")), case
        _no_temporaries(out, bag.parent)
    assert refused >= 1


# ---------------------------------------------------------------- configs

def _text_mutations(text: str, rng: random.Random, n: int) -> Iterator[tuple[str, bytes]]:
    """Printable characters replaced, and (every other case) a YAML piece of
    :data:`YAML_PIECES` spliced in; bytes, so that some are not UTF-8."""
    printable = [chr(c) for c in range(32, 127)] + ["\n", "\t"]
    for made in range(1, n + 1):
        chars = list(text)
        for _ in range(rng.choice([1, 3, 10])):
            chars[rng.randrange(len(chars))] = rng.choice(printable)
        out = "".join(chars).encode()
        case = f"text mutation #{made}"
        if made % 2:
            piece = rng.choice(YAML_PIECES).encode().decode("unicode_escape").encode("latin-1")
            i = rng.randrange(len(out))
            out = out[:i] + piece + out[i:]
            case += f" with {piece!r}"
        yield case, out


def test_mutated_pipelines(tmp_path: Path) -> None:
    rng = random.Random(SEED + 1)
    text = (PIPELINES_DIR / "sim.yaml").read_text()
    base = yaml.safe_load(text)
    cases: list[tuple[str, bytes]] = list(_text_mutations(text, rng, 16))
    for _ in range(24):
        tree, case = _mutate_tree(base, rng)
        cases.append((case, yaml.safe_dump(tree).encode()))
    missing = tmp_path / "no-such-bag.mcap"  # every case stops at the config or at the bag
    for i, (case, yml) in enumerate(cases):
        p = tmp_path / f"p{i}.yaml"
        p.write_bytes(yml)
        res = runner.invoke(data_app, ["extract", str(missing), "-p", str(p), "--out",
                                       str(tmp_path / "out")])
        multiline = MULTILINE_YAML_ERRORS and case.startswith("text")
        assert _ok_or_one_error(res, f"pipeline {case}", multiline) is not None, case
    assert not (tmp_path / "out").exists()
    keys = [".".join(map(str, k)) for k in _leaves(base) if not isinstance(k[-1], int)]
    for i in range(24):
        key, value = rng.choice(keys), rng.choice(SET_VALUES)
        res = runner.invoke(data_app, ["extract", str(missing), "--set", f"{key}={value}",
                                       "--out", str(tmp_path / "out")])
        assert _ok_or_one_error(res, f"--set {key}={value} #{i}") is not None
    assert not (tmp_path / "out").exists()


def test_mutated_train_settings(tmp_path: Path) -> None:
    from ctl_data.train.config import build_train_config

    rng = random.Random(SEED + 2)
    base = build_train_config("quick", []).to_dict()
    keys = [".".join(map(str, k)) for k in _leaves(base) if not isinstance(k[-1], int)]
    for i in range(24):
        key, value = rng.choice(keys), rng.choice(SET_VALUES)
        res = runner.invoke(train_app, ["continual", "--data", str(tmp_path / "no-data"),
                                        "--seq", "d1", "--method", "cm", "--out",
                                        str(tmp_path / "runs"), "--set",
                                        f"train.{key}={value}"])
        assert _ok_or_one_error(res, f"--set train.{key}={value} #{i}") is not None
    assert not (tmp_path / "runs").exists()


# ---------------------------------------------------------------- checkpoints and run files

@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("fuzz-train")
    data = make_synthetic_dataset(root / "data", envs=2, n=120, seed=7)
    res = runner.invoke(train_app, ["continual", "--data", str(data), "--seq", "d1..d2",
                                    "--method", "proposed", "--seeds", "1", "--out",
                                    str(root / "runs"), "--run-id", "r", *TINY])
    assert res.exit_code == 0, res.output
    return data, root / "runs" / "r"


def test_mutated_checkpoints(trained: tuple[Path, Path], tmp_path: Path) -> None:
    data, run = trained
    rng = random.Random(SEED + 3)
    stage = run / "proposed" / "seed-0" / "stage-2-d2"
    samples = next((data / "env=d1" / "split=test").glob("*.parquet"))
    pred = tmp_path / "pred.parquet"
    pred.write_bytes(b"an earlier prediction")
    meta = json.loads((stage / "meta.json").read_text())
    cases: list[tuple[str, dict[str, bytes]]] = []
    for name in sorted(meta["files"]):
        raw = (stage / name).read_bytes()
        for k in (1, 20):
            cases.append((f"{k} byte(s) of {name}", {name: _flip(raw, rng, k)}))
        cases.append((f"{name} truncated", {name: raw[:rng.randrange(len(raw))]}))
    for _ in range(20):
        m, case = _mutate_tree(meta, rng)
        cases.append((f"meta.json: {case}", {"meta.json": json.dumps(m).encode()}))
    cases.append(("meta.json bytes", {"meta.json": _flip(json.dumps(meta).encode(), rng, 5)}))
    failed = 0
    for i, (case, files) in enumerate(cases):
        ck = tmp_path / f"ck{i}"
        shutil.copytree(stage, ck)
        for name, content in files.items():
            (ck / name).write_bytes(content)
        res = runner.invoke(train_app, ["evaluate", str(ck), "--data", str(data), "--env",
                                        "d1"])
        if _ok_or_one_error(res, f"evaluate, {case}") is not None:
            failed += 1
        res = runner.invoke(train_app, ["predict", str(ck), str(samples), "--out", str(pred)])
        if _ok_or_one_error(res, f"predict, {case}") is not None:
            assert pred.read_bytes() == b"an earlier prediction", case  # untouched
        else:
            pred.write_bytes(b"an earlier prediction")
        shutil.rmtree(ck)
    assert failed >= len(meta["files"]) * 3  # every damaged tensor file is caught
    _no_temporaries(tmp_path)


def test_mutated_run_files(trained: tuple[Path, Path], tmp_path: Path) -> None:
    data, run = trained
    rng = random.Random(SEED + 4)
    copy = tmp_path / "runs" / "r"
    shutil.copytree(run, copy)
    config = json.loads((run / "config.json").read_text())
    metrics = json.loads((run / "metrics.json").read_text())
    resume = ["continual", "--data", str(data), "--seq", "d1..d2", "--method", "proposed",
              "--seeds", "1", "--out", str(copy.parent), "--run-id", "r", "--resume", *TINY]
    for i in range(10):
        if i % 4:
            c, case = _mutate_tree(config, rng)
            (copy / "config.json").write_text(json.dumps(c))
        else:  # bytes: broken JSON, or not UTF-8
            case = f"bytes #{i}"
            (copy / "config.json").write_bytes(_flip(json.dumps(config).encode(), rng, 3))
        stages = {p: p.read_bytes() for p in copy.rglob("*.safetensors")}
        _ok_or_one_error(runner.invoke(train_app, resume), f"--resume, config.json {case}")
        assert {p: p.read_bytes() for p in copy.rglob("*.safetensors")} == stages, case
    (copy / "config.json").write_bytes((run / "config.json").read_bytes())
    for i in range(12):
        m, case = _mutate_tree(metrics, rng)
        (copy / "metrics.json").write_text(json.dumps(m))
        _ok_or_one_error(runner.invoke(train_app, ["compare", str(run), str(copy)]),
                         f"compare, metrics.json {case} #{i}")
    _no_temporaries(copy)
