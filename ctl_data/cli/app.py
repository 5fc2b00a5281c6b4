"""What every command of ``ctl-data`` and ``ctl-train`` shares: the app class that gives each
command ``-v``/``-q``, the option types, and the one place that turns errors into a line.

Thin by design: each command parses its options, calls one library function, and maps domain
errors (:class:`ctl_data.errors.CtlError`) to a single ``error: ...`` line and exit code 1.
Results go to stdout, progress records to stderr (the one log handler of :mod:`ctl_data.logs`).
"""

from __future__ import annotations

import functools
import gc
import inspect
import logging
import platform
import typing
from collections.abc import Callable
from typing import Annotated, Any, NoReturn, TypeVar

import click
import typer

from ctl_data import __version__, logs
from ctl_data.atomic import no_space
from ctl_data.errors import CtlError
from ctl_data.workers import Terminated, terminate_on_signals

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


class CtlApp(typer.Typer):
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


def executor_spec(kind: str, workers: int | None, address: str | None) -> Any:
    from ctl_data.executor import ExecutorSpec

    return ExecutorSpec(kind, workers, address)


def domain_errors(fn: F) -> F:
    """Turn a CtlError (and Ctrl-C) into one line on stderr and a non-zero exit.

    The last guard: any other exception (a bug, or an input no check foresaw) is one line too,
    naming its type, with a hint to rerun with -v, which prints the traceback after it."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            with terminate_on_signals():  # SIGTERM/SIGHUP unwind: workers ended, temps removed
                return fn(*args, **kwargs)
        except CtlError as err:
            for line in getattr(err, "table", []):  # JobsFailed: the per-job table first
                typer.echo(line)
            typer.echo(f"error: {_one_line(err)}", err=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            typer.echo("interrupted: finished outputs are kept; rerun to complete", err=True)
            raise typer.Exit(130) from None
        except Terminated as err:
            typer.echo(f"{err}: finished outputs are kept; rerun to complete", err=True)
            raise typer.Exit(128 + err.signum) from None
        except (typer.Exit, typer.Abort, click.exceptions.Exit, click.exceptions.Abort,
                click.ClickException):
            raise  # typer's and click's own exits and usage errors
        except OSError as err:
            if not no_space(err):
                _unexpected(err)
            where = f"{err.filename}: " if getattr(err, "filename", None) else ""
            typer.echo(f"error: {where}no space left on the device (free some, or write "
                       "elsewhere)", err=True)
            raise typer.Exit(1) from None
        except Exception as err:
            _unexpected(err)

    return wrapper  # type: ignore[return-value]


def _unexpected(err: BaseException) -> NoReturn:
    """The last guard's line: the error's type and message, a hint to rerun with -v."""
    import traceback

    verbose = logs.current().verbose > 0
    hint = "traceback below" if verbose else "rerun with -v for the traceback"
    typer.echo(f"error: unexpected {type(err).__name__}: {_one_line(err)} (a bug in "
               f"ctl, please report it; {hint})", err=True)
    if verbose:
        typer.echo("".join(traceback.format_exception(err)).rstrip(), err=True)
    raise typer.Exit(1) from None


def _one_line(err: BaseException) -> str:
    """An exception's message on one line (an error line never spans several)."""
    text = " ".join(line.strip() for line in str(err).splitlines() if line.strip())
    return text or type(err).__name__


def make_app(name: str, summary: str) -> CtlApp:
    """The app ``name`` (``ctl-data``, ``ctl-train``): its ``-v``/``-q`` before the command set
    the log handler, and with no command it prints its help."""
    app = CtlApp(name=name, help=summary, no_args_is_help=True, pretty_exceptions_enable=False,
                 add_completion=False)

    @app.callback(help=summary)
    def _main(verbose: VerboseOpt = 0, quiet: QuietOpt = False) -> None:
        logs.configure(logs.Verbosity(verbose, quiet))

    return app
