"""Command-line entry points: ``ctl-data`` (bags -> datasets) and ``ctl-train`` (models).

Thin by design: each command parses its options, calls one library function, and maps domain
errors (:class:`ctl_data.errors.CtlError`) to a single ``error: ...`` line and exit code 1.
Every command takes ``-v``/``-q`` (before or after its name) setting the one stderr log handler
of :mod:`ctl_data.logs`; results go to stdout, progress records to stderr. Tests drive
``data_app`` and ``train_app`` in-process with ``typer.testing.CliRunner``.
"""

from __future__ import annotations

import functools
import gc
import inspect
import logging
import platform
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import click
import typer

from ctl_data import __version__, logs
from ctl_data.errors import CtlError

log = logging.getLogger(__name__)

WORKERS_HELP = ("Jobs at once: local, the processes (default 1); ray, at most this many tasks "
                "in flight (default: as many as the cluster's CPUs take).")
VERBOSE_HELP = "More log detail: -v the DEBUG records, -vv other libraries' too."
QUIET_HELP = "Warnings and errors only, no progress bars."
VerboseOpt = Annotated[int, typer.Option("--verbose", "-v", count=True, help=VERBOSE_HELP)]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help=QUIET_HELP)]

F = TypeVar("F", bound=Callable[..., Any])


def _with_log_options(fn: F, path: str) -> Callable[..., Any]:
    """``fn`` taking -v/-q as well (added to the signature typer reads). They add to the app's
    flags, so ``ctl-data -v extract`` and ``ctl-data extract -v`` are the same."""
    sig = inspect.signature(fn, eval_str=True)
    extra = {"verbose_": (VerboseOpt, 0), "quiet_": (QuietOpt, False)}

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        verbose = int(kwargs.pop("verbose_", 0))
        quiet = bool(kwargs.pop("quiet_", False))
        now = logs.current()
        logs.configure(logs.Verbosity(now.verbose + verbose, now.quiet or quiet))
        log.debug("%s: ctl %s, python %s", path, __version__, platform.python_version())
        try:
            return fn(*args, **kwargs)
        finally:
            logs.reset()

    params = [*sig.parameters.values(),
              *(inspect.Parameter(k, inspect.Parameter.KEYWORD_ONLY, default=d, annotation=t)
                for k, (t, d) in extra.items())]
    wrapper.__signature__ = sig.replace(parameters=params)  # type: ignore[attr-defined]
    wrapper.__annotations__ = {**typing.get_type_hints(fn, include_extras=True),
                               **{k: t for k, (t, _) in extra.items()}}
    return wrapper


class _App(typer.Typer):
    """A Typer app whose every command takes -v/-q, without declaring them."""

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        """The console entry: the command, then ``gc.freeze()`` as the process ends. The
        interpreter's last collection walks every object still tracked (some 270,000 after an
        extraction: 0.3 s of a 15 s command); frozen, they are freed without the walk. Tests'
        ``CliRunner`` runs the click command, not this."""
        try:
            return super().__call__(*args, **kwargs)
        finally:
            gc.freeze()

    def command(self, *args: Any, **kwargs: Any) -> Callable[[F], F]:
        register = super().command(*args, **kwargs)

        def decorator(fn: F) -> F:
            name = kwargs.get("name") or (args[0] if args else None) or \
                fn.__name__.replace("_", "-")
            register(_with_log_options(fn, f"{self.info.name} {name}"))
            return fn

        return decorator


