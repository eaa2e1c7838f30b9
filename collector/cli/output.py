"""What every command prints besides its tables: the --json document on stdout, warnings on stderr."""

from __future__ import annotations

from collections.abc import Iterable

import typer


def emit_json(obj: object) -> None:
    """The result as JSON on stdout (collector.services.offline.to_json: numpy arrays and floats as plain
    JSON), nothing else: scripts parse it."""
    from collector.services.offline import to_json  # imported here: `localcal --help` stays fast

    typer.echo(to_json(obj))


def warn(warnings: Iterable[str]) -> None:
    """Each warning as one `localcal: warning: ...` line on stderr."""
    for w in warnings:
        typer.echo(f"localcal: warning: {w}", err=True)
