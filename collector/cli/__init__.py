"""The `localcal` command line: one root app, sub-apps per noun, each command a thin wrapper.

Every known failure (a LocalcalError: bad input, degenerate data, device fault; or an OSError) ends as one
line on stderr and exit 2; anything else is a bug: its traceback and one line asking for a report, exit 1
(set LOCALCAL_DEBUG=1 to see the traceback of any error).
"""

from __future__ import annotations

import errno
import functools
import os
import sys
import traceback
import warnings
from typing import NoReturn

import typer

from collector.errors import LocalcalError, one_line

app = typer.Typer(
    name="localcal",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    help="Local hand-eye calibrations for accurate robot positioning with a laser tracker.",
)


@functools.cache
def _register() -> None:
    # Each module adds its commands; imported here so `localcal --help` lists them all. Once only: main()
    # runs many times in one process under the tests, and typer would keep every duplicate.
    from collector.cli import campaign as cli_campaign
    from collector.cli import demo as cli_demo
    from collector.cli import hardware as cli_hardware
    from collector.cli import offline as cli_offline
    from collector.cli import plan as cli_plan
    from collector.cli import report as cli_report
    from collector.cli import sim as cli_sim
    from collector.cli import validate as cli_validate

    for module in (cli_plan, cli_campaign, cli_offline, cli_report, cli_validate, cli_demo, cli_hardware,
                   cli_sim):
        module.register(app)


def _known_errors() -> tuple[type[BaseException], ...]:
    # OSError: unreadable/unwritable paths (permission, directory, disk full) are the user's to fix.
    return (LocalcalError, OSError)


def _is_known(exc: BaseException) -> bool:
    """A failure the user can act on (one line, exit 2), not a bug."""
    return isinstance(exc, _known_errors())


BUG_LINE = "this is a bug in localcal; please report it with the command line on the project's issue tracker"


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point: every known failure, usage errors included, is one line and exit 2;
    Ctrl-C is one line and exit 130; a result that cannot reach stdout (closed, broken pipe) is exit 2."""
    if sys.stdout is None:  # started with stdout closed (`>&-`): the result would be lost without a word
        _fail("stdout is closed: the result cannot be printed; redirect it to a file (or /dev/null)")
    with warnings.catch_warnings():
        if not os.environ.get("LOCALCAL_DEBUG"):  # numpy/scipy RuntimeWarnings are no message for the user
            warnings.simplefilter("ignore")
        code = _run(argv)
    try:
        sys.stdout.flush()
    except (OSError, ValueError) as exc:
        _stdout_lost(exc)
    sys.exit(code)


def _run(argv: list[str] | None) -> int:
    """The app under one-line error handling; the exit code."""
    # typer vendors click as typer._click; its usage errors would otherwise print a multi-line panel.
    from typer._click import exceptions as click_errors

    _register()
    try:
        code = app(args=argv, standalone_mode=False)
    except click_errors.NoArgsIsHelpError:  # typer has printed the help already
        return 2
    except click_errors.UsageError as exc:
        hint = f" (see `{exc.ctx.command_path} --help`)" if exc.ctx is not None else ""
        _fail(f"{one_line(exc.format_message())}{hint}")
    except KeyboardInterrupt:  # outside typer's own handling (see below)
        code = INTERRUPTED
    except typer.Abort:  # a confirmation answered no, or end of input at a prompt
        typer.echo("localcal: aborted", err=True)
        return 1
    except SystemExit as exc:
        # typer turns a broken pipe on stdout into a bare sys.exit(1) with nothing said
        if isinstance(exc.__context__, OSError) and exc.__context__.errno == errno.EPIPE:
            _stdout_lost(exc.__context__)
        raise
    except OSError as exc:
        if exc.errno in (errno.EPIPE, errno.EBADF) and not _stdout_ok():
            _stdout_lost(exc)
        _known_error(exc)
    except Exception as exc:
        if not _is_known(exc):
            return _bug(exc)
        _known_error(exc)
    if code == INTERRUPTED:  # typer (standalone_mode=False) turns KeyboardInterrupt into exit code 130
        typer.echo("localcal: interrupted", err=True)  # `run` itself says what is on disk and how to go on
    return code if isinstance(code, int) else 0


INTERRUPTED = 130  # 128 + SIGINT, the shell's code for Ctrl-C; no command returns it otherwise


def _known_error(exc: BaseException) -> None:
    if os.environ.get("LOCALCAL_DEBUG") or not _is_known(exc):
        raise exc
    _fail(one_line(exc))


def _bug(exc: BaseException) -> int:
    """Not a failure we know: the traceback (for the report) and one line saying it is ours; exit 1."""
    if os.environ.get("LOCALCAL_DEBUG"):
        raise exc
    traceback.print_exception(exc, file=sys.stderr)
    typer.echo(f"localcal: {BUG_LINE}", err=True)
    return 1


def _fail(message: str) -> NoReturn:
    typer.echo(f"localcal: error: {message}", err=True)
    sys.exit(2)


def _stdout_ok() -> bool:
    try:
        sys.stdout.flush()
        return True
    except (OSError, ValueError, AttributeError):
        return False


def _stdout_lost(exc: BaseException) -> NoReturn:
    """stdout went away under us: say so on stderr, exit non-zero, and keep Python's final flush quiet."""
    try:
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - replaces the dead stream for the interpreter's exit
    except OSError:
        pass
    _fail(f"stdout is closed or a broken pipe ({one_line(exc)}): the output was lost")
