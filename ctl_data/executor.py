"""Where jobs run: one seam, two engines (``--executor local`` and ``--executor ray``).

A *job* is a small picklable value (paths and a config dict, never arrays) and a module-level
function that does one unit of work with it: extract one bag, simulate one environment, train
one (method, seed) lineage. :func:`run_jobs` maps the function over the jobs and returns one
:class:`Outcome` per job, in job order: its result, or why it failed. A failing job fails only
itself; the caller decides what the failures mean (a per-bag table and exit 1, see
:func:`failure_table`). The results are the same whichever engine ran them: each job reads and
writes only its own files, from its own inputs.

Engines:

- ``local`` (the default): this process for one worker or one job; otherwise a pool of
  ``workers`` spawned processes on this machine. Each worker dies with this process (a
  parent-death signal and a watchdog, :func:`ctl_data.workers.die_with_parent`; ``kill -9``
  included), and an error, Ctrl-C, SIGTERM or SIGHUP ends the pool's workers rather than
  waiting for their jobs.
- ``ray``: one Ray task per job. With an address (``--ray-address`` or ``RAY_ADDRESS``) the run
  joins that cluster; without, a Ray instance starts on 127.0.0.1 only (no dashboard, nothing
  listening on other interfaces, its own session folder) and stops when the run ends. Each task
  declares its CPUs (and GPUs) as :class:`Resources`; a worker process that dies mid-task is
  retried (:data:`RAY_RETRIES` times), an exception the job raises is not (a bad bag stays bad).
  Tasks are spread over the nodes. Ray is an optional dependency: ``pip install 'ctl[ray]'``.

The function runs in a worker where :func:`where` says which engine, node, host and process ran
it (the extraction manifest records it in ``timing_s.worker``).
"""

from __future__ import annotations

import ipaddress
import logging
import os
import shutil
import socket
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

from ctl_data import logs
from ctl_data.errors import ConfigError, CtlError
from ctl_data.workers import die_with_parent, end_workers, terminate_on_signals

log = logging.getLogger(__name__)

EXECUTORS = ("local", "ray")
#: Times Ray reruns a task whose worker process died (killed, out of memory, node lost).
RAY_RETRIES = 3
#: Test hook: ``NAME:FLAG_FILE`` makes the first attempt of job NAME end its process at once
#: (``os._exit``) unless FLAG_FILE exists, which it creates first: a worker killed mid-task.
CRASH_ONCE_ENV = "CTL_EXECUTOR_CRASH_ONCE"
#: Ray's switch for single-machine clusters: with it set to 0, Ray keeps every node and its
#: servers on 127.0.0.1 (it is read when ray is imported).
_RAY_LOCAL_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
INSTALL_HINT = "pip install 'ctl[ray]' (or `make setup`, which installs it)"

J = TypeVar("J")
R = TypeVar("R")


@dataclass(frozen=True)
class ExecutorSpec:
    """Which engine runs the jobs and how many at once.

    ``workers``: local, the processes (None: 1, this process); ray, at most that many tasks in
    flight (None: as many as the cluster's resources admit). ``address``: the Ray cluster to
    join (None: ``RAY_ADDRESS`` if set, else a local Ray on 127.0.0.1)."""

    kind: str = "local"
    workers: int | None = None
    address: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise ConfigError(f"--executor {self.kind!r}: expected one of "
                              f"{', '.join(EXECUTORS)}")
        if self.workers is not None and self.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}")
        if self.address is not None and self.kind != "ray":
            raise ConfigError("--ray-address is for --executor ray")

    @property
    def parallel(self) -> int:
        """Jobs that may run at once on this machine (local) or None (ray: the cluster's)."""
        return 0 if self.kind == "ray" else (self.workers or 1)


@dataclass(frozen=True)
class Resources:
    """What one task asks of a node (Ray schedules by it; the local pool has one job per
    process). ``threads`` is what the job should hand torch: its CPUs."""

    cpus: float = 1.0
    gpus: float = 0.0

    @property
    def threads(self) -> int:
        return max(1, int(self.cpus))


