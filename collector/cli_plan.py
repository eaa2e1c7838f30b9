"""`localcal plan | teach`: campaign planning (collector.campaign, calib.plan)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add this module's commands to the root app."""
