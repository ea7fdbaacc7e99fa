"""What every ``evvo`` command shares: the app, the common options, error handling.

Exit codes: 0 success; 1 runtime failure or internal error; 2 bad input (file, HDF5 path, config
key). Errors print one line on stderr; ``--debug`` adds the traceback.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import select
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from evvo.errors import EvvoError

log = logging.getLogger("evvo")

app = typer.Typer(
    name="evvo",
    help=(
        "Stereo visual odometry for an event camera beside a frame camera.\n\n"
        "Exit codes: 0 ok, 1 runtime failure, 2 bad input (file, HDF5 path or config key)."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

_state = {"debug": False}

F = TypeVar("F", bound=Callable[..., Any])

SequenceOpt = Annotated[
    str,
    typer.Option(
        "--sequence",
        "-s",
        help="m3ed/<name> (under --data-root, $EVVO_DATA_ROOT or ./data) or a path to *_data.h5",
    ),
]
DataRootOpt = Annotated[
    Path | None,
    typer.Option(
        "--data-root", help="folder holding M3ED sequences (default $EVVO_DATA_ROOT, ./data)"
    ),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="print machine-readable JSON")]
ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="YAML config file")]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="override a config value: section.key=value (repeatable)"),
]
NearObjectsOpt = Annotated[
    int,
    typer.Option(
        "--near-objects",
        min=0,
        help="also N small objects centred 1-2.2 m ahead in each simulated sequence (large "
        "disparities)",
    ),
]


def _fail(err: BaseException, code: int) -> None:
    if _state["debug"]:
        log.exception("traceback")
    message = str(err).splitlines()[0] if str(err) else type(err).__name__
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def handle_errors(func: F) -> F:
    """Turn evvo's errors into one line and its exit code; unknown errors exit 1."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except EvvoError as err:
            _fail(err, err.exit_code)
        except KeyboardInterrupt:
            typer.echo("interrupted", err=True)
            raise typer.Exit(130) from None
        except (typer.Exit, typer.Abort):
            raise
        except BrokenPipeError as err:
            if not _stdout_closed():
                _fail(RuntimeError(f"internal error: BrokenPipeError: {err}"), 1)
            raise typer.Exit(141) from None  # as for SIGPIPE
        except Exception as err:
            _fail(RuntimeError(f"internal error: {type(err).__name__}: {err}"), 1)

    return wrapper  # type: ignore[return-value]


def _stdout_closed() -> bool:
    """Whether stdout's reader went away (`evvo ... | head`: the pipe reports an error when
    polled); then stdout goes to /dev/null, so the interpreter's own flush at exit does not
    fail again. A broken pipe elsewhere (a worker's) leaves stdout open: False."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):  # not a real file (a notebook, a test runner)
        return False
    if hasattr(select, "poll"):
        poller = select.poll()
        poller.register(fd, select.POLLOUT)
        if not any(event & (select.POLLERR | select.POLLHUP) for _, event in poller.poll(0)):
            return False
    os.dup2(os.open(os.devnull, os.O_WRONLY), fd)
    return True


def show_progress(json_out: bool) -> bool:
    """Whether long work shows a progress bar: on a terminal (stdout), never with ``--json``
    (the bar itself draws on stderr, so it never mixes with printed results)."""
    return not json_out and sys.stdout.isatty()


def print_json(data: Any) -> None:
    typer.echo(json.dumps(data, indent=2, default=str))


def result_printer(json_out: bool, as_text: Callable[[dict], None]) -> Callable[[dict], None]:
    """What shows a command's result: as JSON with ``--json``, else ``as_text``. The evaluation
    commands call it before they write ``--out``, so a failing write loses no figure."""

    def show(result: dict) -> None:
        if json_out:
            print_json(result)
        else:
            as_text(result)

    return show


@app.callback()
def _main(
    debug: Annotated[bool, typer.Option("--debug", help="show tracebacks and debug logs")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="info-level logs")] = False,
) -> None:
    _state["debug"] = debug
    level = logging.DEBUG if debug else logging.INFO if verbose else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", force=True)


TracksOpt = Annotated[
    str | None, typer.Option("--tracks", help="hybrid | klt | events | gt (default: config)")
]
DisparityOpt = Annotated[
    str | None, typer.Option("--disparity", help="learned | classical | gt (default: config)")
]
T0Opt = Annotated[float | None, typer.Option("--t0", help="first processed time, s from the start")]
T1Opt = Annotated[float | None, typer.Option("--t1", help="last processed time, s from the start")]


def run_config(
    config_file: Path | None,
    overrides: list[str],
    tracks: str | None = None,
    disparity: str | None = None,
    t0: float | None = None,
    t1: float | None = None,
):
    """The config of ``evvo run``: file, then --set, then the dedicated options."""
    from evvo.config import load_config

    extra = list(overrides)
    for key, value in (
        ("tracker.mode", tracks),
        ("disparity.method", disparity),
        ("data.t0_s", t0),
        ("data.t1_s", t1),
    ):
        if value is not None:
            extra.append(f"{key}={float(value) if key.startswith('data.') else value}")
    return load_config(config_file, extra)
