"""`localcal report | simulate | study`: figures, the Sect. 4.3 simulation, domain studies."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add this module's commands to the root app."""