@dataclass(frozen=True)
class Outcome(Generic[R]):
    """One job's end: its result, or ``error`` (one line: why it failed)."""

    index: int
    name: str
    result: R | None
    error: str | None
    where: dict[str, Any]
    seconds: float
    #: the exception itself (driver side), for a caller that re-raises a lone job's error
    exception: BaseException | None = field(default=None, compare=False, repr=False)

    @property
    def ok(self) -> bool:
        return self.error is None


# ---------------------------------------------------------------- inside a worker

_where: dict[str, Any] = {}


def where() -> dict[str, Any]:
    """Which engine, node, host and process run the current job (this process: local)."""
    return dict(_where) or {"executor": "local", "node": socket.gethostname(),
                            "host": socket.gethostname(), "pid": os.getpid()}


def _crash_once(name: str) -> None:
    spec = os.environ.get(CRASH_ONCE_ENV)
    if not spec:
        return
    target, _, flag = spec.partition(":")
    if target == name and flag and not Path(flag).exists():
        Path(flag).write_text(f"{os.getpid()}\n")
        os._exit(17)


def _call(fn: Callable[[J], R], job: J, name: str, info: dict[str, Any],
          verbosity: logs.Verbosity | None) -> tuple[R, dict[str, Any], float]:
    """Run one job in a worker; returns its result, where it ran and how long it took."""
    global _where
    logs.init_worker(verbosity)
    _crash_once(name)
    _where = {**info, "host": socket.gethostname(), "pid": os.getpid()}
    t0 = time.perf_counter()
    try:
        return fn(job), dict(_where), time.perf_counter() - t0
    finally:
        _where = {}


def _ray_call(fn: Callable[[J], R], job: J, name: str,
              verbosity: logs.Verbosity | None) -> tuple[R, dict[str, Any], float]:
    import ray

    node = ray.get_runtime_context().get_node_id()
    return _call(fn, job, name, {"executor": "ray", "node": node}, verbosity)


def _why(err: BaseException) -> str:
    """One line for a failed job: a domain error's own message, else its type and message."""
    if isinstance(err, CtlError):
        return str(err)
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}".rstrip(": ")


# ---------------------------------------------------------------- the driver

def run_jobs(fn: Callable[[J], R], jobs: Sequence[J], names: Sequence[str], spec: ExecutorSpec,
             resources: Resources | None = None) -> list[Outcome[R]]:
    """Run ``fn(job)`` for every job on ``spec``'s engine; one outcome per job, in job order."""
    out = sorted(iter_jobs(fn, jobs, names, spec, resources), key=lambda o: o.index)
    return out


def iter_jobs(fn: Callable[[J], R], jobs: Sequence[J], names: Sequence[str], spec: ExecutorSpec,
              resources: Resources | None = None) -> Iterator[Outcome[R]]:
    """As :func:`run_jobs`, yielding each outcome as its job ends."""
    if len(names) != len(jobs):
        raise ValueError("one name per job")
    res = resources or Resources()
    if spec.kind == "ray":
        yield from _ray_jobs(fn, jobs, names, spec, res)
    elif (spec.workers or 1) <= 1 or len(jobs) <= 1:
        yield from _inline_jobs(fn, jobs, names)
    else:
        yield from _pool_jobs(fn, jobs, names, spec.workers or 1)


def _inline_jobs(fn: Callable[[J], R], jobs: Sequence[J],
                 names: Sequence[str]) -> Iterator[Outcome[R]]:
    for i, (job, name) in enumerate(zip(jobs, names, strict=True)):
        t0 = time.perf_counter()
        info = where()
        try:
            result, info, _ = _call(fn, job, name, {"executor": "local",
                                                    "node": socket.gethostname()}, None)
        except Exception as err:
            log.debug("%s failed", name, exc_info=True)
            yield Outcome(i, name, None, _why(err), info, time.perf_counter() - t0, err)
            continue
        yield Outcome(i, name, result, None, info, time.perf_counter() - t0)


