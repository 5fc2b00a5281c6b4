"""``--executor ray`` on a real two-node Ray cluster on this machine (127.0.0.1 only).

One cluster per module: a head started with ``ray start --head`` and a second node with its own
resources (:mod:`tests.ray_node`), each with one CPU, so that two tasks at once run on two nodes.
Each command joins it with ``--ray-address`` and must give the bytes ``--executor local
--workers 1`` gives: build-dataset over simulated bags and over the five real Neato bags
(pipeline neato), extract with a bad bag and a killed worker, continual, simulate --all. One
test starts its own local Ray (no address). The fixture stops every
process the cluster started, by process id, whatever happens.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ctl_data.cli import data_app, train_app
from tests.conftest import SHARED
from tests.ray_node import processes_of, start_cluster, stop_cluster

pytest.importorskip("ray", reason="Ray is an optional extra: pip install 'ctl[ray]'")

NEATO = SHARED / "realdata" / "neato"
# short bags: random splits, so that every split gets samples
GEOMETRY = ["--set", "topics.image=null", "--set", "contacts.layers=[geo_trav]",
            "--set", "dataset.split=random"]


@dataclass
class Cluster:
    address: str
    temp: Path
    nodes: set[str]


@pytest.fixture(scope="module")
def cluster() -> Iterator[Cluster]:
    # a short own folder: Ray's socket paths must stay under 108 characters
    temp = Path(tempfile.mkdtemp(prefix="ctl-ray-test-"))
    second: subprocess.Popen[str] | None = None
    try:
        address, second, nodes = start_cluster(temp, head_cpus=1, second_cpus=1)
        yield Cluster(address, temp, nodes)
    finally:
        stop_cluster(temp, second)


def _tree(root: Path) -> dict[str, object]:
    """Every file under ``root``: Parquet and YAML as bytes, JSON without its timing section
    and with ``root`` written as ROOT (the paths are the one thing two runs may differ in); a
    ``_manifest.json`` without the sha256 of JSON files (those hash the paths)."""
    out: dict[str, object] = {}
    for p in sorted(root.rglob("*")):
        if not p.is_file() or p.name.endswith((".lock", ".ctl-lock")):
            continue
        rel = str(p.relative_to(root))
        if p.suffix == ".json":
            d = json.loads(p.read_text().replace(str(root), "ROOT"))
            if isinstance(d, dict):
                d.pop("timing_s", None)
                d.pop("seconds", None)
                if isinstance(d.get("files"), dict) and p.name == "_manifest.json":
                    # a JSON file's sha256 covers the paths in it: its content is compared
                    # above, path-normalised
                    d["files"] = {k: v for k, v in d["files"].items() if not k.endswith(".json")}
            out[rel] = d
        else:
            out[rel] = p.read_bytes()
    return out


def _nodes(work: Path) -> dict[str, str]:
    return {m.parent.name: json.loads(m.read_text())["timing_s"]["worker"]["node"]
            for m in sorted(work.glob("*/manifest.json"))}


def _build(out: Path, envs: list[str], *extra: str) -> tuple[int, str]:
    r = CliRunner().invoke(data_app, ["build-dataset", "--out", str(out / "ds"), "--work",
                                      str(out / "work"), "-q", *GEOMETRY, *extra, *envs])
    return r.exit_code, r.output


def test_build_dataset_on_two_nodes_same_bytes(cluster: Cluster, sim_bags, tmp_path: Path
                                               ) -> None:
    """build-dataset over two simulated bags on the two-node cluster = --workers 1 locally;
    every bag's manifest names the node that ran it, and both nodes ran one."""
    bags = [sim_bags.get("park", 6, seed=0, name="park_01"),
            sim_bags.get("bikepath", 8, seed=1, name="bikepath_01")]
    envs = [f"d1={bags[0]}", f"d2={bags[1]}"]
    code, text = _build(tmp_path / "local", envs, "--workers", "1")
    assert code == 0, text
    code, text = _build(tmp_path / "ray", envs, "--executor", "ray", "--ray-address",
                        cluster.address)
    assert code == 0, text
    local, ray = _tree(tmp_path / "local"), _tree(tmp_path / "ray")
    assert local.keys() == ray.keys()
    for k in local:
        assert local[k] == ray[k], k
    nodes = _nodes(tmp_path / "ray" / "work")
    assert set(nodes.values()) == cluster.nodes  # two bags, spread: one per node
    assert all(v == socket.gethostname() for v in _nodes(tmp_path / "local" / "work").values())


