"""A two-node Ray cluster on this machine, on 127.0.0.1 only (the multi-node tests and bench).

:func:`start_cluster` runs ``ray start --head --node-ip-address 127.0.0.1 --port P --temp-dir
DIR`` (P a free port) and a second node with its own resources; :func:`stop_cluster` stops every
process the two started, found by their session folder and as their children, by process id
(never ``ray stop``, which stops every Ray of the machine's user).

The second node: ``ray start --address`` would do, but Ray's CLI refuses a worker node in its
loopback-only mode (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``) and, without that mode, resolves
127.0.0.1 to the machine's outward address and listens on every interface. So
``python -m tests.ray_node HEAD_ADDRESS TEMP_DIR CPUS`` starts it as ``ray start --address``
does inside (and as Ray's own ``ray.cluster_utils`` does for its tests): one raylet with
``CPUS`` CPUs and a ``second_node`` resource, joined to the head. It prints the node id once
the node is up, then waits; SIGTERM stops the node and every process it started.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOOPBACK = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}  # Ray's single-machine mode


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cluster_env() -> dict[str, str]:
    """The environment of the cluster's processes: loopback mode, this checkout importable."""
    path = [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]
    return {**os.environ, **LOOPBACK, "PYTHONPATH": os.pathsep.join(path)}


#: How long a node may take to come up before the fixture gives up (a loaded 2-core machine
#: needs about a minute; without a limit a node that never starts would hang the test run).
STARTUP_TIMEOUT_S = 240.0


def _first_line(proc: subprocess.Popen[str], timeout: float) -> str:
    """The first line ``proc`` prints, waiting at most ``timeout`` seconds (RuntimeError when
    it printed nothing, exited, or took longer)."""
    stream = proc.stdout
    assert stream is not None
    out: list[str] = []
    reader = threading.Thread(target=lambda: out.append(stream.readline()), daemon=True)
    reader.start()
    reader.join(timeout)
    line = out[0].strip() if out else ""
    if not line:
        state = f"exited with {proc.returncode}" if proc.poll() is not None else \
            f"printed no node id within {timeout:.0f} s"
        raise RuntimeError(f"the second Ray node did not start: it {state}")
    return line


def _start_head(temp: Path, cpus: int, env: dict[str, str], tries: int = 2) -> int:
    """``ray start --head`` on a free port; its port. A start that fails (seen once on a loaded
    2-core machine, with nothing wrong in the code under test) is cleaned up and tried once more
    on a new port; the last failure raises with what Ray printed."""
    ray_bin = str(Path(sys.executable).parent / "ray")
    # Ray 2.61 starts a cluster only with an authentication token (token mode is its default):
    # make the user's token where none is, as a bare ray.init() does for its throwaway local
    # cluster; the in-process drivers of the tests then read the same one
    subprocess.run([ray_bin, "get-auth-token", "--generate"], env=env, capture_output=True,
                   text=True, timeout=120, check=True)
    for attempt in range(1, tries + 1):
        port = free_port()
        res = subprocess.run([ray_bin, "start", "--head", "--node-ip-address", "127.0.0.1",
                              "--port", str(port), "--temp-dir", str(temp), "--num-cpus",
                              str(cpus), "--num-gpus", "0", "--include-dashboard", "false",
                              "--disable-usage-stats"],
                             env=env, capture_output=True, text=True, timeout=180, check=False)
        if res.returncode == 0:
            return port
        said = " | ".join((res.stderr + res.stdout).strip().splitlines()[-6:])
        message = f"ray start --head on port {port} exited {res.returncode}: {said}"
        if attempt == tries:
            raise RuntimeError(message)
        print(f"{message}; trying again", file=sys.stderr)
        stop_cluster(temp, None)
        temp.mkdir(parents=True, exist_ok=True)
    raise AssertionError("unreachable")


def start_cluster(temp: Path, head_cpus: int, second_cpus: int
                  ) -> tuple[str, subprocess.Popen[str], set[str]]:
    """Start the head and the second node; their address, the second node's launcher and
    the ids of the two (alive) nodes. On failure the caller still calls :func:`stop_cluster`."""
    env = cluster_env()
    port = _start_head(temp, head_cpus, env)
    address = f"127.0.0.1:{port}"
    second = subprocess.Popen([sys.executable, "-m", "tests.ray_node", address, str(temp),
                               str(second_cpus)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                              text=True)
    node2 = _first_line(second, timeout=STARTUP_TIMEOUT_S)
    listing = subprocess.run(
        [sys.executable, "-c", "import json, ray; ray.init(address='" + address +
         "', logging_level='ERROR'); print(json.dumps([n['NodeID'] for n in ray.nodes() "
         "if n['Alive']]))"], env=env, check=True, capture_output=True, text=True, timeout=120)
    nodes = set(json.loads(listing.stdout.strip().splitlines()[-1]))
    if node2 not in nodes or len(nodes) != 2:
        raise RuntimeError(f"expected the head and {node2} alive, got {sorted(nodes)}")
    return address, second, nodes


def processes_of(temp: Path) -> list[int]:
    """Processes of the Ray session(s) under ``temp``: those naming it, and their children."""
    parent: dict[int, int] = {}
    mine: set[int] = set()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ")
            stat = (d / "stat").read_text()
        except OSError:
            continue
        parent[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
        if str(temp).encode() in cmd:
            mine.add(int(d.name))
    while True:
        kids = {p for p, pp in parent.items() if pp in mine} - mine
        if not kids:
            break
        mine |= kids
    return sorted(mine - {os.getpid()})


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def stop_cluster(temp: Path, second: subprocess.Popen[str] | None) -> None:
    """Stop the second node's launcher, then every process left of the sessions under
    ``temp`` (SIGTERM, then SIGKILL after 10 s), and remove ``temp``."""
    if second is not None and second.poll() is None:
        second.terminate()
        try:
            second.wait(30)
        except subprocess.TimeoutExpired:
            second.kill()
            second.wait()
    pids = processes_of(temp)
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for p in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, sig)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(_alive(p) for p in pids):
            time.sleep(0.2)
    import shutil

    shutil.rmtree(temp, ignore_errors=True)


def main(argv: list[str]) -> None:
    address, temp_dir, cpus = argv[0], argv[1], int(argv[2])
    os.environ.update(LOOPBACK)  # before ray is imported
    from ray._private.node import Node
    from ray._private.parameter import RayParams

    params = RayParams(gcs_address=address, node_ip_address="127.0.0.1", num_cpus=cpus,
                       num_gpus=0, resources={"second_node": 1.0}, temp_dir=temp_dir,
                       include_log_monitor=False, node_manager_port=0,
                       min_worker_port=0, max_worker_port=0)
    params.dashboard_agent_listen_port = None  # a free one (the head's agent has the default)
    node = Node(params, head=False, shutdown_at_exit=True, spawn_reaper=True)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # exit runs the node's atexit stop
    print(node.node_id, flush=True)
    while True:
        time.sleep(3600)


if __name__ == "__main__":
    main(sys.argv[1:])