def _pool_jobs(fn: Callable[[J], R], jobs: Sequence[J], names: Sequence[str],
               workers: int) -> Iterator[Outcome[R]]:
    import multiprocessing as mp

    host = socket.gethostname()
    info = {"executor": "local", "node": host}
    # spawned workers start with logging unconfigured: hand them the parent's levels
    verbosity = logs.worker_verbosity()
    # each worker dies with this process (kill -9 included); SIGTERM/SIGHUP unwind to `finally`
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                             initializer=die_with_parent, initargs=(os.getpid(),))
    finished = False
    try:
        with terminate_on_signals():
            yield from _pool_outcomes(ex, fn, jobs, names, info, verbosity)
        finished = True
    finally:
        if finished:
            ex.shutdown(wait=True)
        else:  # an error, Ctrl-C, a signal or a caller that stopped early: do not wait for jobs
            live = dict(getattr(ex, "_processes", None) or {})  # pid -> Process
            ex.shutdown(wait=False, cancel_futures=True)
            end_workers(live.values())
            log.debug("ended the pool's %d workers", len(live))


def _pool_outcomes(ex: ProcessPoolExecutor, fn: Callable[[J], R], jobs: Sequence[J],
                   names: Sequence[str], info: dict[str, Any],
                   verbosity: logs.Verbosity | None) -> Iterator[Outcome[R]]:
    host = info["node"]
    t0 = time.perf_counter()
    futs: dict[Future[tuple[R, dict[str, Any], float]], int] = {
        ex.submit(_call, fn, job, name, info, verbosity): i
        for i, (job, name) in enumerate(zip(jobs, names, strict=True))}
    pending = set(futs)
    while pending:
        done, pending = wait(pending, return_when=FIRST_COMPLETED)
        for fut in sorted(done, key=futs.__getitem__):
            i = futs[fut]
            err = fut.exception()
            if err is not None:
                yield Outcome(i, names[i], None, _why(err), {**info, "host": host},
                              time.perf_counter() - t0, err)
            else:
                result, ran_on, secs = fut.result()
                yield Outcome(i, names[i], result, None, ran_on, secs)


def _loopback(address: str | None) -> bool:
    if address is None:
        return True
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@contextmanager
def _ray_session(spec: ExecutorSpec, cpus: int | None = None) -> Iterator[Any]:
    """Ray, joined to ``spec``'s cluster or started on 127.0.0.1 for this run (and stopped)."""
    address = spec.address or os.environ.get("RAY_ADDRESS") or None
    local = _loopback(address)
    saved = os.environ.get(_RAY_LOCAL_ENV)
    if local:  # keep Ray on the loopback interface (read by Ray at import time)
        os.environ[_RAY_LOCAL_ENV] = "0"
    try:
        import ray
        from ray._private import ray_constants
    except ImportError:
        _restore_env(saved)
        raise ConfigError(f"--executor ray needs Ray, which is not installed: {INSTALL_HINT}"
                          ) from None
    before = ray_constants.ENABLE_RAY_CLUSTER
    if local:  # a process that imported ray earlier read the switch then
        ray_constants.ENABLE_RAY_CLUSTER = False
    temp = None
    quiet = logs.current().quiet  # -q: none of Ray's own lines (its workers', its loggers')
    kwargs: dict[str, Any] = {"log_to_driver": not quiet,
                              "logging_level": logging.ERROR if quiet else logging.WARNING}
    if quiet:  # the usage-stats notice is printed, not logged; Ray reads this at init
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if os.environ.get(CRASH_ONCE_ENV):  # the test hook reaches the workers through the job
        kwargs["runtime_env"] = {"env_vars": {CRASH_ONCE_ENV: os.environ[CRASH_ONCE_ENV]}}
    try:
        if address is not None:
            log.info("ray: joining the cluster at %s", address)
            ray.init(address=address, **kwargs)
        else:
            temp = tempfile.mkdtemp(prefix="ctl-ray-")
            ray.init(num_cpus=cpus or os.cpu_count() or 1, include_dashboard=False,
                     _node_ip_address="127.0.0.1", _temp_dir=temp, **kwargs)
            log.info("ray: started a local instance on 127.0.0.1 (%s CPUs; session %s)",
                     ray.cluster_resources().get("CPU"), temp)
    except ConnectionError as err:
        ray_constants.ENABLE_RAY_CLUSTER = before
        _restore_env(saved)
        raise ConfigError(f"--ray-address {address}: cannot join the Ray cluster: {err}"
                          ) from None
    try:
        yield ray
    finally:
        ray.shutdown()
        ray_constants.ENABLE_RAY_CLUSTER = before
        _restore_env(saved)
        if temp is not None:
            shutil.rmtree(temp, ignore_errors=True)


