"""The `localcal` command line: one root app, sub-apps per noun, each command a thin wrapper.

Every known failure (bad file, degenerate data, device fault) ends as one line on stderr and a
non-zero exit code; tracebacks are for bugs only (set LOCALCAL_DEBUG=1 to see them for any error).
"""

from __future__ import annotations

import functools
import os
import sys

import typer

from collector.errors import UserError, one_line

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
    from collector import cli_campaign, cli_demo, cli_hardware, cli_offline, cli_plan, cli_report, cli_sim

    for module in (cli_plan, cli_campaign, cli_offline, cli_report, cli_demo, cli_hardware, cli_sim):
        module.register(app)


def _known_errors() -> tuple[type[BaseException], ...]:
    from calib.kinematics import KinematicsError
    from drivers.base import DriverError

    # OSError: unreadable/unwritable paths (permission, directory, disk full) are the user's to fix.
    return (UserError, DriverError, KinematicsError, OSError, ValueError)


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point: every known failure, usage errors included, is one line and exit 2."""
    # typer vendors click as typer._click; its usage errors would otherwise print a multi-line panel.
    from typer._click import exceptions as click_errors

    _register()
    try:
        code = app(args=argv, standalone_mode=False)
    except click_errors.NoArgsIsHelpError:  # typer has printed the help already
        sys.exit(2)
    except click_errors.UsageError as exc:
        hint = f" (see `{exc.ctx.command_path} --help`)" if exc.ctx is not None else ""
        typer.echo(f"localcal: error: {one_line(exc.format_message())}{hint}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.echo("localcal: interrupted; everything measured so far is kept", err=True)
        sys.exit(130)
    except typer.Abort:  # a confirmation answered no, or end of input at a prompt
        typer.echo("localcal: aborted", err=True)
        sys.exit(1)
    except Exception as exc:
        if os.environ.get("LOCALCAL_DEBUG") or not isinstance(exc, _known_errors()):
            raise
        typer.echo(f"localcal: error: {one_line(exc)}", err=True)
        sys.exit(2)
    sys.exit(code if isinstance(code, int) else 0)
