"""`localcal demo`: the whole job on the simulated cell, then the offline pipeline on real data."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def demo(
    out: Annotated[Path, typer.Option(
        "--out", "-o", help="folder for campaign.csv and table.json (overwritten)")] = Path("sessions/demo"),
    targets: Annotated[int, typer.Option(min=1, help="number of targets (17 poses each)")] = 12,
    seed: Annotated[int, typer.Option(help="seed of the target choice")] = 7,
    samples: Annotated[int, typer.Option(min=1, help="tracker samples averaged per SMR")] = 20,
    robot: Annotated[str, typer.Option(help="robot URL: fake, ur://127.0.0.N (localcal sim cell)")] = "fake",
    tracker: Annotated[str, typer.Option(help="tracker URL: fake, serial:/dev/pts/N")] = "fake",
    cell: Annotated[Path | None, typer.Option(help="cell TOML that `localcal sim` was started with")] = None,
) -> None:
    """The whole job on the simulated cell (campaign, calibrations, corrected moves), then real data."""
    from collector.demo import run_demo

    run_demo(out, n_targets=targets, seed=seed, n_samples=samples, robot_url=robot, tracker_url=tracker,
             cell_config=cell)


def register(app: typer.Typer) -> None:
    """Add `demo` to the root app."""
    app.command("demo")(demo)
