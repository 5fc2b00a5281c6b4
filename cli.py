"""Command-line entry points: ``ctl-data`` (bags -> datasets) and ``ctl-train`` (models).

Thin by design: each command parses its options, calls one library function, and maps domain
errors (:class:`ctl_data.errors.CtlError`) to a single ``error: ...`` line and exit code 1.
Tests drive ``data_app`` and ``train_app`` in-process with ``typer.testing.CliRunner``.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from ctl_data.errors import CtlError

data_app = typer.Typer(
    name="ctl-data",
    help="Robot bags -> traction labels, terrain maps, wheel-contact samples, datasets.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
train_app = typer.Typer(
    name="ctl-train",
    help="Feature encoder and continual traversability training, evaluation, reports.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

F = TypeVar("F", bound=Callable[..., Any])


@data_app.callback()
def _data_main() -> None:
    """Robot bags -> traction labels, terrain maps, wheel-contact samples, datasets."""


@train_app.callback()
def _train_main() -> None:
    """Feature encoder and continual traversability training, evaluation, reports."""

# Shared option types.
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a pipeline key: dotted.key=value (repeatable)."),
]
PipelineOpt = Annotated[
    str,
    typer.Option("--pipeline", "-p", help="Pipeline YAML, or a name in pipelines/ (sim, jackal)."),
]


def domain_errors(fn: F) -> F:
    """Turn a CtlError (and Ctrl-C) into one line on stderr and a non-zero exit."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except CtlError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            typer.echo("interrupted: finished outputs are kept; rerun to complete", err=True)
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]


def _fmt_stamp(ns: int) -> str:
    import datetime as dt

    t = dt.datetime.fromtimestamp(ns / 1e9, tz=dt.timezone.utc)
    return f"{t:%Y-%m-%d %H:%M:%S.%f}"[:-3] + f" UTC ({ns / 1e9:.3f})"


@data_app.command()
@domain_errors
def info(bag: Annotated[Path, typer.Argument(help="Bag: .mcap file, rosbag2 folder, ROS 1 .bag")]) -> None:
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
def extract(
    bags: Annotated[list[Path], typer.Argument(help="Bags (.mcap, rosbag2 folder, ROS 1 .bag).")],
    pipeline: PipelineOpt = "sim",
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="Output folder (one bag), or parent of one folder per bag."),
    ] = None,
    stages: Annotated[
        str | None,
        typer.Option(help="Comma-separated: traction, elevation, visual, snapshots, contacts "
                     "(default: every stage the bag has inputs for)."),
    ] = None,
    workers: Annotated[int, typer.Option(min=1, help="Bags processed in parallel.")] = 1,
    set_: SetOpt = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars.")] = False,
) -> None:
    """Extract traction labels, terrain maps and wheel-contact samples from bags."""
    from ctl_data.config import load_pipeline
    from ctl_data.extract import bag_id, extract_many, parse_stages

    cfg = load_pipeline(pipeline, set_ or [])
    chosen = parse_stages(stages)
    dest = out or (Path("extracted") / bag_id(bags[0]) if len(bags) == 1 else Path("extracted"))
    results = extract_many(bags, cfg, dest, chosen, workers=workers, progress=not quiet,
                           log=None if quiet else typer.echo)
    for r in results:
        what = ", ".join(r.ran) or "nothing"
        line = f"{r.out_dir}: ran {what}"
        if r.cached:
            line += f"; up to date: {', '.join(r.cached)}"
        if not r.ran:
            line += " (same inputs and config: nothing to do)"
        typer.echo(line)
        for stage, why in r.skipped.items():
            typer.echo(f"  skipped {stage}: {why}")


def main() -> None:  # pragma: no cover - convenience for `python cli.py`
    data_app(prog_name="ctl-data")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