def _restore_env(saved: str | None) -> None:
    if saved is None:
        os.environ.pop(_RAY_LOCAL_ENV, None)
    else:
        os.environ[_RAY_LOCAL_ENV] = saved


def _ray_jobs(fn: Callable[[J], R], jobs: Sequence[J], names: Sequence[str], spec: ExecutorSpec,
              res: Resources) -> Iterator[Outcome[R]]:
    with _ray_session(spec) as ray:
        gpus = res.gpus if ray.cluster_resources().get("GPU", 0) >= res.gpus else 0.0
        if gpus < res.gpus:
            log.info("ray: the cluster has no GPU: the tasks run on CPUs")
        task = ray.remote(_ray_call).options(
            num_cpus=res.cpus, num_gpus=gpus, max_retries=RAY_RETRIES, retry_exceptions=False,
            scheduling_strategy="SPREAD")
        verbosity = logs.worker_verbosity()
        limit = spec.workers or len(jobs)
        todo = list(enumerate(zip(jobs, names, strict=True)))
        running: dict[Any, tuple[int, float]] = {}
        while todo or running:
            while todo and len(running) < limit:
                i, (job, name) = todo.pop(0)
                running[task.remote(fn, job, name, verbosity)] = (i, time.perf_counter())
            done, _ = ray.wait(list(running), num_returns=1)
            for ref in done:
                i, t0 = running.pop(ref)
                try:
                    result, ran_on, secs = ray.get(ref)
                except ray.exceptions.RayTaskError as err:  # the job raised: not retried
                    cause = err.cause if isinstance(err.cause, BaseException) else err
                    yield Outcome(i, names[i], None, _why(cause), {"executor": "ray"},
                                  time.perf_counter() - t0, cause)
                except ray.exceptions.RayError as err:  # worker lost RAY_RETRIES + 1 times
                    first = str(err).strip().splitlines()
                    yield Outcome(i, names[i], None,
                                  f"{type(err).__name__} after {RAY_RETRIES} retries: "
                                  f"{first[0] if first else ''}", {"executor": "ray"},
                                  time.perf_counter() - t0, err)
                else:
                    yield Outcome(i, names[i], result, None, ran_on, secs)


# ---------------------------------------------------------------- reporting

def failure_table(outcomes: Sequence[Outcome[Any]], ok_text: Callable[[Any], str],
                  what: str = "bag") -> list[str]:
    """The per-job table: name, ok or failed, where it ran, and what it did or why it failed."""
    rows = [(o.name, "ok" if o.ok else "FAILED", _node(o.where),
             ok_text(o.result) if o.ok else (o.error or "")) for o in outcomes]
    head = (what, "status", "node", "result / why")
    widths = [max(len(r[k]) for r in [head, *rows]) for k in range(3)]
    return ["  ".join([*(c.ljust(w) for c, w in zip(r[:3], widths, strict=True)), r[3]])
            for r in [head, *rows]]


def _node(info: dict[str, Any]) -> str:
    node = str(info.get("node") or "-")
    return node[:12] if info.get("executor") == "ray" else node


def raise_failures(outcomes: Sequence[Outcome[Any]], spec: ExecutorSpec, what: str,
                   ok_text: Callable[[Any], str], then: str) -> None:
    """Raise if a job failed: a lone job's own error as it was raised (a domain error, or any
    error on the local engine, traceback and all), else :class:`JobsFailed` with the table.
    ``what`` names the jobs in the message (bags, jobs); ``then`` ends it (what is kept)."""
    failed = [o for o in outcomes if not o.ok]
    if not failed:
        return
    exc = failed[0].exception
    if len(outcomes) == 1 and exc is not None and (isinstance(exc, CtlError)
                                                   or spec.kind == "local"):
        raise exc
    raise JobsFailed(f"{len(failed)} of {len(outcomes)} {what} failed: "
                     f"{', '.join(o.name for o in failed)} (why: the table above); {then}",
                     failure_table(outcomes, ok_text, what.rstrip("s")))


class JobsFailed(CtlError):
    """Some jobs of a run failed; the others' outputs are kept. ``table`` says which and why."""

    def __init__(self, message: str, table: list[str]) -> None:
        super().__init__(message)
        self.table = table