@pytest.mark.skipif(not NEATO.exists(), reason=f"real Neato bags not found at {NEATO}")
def test_real_bags_on_two_nodes(cluster: Cluster, tmp_path: Path) -> None:
    """build-dataset over the five real Neato rosbag2 folders (pipeline neato: laser cloud,
    no camera), one environment each, on the cluster and locally: the same bytes; both nodes
    ran bags. (They need their own pipeline, so the simulated bags are another dataset.)"""
    bags = sorted(p for p in NEATO.iterdir() if (p / "metadata.yaml").exists())
    assert len(bags) == 5
    envs = [f"{b.name}={b}" for b in bags]
    r = CliRunner().invoke(data_app, ["build-dataset", "--pipeline", "neato", "-q",
                                      "--out", str(tmp_path / "local" / "ds"), "--work",
                                      str(tmp_path / "local" / "work"), "--workers", "1", *envs])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(data_app, ["build-dataset", "--pipeline", "neato", "-q",
                                      "--out", str(tmp_path / "ray" / "ds"), "--work",
                                      str(tmp_path / "ray" / "work"), "--executor", "ray",
                                      "--ray-address", cluster.address, *envs])
    assert r.exit_code == 0, r.output
    local, ray = _tree(tmp_path / "local"), _tree(tmp_path / "ray")
    assert local.keys() == ray.keys()
    assert any(k.endswith("samples.parquet") for k in local)
    for k in local:
        assert local[k] == ray[k], k
    assert set(_nodes(tmp_path / "ray" / "work").values()) == cluster.nodes