data_app = _App(
    name="ctl-data",
    help="Robot bags -> traction labels, gridmaps, wheel-contact samples, datasets.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
train_app = _App(
    name="ctl-train",
    help="Feature encoder and continual traversability training, evaluation, reports.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


@data_app.callback()
def _data_main(verbose: VerboseOpt = 0, quiet: QuietOpt = False) -> None:
    """Robot bags -> traction labels, gridmaps, wheel-contact samples, datasets."""
    logs.configure(logs.Verbosity(verbose, quiet))


@train_app.callback()
def _train_main(verbose: VerboseOpt = 0, quiet: QuietOpt = False) -> None:
    """Feature encoder and continual traversability training, evaluation, reports."""
    logs.configure(logs.Verbosity(verbose, quiet))

# Shared option types.
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a pipeline key: dotted.key=value (repeatable)."),
]
PipelineOpt = Annotated[
    str,
    typer.Option("--pipeline", "-p", help="Pipeline YAML, or a shipped name (sim, jackal)."),
]
ExecutorOpt = Annotated[
    str,
    typer.Option("--executor", help="Where jobs run: local (processes on this machine) or ray "
                 "(one task per job on a Ray cluster; pip install 'ctl[ray]')."),
]
RayAddressOpt = Annotated[
    str | None,
    typer.Option("--ray-address", help="Ray cluster to join, HOST:PORT (default: RAY_ADDRESS, "
                 "else a Ray started on 127.0.0.1 for this run)."),
]


def _executor(kind: str, workers: int | None, address: str | None) -> Any:
    from ctl_data.executor import ExecutorSpec

    return ExecutorSpec(kind, workers, address)


def domain_errors(fn: F) -> F:
    """Turn a CtlError (and Ctrl-C) into one line on stderr and a non-zero exit.

    The last guard: any other exception (a bug, or an input no check foresaw) is one line too,
    naming its type, with a hint to rerun with -v, which prints the traceback after it."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except CtlError as err:
            for line in getattr(err, "table", []):  # JobsFailed: the per-job table first
                typer.echo(line)
            typer.echo(f"error: {_one_line(err)}", err=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            typer.echo("interrupted: finished outputs are kept; rerun to complete", err=True)
            raise typer.Exit(130) from None
        except (typer.Exit, typer.Abort, click.exceptions.Exit, click.exceptions.Abort,
                click.ClickException):
            raise  # typer's and click's own exits and usage errors
        except Exception as err:
            import traceback

            verbose = logs.current().verbose > 0
            hint = "traceback below" if verbose else "rerun with -v for the traceback"
            typer.echo(f"error: unexpected {type(err).__name__}: {_one_line(err)} (a bug in "
                       f"ctl, please report it; {hint})", err=True)
            if verbose:
                typer.echo("".join(traceback.format_exception(err)).rstrip(), err=True)
            raise typer.Exit(1) from None

    return wrapper  # type: ignore[return-value]


def _one_line(err: BaseException) -> str:
    """An exception's message on one line (an error line never spans several)."""
    text = " ".join(line.strip() for line in str(err).splitlines() if line.strip())
    return text or type(err).__name__


def _fmt_stamp(ns: int) -> str:
    import datetime as dt

    t = dt.datetime.fromtimestamp(ns / 1e9, tz=dt.timezone.utc)
    return f"{t:%Y-%m-%d %H:%M:%S.%f}"[:-3] + f" UTC ({ns / 1e9:.3f})"


@data_app.command()
@domain_errors
def info(
    bag: Annotated[Path, typer.Argument(help="Bag: .mcap file, rosbag2 folder, ROS 1 .bag")],
) -> None:
    """Print storage, duration, start/end and per topic its type, count and rate."""
    from ctl_data.bags import bag_info

    i = bag_info(bag)
    typer.echo(f"Files:        {i.path}")
    typer.echo(f"Storage:      {i.storage}")
    typer.echo(f"Duration:     {i.duration_s:.3f} s")
    typer.echo(f"Start:        {_fmt_stamp(i.start_ns)}")
    typer.echo(f"End:          {_fmt_stamp(i.end_ns)}")
    typer.echo(f"Messages:     {i.message_count}")
    typer.echo(f"Topics:       {len(i.topics)}")
    width = max((len(t.name) for t in i.topics), default=5)
    twidth = max((len(t.msgtype) for t in i.topics), default=4)
    typer.echo(f"  {'topic':<{width}}  {'type':<{twidth}}  {'count':>8}  {'rate (Hz)':>9}")
    for t in i.topics:
        typer.echo(f"  {t.name:<{width}}  {t.msgtype:<{twidth}}  {t.count:>8}  {t.rate_hz:>9.2f}")


@data_app.command()
@domain_errors
def simulate(
    env: Annotated[str, typer.Option(help="park, gravel, sand, bikepath, forest, mixed.")] = "park",
    duration: Annotated[str, typer.Option(help="Seconds of driving.")] = "120",
    seed: Annotated[int, typer.Option(help="Seed of the world, driver and noise.")] = 0,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Output .mcap file.")] = None,
    all_dir: Annotated[
        Path | None, typer.Option("--all", help="Write all six environments to DIR/<env>.mcap.")
    ] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace existing outputs.")] = False,
    workers: Annotated[int, typer.Option(min=0, help="Render processes (0: up to 2; on Ray, "
                                         "per task, 0: 1).")] = 0,
    executor: Annotated[str, typer.Option(
        "--executor", help="With --all: local (one environment after the other) or ray (one "
        "task per environment; pip install 'ctl[ray]').")] = "local",
    ray_address: RayAddressOpt = None,
    pipeline: PipelineOpt = "sim",
    set_: SetOpt = None,
) -> None:
    """Simulate a drive and write a bare MCAP bag (+ <bag>.truth.npz ground truth)."""
    from ctl_data.config import load_pipeline
    from ctl_data.errors import ConfigError
    from ctl_data.sim import (
        SimOptions,
        check_env,
        options_from_pipeline,
        parse_duration,
        record,
        record_all,
    )

    secs = parse_duration(duration)
    spec = _executor(executor, None, ray_address)
    if all_dir is None and spec.kind != "local":
        raise ConfigError(f"simulate: --executor {executor} runs --all (one task per "
                          "environment); one bag is simulated here")
    if all_dir is None:
        check_env(env)
    if all_dir is None and out is None:
        raise ConfigError("simulate: give --out FILE.mcap (or --all DIR for every environment)")
    opts, topics = options_from_pipeline(load_pipeline(pipeline, set_ or []),
                                         SimOptions(workers=workers))
    import time

    t0 = time.perf_counter()

    def done(p: Path) -> None:
        typer.echo(f"{p}: {secs:g} s simulated in {time.perf_counter() - t0:.0f} s "
                   f"(truth: {p.name}.truth.npz)")

    if out is not None and all_dir is None:
        done(record(env, out, secs, seed, overwrite, opts, topics))
    else:
        from ctl_data.locks import output_lock

        folder = all_dir or Path("bags")
        with output_lock(folder, "simulate --all"):  # one writer of the folder at a time
            record_all(folder, secs, seed, overwrite, opts, topics, done=done, executor=spec)


@data_app.command("init-pipeline")
@domain_errors
def init_pipeline_cmd(
    bag: Annotated[Path, typer.Argument(help="A bag of the robot (.mcap, rosbag2 folder, .bag).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Pipeline YAML to write (never "
                                      "overwritten), e.g. pipelines/myrobot.yaml.")],
    name: Annotated[str | None, typer.Option(help="Pipeline name (default: --out's stem).")]
    = None,
) -> None:
    """Write a first pipeline for BAG's robot: topics, frames and limits read off the bag."""
    from ctl_data.init_pipeline import init_pipeline

    d = init_pipeline(bag, out, name)
    typer.echo(f"{out}: pipeline {d.name!r} for {bag}")
    for key in ("odom", "cmd", "cloud", "image", "camera_info"):
        off = " (commented out: geometry only)" if key in ("image", "camera_info") and \
            d.topic(key) else ""
        typer.echo(f"  {key + ':':<13}{d.topic(key) or '(none)'}{off}")
    typer.echo(f"  {'frames:':<13}{d.odom_frame} -> {d.base_frame}")
    if d.notes:
        typer.echo(f"  not decided: {', '.join(n.key for n in d.notes)} (see the file's "
                   "comments)")
    typer.echo(f"next: ctl-data extract {bag} --pipeline {out}")


@data_app.command()
@domain_errors
def extract(
    bags: Annotated[list[Path], typer.Argument(help="Bags (.mcap, rosbag2 folder, ROS 1 .bag).")],
    pipeline: PipelineOpt = "sim",
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o",
                     help="Output folder (one bag), or parent of one folder per bag."),
    ] = None,
    stages: Annotated[
        str | None,
        typer.Option(help="Comma-separated: traction, elevation, visual, snapshots, contacts "
                     "(default: every stage the bag has inputs for)."),
    ] = None,
    workers: Annotated[int | None, typer.Option(min=1, help=WORKERS_HELP)] = None,
    executor: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
    set_: SetOpt = None,
    debug_mcap: Annotated[
        bool, typer.Option("--debug-mcap", help="Also write DIR/gridmaps.mcap (map layers as "
                           "nav_msgs/OccupancyGrid, labels) to open in Foxglove with the bag.")
    ] = False,
    overwrite: Annotated[
        bool, typer.Option(help="Replace another bag's extraction in the output folder.")
    ] = False,
) -> None:
    """Extract traction labels (states), gridmaps and wheel-contact samples from bags."""
    from ctl_data.config import load_pipeline
    from ctl_data.extract import bag_id, extract_many, parse_stages
    from ctl_data.extract.run import result_line

    quiet = logs.current().quiet
    spec = _executor(executor, workers, ray_address)
    cfg = load_pipeline(pipeline, set_ or [])
    chosen = parse_stages(stages)
    dest = out or (Path("extracted") / bag_id(bags[0]) if len(bags) == 1 else Path("extracted"))
    results = extract_many(bags, cfg, dest, chosen, progress=not quiet, debug_mcap=debug_mcap,
                           overwrite=overwrite, executor=spec)
    for r in results:
        typer.echo(f"{r.out_dir}: {result_line(r)}")
        for stage, why in r.skipped.items():
            typer.echo(f"  skipped {stage}: {why}")
        for key, adj in r.manifest.get("adjusted", {}).items():
            typer.echo(f"  {key} = {adj['value']}: {adj['why']}")


