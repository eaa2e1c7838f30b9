"""`localcal demo`: plan → run → build → eval → corrected job moves on the campaign engine, then real data."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def demo(
    out: Annotated[Path, typer.Option(
        "--out", "-o", help="folder for session/, campaign.csv and table.json (overwritten)"
    )] = Path("sessions/demo"),
    targets: Annotated[int, typer.Option(min=1, help="number of targets (17 poses each)")] = 50,
    seed: Annotated[int, typer.Option(help="seed of the target choice")] = 7,
    samples: Annotated[int, typer.Option(min=1, help="tracker samples averaged per SMR")] = 10,
    robot: Annotated[str | None, typer.Option(
        help="robot URL (with --tracker): devices already running, e.g. ur://127.0.0.N of `sim cell`"
    )] = None,
    tracker: Annotated[str | None, typer.Option(
        help="tracker URL, e.g. serial:/dev/pts/N; or tpi alone: the started `sim cell` serves the emScon "
        "TPI emulator and the demo measures through the tpi:// client")] = None,
    cell: Annotated[Path | None, typer.Option(
        help="cell TOML (the one `localcal sim` was started with)")] = None,
    in_process: Annotated[bool, typer.Option("--in-process", help="in-process fakes, instant motion "
                                             "(no simulator processes)")] = False,
    time_scale: Annotated[float, typer.Option(min=0.001, max=1.0, help="wall seconds per simulated second "
                                              "of the started simulator")] = 0.005,
) -> None:
    """The whole job: plan, run (through `localcal sim cell` by default), build, eval, corrected moves."""
    from collector.cli.output import readable_console
    from collector.services.demo import run_demo

    sim_tracker = "tpi" if tracker == "tpi" else "serial"
    run_demo(out, n_targets=targets, seed=seed, n_samples=samples, robot_url=robot,
             tracker_url=None if tracker == "tpi" else tracker, cell_config=cell, in_process=in_process,
             time_scale=time_scale, sim_tracker=sim_tracker, console=readable_console())


def register(app: typer.Typer) -> None:
    """Add `demo` to the root app."""
    app.command("demo")(demo)