def test_bad_bag_fails_alone_killed_worker_is_retried(cluster: Cluster, sim_bags,
                                                      tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Three bags on the cluster: a good one, a garbage one, and one whose first worker dies
    mid-task (os._exit). The dead worker's bag is retried and gives the bytes of a local run;
    the bad bag fails alone, the table says which and why, exit 1; a rerun skips the good."""
    good = sim_bags.get("park", 6, seed=0, name="park_01")
    crash = sim_bags.get("bikepath", 8, seed=1, name="bikepath_01")
    bad = tmp_path / "bags" / "broken.mcap"
    bad.parent.mkdir()
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)
    flag = tmp_path / "crashed-once"
    monkeypatch.setenv("CTL_EXECUTOR_CRASH_ONCE", f"{crash}:{flag}")
    args = ["extract", str(good), str(bad), str(crash), "-q", *GEOMETRY[:4]]
    r = CliRunner().invoke(data_app, [*args, "--out", str(tmp_path / "ray"), "--executor", "ray",
                                      "--ray-address", cluster.address])
    assert r.exit_code == 1, r.output
    assert flag.exists()  # the first attempt of the crash bag's task did die
    lines = r.output.strip().splitlines()  # Ray's own lines on the dead worker come first
    table = lines[next(i for i, ln in enumerate(lines) if ln.startswith("bag ")):]
    assert table[0].split()[:3] == ["bag", "status", "node"]
    rows = {ln.split()[0]: ln for ln in table[1:4]}
    assert rows[str(good)].split()[1] == "ok"
    assert rows[str(crash)].split()[1] == "ok"
    assert rows[str(bad)].split()[1] == "FAILED"
    assert str(bad) in rows[str(bad)].split(
        "FAILED", 1)[1]
    assert table[-1].startswith(f"error: 1 of 3 bags failed: {bad}")
    monkeypatch.delenv("CTL_EXECUTOR_CRASH_ONCE")
    r = CliRunner().invoke(data_app, ["extract", str(good), str(crash), "-q", *GEOMETRY[:4],
                                      "--out", str(tmp_path / "local"), "--workers", "1"])
    assert r.exit_code == 0, r.output
    ray = _tree(tmp_path / "ray")
    assert {k: v for k, v in ray.items() if not k.startswith("broken")} == \
        _tree(tmp_path / "local")
    # resume: the two finished bags are skipped, the broken one fails again
    r = CliRunner().invoke(data_app, [*args, "--out", str(tmp_path / "ray"), "--executor", "ray",
                                      "--ray-address", cluster.address])
    assert r.exit_code == 1
    assert r.output.count("nothing to do") == 2, r.output


def test_continual_and_simulate_on_the_cluster(cluster: Cluster, tmp_path: Path) -> None:
    """ctl-train continual (``--seed-block 1``: one task per seed, so two tasks) and simulate
    --all (one task per environment) on the cluster: the checkpoints, metrics and bags of the
    local runs (continual's local run: both seeds in one job)."""
    from ctl_data.datasets.synthetic import make_synthetic_dataset
    from ctl_data.executor import ExecutorSpec
    from ctl_data.sim import ENVIRONMENTS, CameraSpec, SimOptions, record, record_all

    data = make_synthetic_dataset(tmp_path / "data", envs=2, n=200, seed=3)
    tiny = ["--budget", "quick", "--set", "train.t_budget.max_epochs=2", "--set",
            "train.t_budget.check_every=1", "--set", "train.r_budget.max_epochs=2", "--set",
            "train.r_budget.check_every=1", "--set", "train.batch_size=64", "--set",
            "train.recall.samples_saved=16"]
    args = ["continual", "--data", str(data), "--seq", "d1..d2", "--method", "cm",
            "--seeds", "2", "--run-id", "r", *tiny]
    r = CliRunner().invoke(train_app, [*args, "--out", str(tmp_path / "local"),
                                       "--workers", "1"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(train_app, [*args, "--out", str(tmp_path / "ray"), "--executor",
                                       "ray", "--ray-address", cluster.address,
                                       "--seed-block", "1"])
    assert r.exit_code == 0, r.output
    local, ray = _tree(tmp_path / "local"), _tree(tmp_path / "ray")
    assert local.keys() == ray.keys()
    assert any(k.endswith(".safetensors") for k in local)
    for k in local:
        assert local[k] == ray[k], k

    opts = SimOptions(camera=CameraSpec(width=160, height=90), workers=1)
    record_all(tmp_path / "sim", 0.3, 0, False, opts, executor=ExecutorSpec(
        "ray", address=cluster.address))
    ref = record("sand", tmp_path / "ref" / "sand.mcap", 0.3, 0, False, opts)
    assert (tmp_path / "sim" / "sand.mcap").read_bytes() == ref.read_bytes()
    assert sorted(p.name for p in (tmp_path / "sim").glob("*.mcap")) == sorted(
        f"{e}.mcap" for e in ENVIRONMENTS)


def test_navigate_trials_on_the_cluster(cluster: Cluster, tmp_path: Path) -> None:
    """ctl-train navigate's trials as Ray tasks (one per method and trial): the nav.json of the
    in-process run, timing aside."""
    args = ["navigate", "--trials", "2", "--seed", "1", "--set", "nav.mppi.rollouts=32",
            "--set", "nav.mppi.horizon=10", "--set", "nav.scenario.arc_min=8",
            "--set", "nav.scenario.arc_max=12", "--set", "nav.scenario.min_grass=0.5",
            "--set", "nav.scenario.min_depth=0.2", "--set", "nav.scenario.time_per_m=0.8"]
    docs = []
    for name, extra in (("local", []), ("ray", ["--executor", "ray", "--ray-address",
                                                 cluster.address])):
        r = CliRunner().invoke(train_app, [*args, *extra, "--out", str(tmp_path / name)])
        assert r.exit_code == 0, r.output
        doc = json.loads((tmp_path / name / "nav.json").read_text())
        docs.append({k: v for k, v in doc.items() if k != "timing"})
    assert docs[0] == docs[1]


def test_local_ray_starts_on_loopback_and_stops(tmp_path: Path) -> None:
    """Without an address, a Ray starts for the run on 127.0.0.1 and is gone after it."""
    from ctl_data.executor import ExecutorSpec, run_jobs

    out = run_jobs(_where_and_listeners, [0, 1], ["a", "b"], ExecutorSpec("ray"))
    assert all(o.ok for o in out), [o.error for o in out]
    for o in out:
        assert o.result is not None
        ran, outside, listening = o.result
        assert ran["executor"] == "ray"
        assert ran["node"]
        assert listening > 0  # the session's servers were found ...
        assert outside == [], outside  # ... and none listens beyond 127.0.0.1
    assert out[0].result is not None
    temp = Path(str(out[0].result[0]["temp"]))
    temp = next(p for p in [temp, *temp.parents] if p.name.startswith("ctl-ray-"))
    assert not temp.exists()  # its session folder is gone
    assert processes_of(temp) == []  # and so is every process of it
    assert os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER") is None


def _where_and_listeners(_: int) -> tuple[dict[str, object], list[str], int]:
    """In a task: where it runs, and the TCP ports its session's processes listen on outside
    127.0.0.1 (from /proc/net/tcp, matched to the session's processes by socket inode)."""
    import ray

    from ctl_data.executor import where

    temp = Path(ray.get_runtime_context().get_temp_dir())
    pids = processes_of(temp)
    inodes: set[str] = set()
    for p in pids:
        try:
            for fd in Path(f"/proc/{p}/fd").iterdir():
                link = os.readlink(fd)
                if link.startswith("socket:["):
                    inodes.add(link[8:-1])
        except OSError:
            continue
    outside, listening = [], 0
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            f = row.split()
            if f[3] == "0A" and f[9] in inodes:  # LISTEN
                listening += 1
                if not _loopback_hex(f[1].split(":")[0]):
                    outside.append(f[1])
    return {**where(), "temp": str(temp)}, outside, listening


def _loopback_hex(text: str) -> bool:
    """An address of /proc/net/tcp{,6} (32-bit words in host order) is a loopback one."""
    import ipaddress

    raw = b"".join(bytes.fromhex(text[i:i + 8])[::-1] for i in range(0, len(text), 8))
    ip = ipaddress.ip_address(raw)
    mapped = getattr(ip, "ipv4_mapped", None)
    return bool(ip.is_loopback or (mapped is not None and mapped.is_loopback))