@data_app.command("build-dataset")
@domain_errors
def build_dataset_cmd(
    envs: Annotated[
        list[str] | None,
        typer.Argument(help="NAME=PATHS per environment: bags or extracted folders, globs, "
                       "comma-separated (e.g. d1=bags/park_*.mcap d2=bags/river.mcap)."),
    ] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset folder (datasets/NAME).")] = \
        Path("datasets/dataset"),
    pipeline: PipelineOpt = "sim",
    envs_file: Annotated[
        Path | None, typer.Option("--envs", help="YAML: environment name -> path or paths.")
    ] = None,
    work: Annotated[
        Path | None,
        typer.Option(help="Folder for extracted bags (default: <out parent>/_extracted/<NAME>)."),
    ] = None,
    workers: Annotated[int | None, typer.Option(min=1, help=WORKERS_HELP)] = None,
    executor: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing dataset.")] = False,
    set_: SetOpt = None,
) -> None:
    """Extract (cached) and split wheel-contact samples into a Hive-partitioned dataset."""
    from ctl_data.config import load_pipeline
    from ctl_data.datasets import build_dataset, load_envs_yaml, merge_envs, parse_env_args

    quiet = logs.current().quiet
    spec = _executor(executor, workers, ray_address)
    cfg = load_pipeline(pipeline, set_ or [])
    groups = [parse_env_args(envs or [])]
    if envs_file is not None:
        groups.append(load_envs_yaml(envs_file))
    card = build_dataset(out, merge_envs(*groups), cfg, work=work, overwrite=overwrite,
                         progress=not quiet, executor=spec)
    total = sum(e["samples_total"] for e in card["envs"].values())
    typer.echo(f"{out}: {len(card['envs'])} environment(s), {total} samples "
               f"(split {card['split']['split']}); card: {out / '_card.json'}")


@data_app.command("show-map")
@domain_errors
def show_map(
    out_dir: Annotated[Path, typer.Argument(help="Extraction folder (has gridmaps.parquet).")],
    stamp: Annotated[str, typer.Option("--stamp", "-t", help="Time: seconds, nanoseconds, or "
                                       "+seconds after the first snapshot.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="PNG to write.")] = Path("map.png"),
    pipeline: Annotated[
        str | None,
        typer.Option("--pipeline", "-p", help="Pipeline for the robot geometry (default: the "
                     "one stored in DIR/manifest.json)."),
    ] = None,
    set_: SetOpt = None,
) -> None:
    """Render every layer of the snapshot nearest a stamp, with the robot and its wheels."""
    from ctl_data.maps import show_map as render_map

    snap, wheels = render_map(out_dir, stamp, out, pipeline, set_ or [])
    what = "robot and wheels" if wheels else "centre only (no states.parquet pose near it)"
    typer.echo(f"{out}: snapshot at {snap.stamp / 1e9:.3f} s, centre ({snap.center_x:.2f}, "
               f"{snap.center_y:.2f}) m, {len(snap.layers)} layers, {what}")


@train_app.command("encoder")
@domain_errors
def train_encoder_cmd(
    bags: Annotated[list[Path], typer.Argument(help="Bags whose images the encoder learns from")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Encoder folder, e.g. encoders/NAME")],
    pipeline: PipelineOpt = "sim",
    method: Annotated[str, typer.Option("--method", help="ae (autoencoder) or pca")] = "ae",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing encoder")]
    = False,
    set_: SetOpt = None,
) -> None:
    """Train the frozen latent encoder (patch tokens -> p) on the images of BAGs."""
    from ctl_data.config import load_pipeline
    from ctl_data.visual.training import train_encoder

    cfg = load_pipeline(pipeline, set_ or [])
    rep = train_encoder(cfg, bags, out, method, overwrite=overwrite)  # type: ignore[arg-type]
    r, bb = rep.result, rep.metadata["backbone"]
    random = " (random init)" if bb["random_init"] else ""
    typer.echo(f"Encoder:      {rep.out} ({rep.method}, {bb['token_dim']} -> "
               f"{rep.metadata['latent_dim']})")
    typer.echo(f"Backbone:     {bb['backbone']}{random}, {bb['precision']}")
    typer.echo(f"Tokens:       {rep.n_tokens} ({r.n_train} train, {r.n_val} held out) from "
               f"{sum(b.images_used for b in rep.bags)} images of {len(rep.bags)} bag(s)")
    if r.loss_curve:
        typer.echo(f"Loss:         {r.loss_curve[0]:.4f} (first epoch) -> "
                   f"{r.loss_curve[-1]:.4f} (last)")
    typer.echo(f"Reconstruction error (held out): normalised MSE {r.mse:.4f}, "
               f"variance explained {r.variance_explained:.3f}")
    typer.echo(f"Weights sha256: {rep.metadata['weights_sha256']}")


# ---------------------------------------------------------------- ctl-train (continual trainer)

TrainSetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a train config key: train.dotted.key=value "
                 "(repeatable), e.g. train.method.tau=2.0."),
]


@train_app.command()
@domain_errors
def continual(
    data: Annotated[
        Path, typer.Option("--data", help="Dataset folder (_card.json, env=*/split=*).")
    ],
    seq: Annotated[str, typer.Option("--seq", help="Environments in order: d1..d5 or d1,d3,d5.")],
    method: Annotated[
        str | None,
        typer.Option("--method", help="A method (`ctl-train methods` lists them), a comma list, "
                     "or all (default with --from: the checkpoint's)."),
    ] = None,
    seeds: Annotated[int, typer.Option("--seeds", min=1, help="Seeds 0..N-1.")] = 10,
    budget: Annotated[str, typer.Option("--budget", help="paper, quick or benchmark.")] = "paper",
    out: Annotated[Path, typer.Option("--out", help="Parent folder of runs.")] = Path("runs"),
    run_id: Annotated[str | None, typer.Option("--run-id", help="Run folder name.")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue an interrupted run.")] = False,
    from_: Annotated[
        Path | None,
        typer.Option("--from", help="Continue from a stage checkpoint runs/ID/METHOD/seed-S/"
                     "stage-I-NAME on new data."),
    ] = None,
    workers: Annotated[int | None, typer.Option("--workers", min=1, help=WORKERS_HELP)] = None,
    executor: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
    seed_mode: Annotated[
        str,
        typer.Option("--seed-mode", help="vectorised: a method's seeds train together in one "
                     "batched model (default); per-seed: one job per seed. Same numbers."),
    ] = "vectorised",
    set_: TrainSetOpt = None,
) -> None:
    """Train T (and R) stage by stage over --seq for each method and seed; write checkpoints,
    metrics.json and report.md."""
    from ctl_data.train.config import build_train_config
    from ctl_data.train.continual import RunRequest, parse_seq, run_continual
    from ctl_data.train.registry import parse_methods

    cfg = build_train_config(budget, set_ or [])
    req = RunRequest(data_dir=data, seq=parse_seq(seq),
                     methods=parse_methods(method) if method else None,
                     seeds=list(range(seeds)), cfg=cfg, out=out, run_id=run_id, resume=resume,
                     from_ckpt=from_, workers=workers or 1, seed_mode=seed_mode,
                     executor=_executor(executor, workers, ray_address))
    run_continual(req)


@train_app.command("methods")
@domain_errors
def methods_cmd() -> None:
    """List the continual methods: extra loss term, memory kept, recall model, reference, and
    whether ``--method all`` runs it."""
    from ctl_data.train.registry import registered

    rows = [(m.name, m.label, m.term_kind, "none" if m.memory_free else "data",
             "yes" if m.uses_recall else "no", m.reference, "yes" if m.in_all else "no")
            for m in registered()]
    head = ("method", "label", "extra term", "memory", "recall", "reference", "in all")
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    for r in [head, *rows]:
        typer.echo("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())


@train_app.command()
@domain_errors
def evaluate(
    checkpoint: Annotated[Path, typer.Argument(help="Stage checkpoint folder.")],
    data: Annotated[Path, typer.Option("--data", help="Dataset folder.")],
    env: Annotated[str, typer.Option("--env", help="Environments: d1,d2 or d1..d5.")],
    split: Annotated[str, typer.Option("--split", help="train, val or test.")] = "test",
) -> None:
    """Print the ensemble NLL (stage-1 z-scored targets) per environment."""
    from ctl_data.train.continual import parse_seq
    from ctl_data.train.evaluate import evaluate_checkpoint

    for name, value in evaluate_checkpoint(checkpoint, data, parse_seq(env), split).items():
        typer.echo(f"{name}\t{value:.4f}")


@train_app.command()
@domain_errors
def predict(
    checkpoint: Annotated[Path, typer.Argument(help="Stage checkpoint folder.")],
    samples: Annotated[Path, typer.Argument(help="Parquet with the checkpoint's phi/v columns.")],
    out: Annotated[Path, typer.Option("--out", help="Output Parquet.")] = Path("pred.parquet"),
) -> None:
    """Write mu, s2_ale, s2_epi per label (label units) next to the input columns."""
    from ctl_data.train.evaluate import predict_file

    typer.echo(str(predict_file(checkpoint, samples, out)))


@train_app.command()
@domain_errors
def compare(
    run_a: Annotated[Path, typer.Argument(help="First run folder.")],
    run_b: Annotated[Path, typer.Argument(help="Second run folder.")],
) -> None:
    """Print two runs side by side: adaptation and forgetting per method."""
    from ctl_data.train.evaluate import compare_runs

    for line in compare_runs(run_a, run_b):
        typer.echo(line)


@train_app.command()
@domain_errors
def navigate(
    checkpoints: Annotated[
        list[Path] | None,
        typer.Argument(help="Stage checkpoints to drive (runs/ID/METHOD/seed-S/stage-I-NAME).")
    ] = None,
    out: Annotated[Path, typer.Option("--out", help="Output folder (nav.json, nav.md, "
                                      "figures).")] = Path("nav"),
    env: Annotated[str, typer.Option("--env", help="Simulated environment with a trail.")] = "park",
    trials: Annotated[int, typer.Option("--trials", min=1, help="Start/goal pairs (the same "
                                        "for every method).")] = 3,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the pairs and the noise.")] = 0,
    world_seed: Annotated[int, typer.Option("--world-seed", help="`simulate --seed` of the "
                                            "training bags: the same world.")] = 0,
    pipeline: Annotated[str, typer.Option("--pipeline", help="Pipeline of the simulated robot "
                                          "(file or name).")] = "sim",
    references: Annotated[bool, typer.Option("--references/--no-references",
                                             help="Also drive the oracle and constant-traction "
                                             "references.")] = True,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an earlier nav.json "
                                            "in --out.")] = False,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="Override a navigation key: nav.dotted.key=value "
                     "(repeatable), e.g. nav.cost.w_slip=5."),
    ] = None,
) -> None:
    """Drive each checkpoint in the simulator (MPPI over its online map, paper IV.F) and the
    references through the same start/goal pairs; write nav.json, nav.md and the paths."""
    from ctl_data.nav import NavRequest, build_nav_config
    from ctl_data.nav import navigate as run_navigation

    cfg = build_nav_config(set_ or [])
    path = run_navigation(NavRequest(list(checkpoints or []), out, env, trials, seed, world_seed,
                                     pipeline, references, overwrite, cfg))
    typer.echo(str(path))


def main() -> None:  # pragma: no cover - `python -m ctl_data.cli`
    data_app(prog_name="ctl-data")


if __name__ == "__main__":  # pragma: no cover
    main()
