"""`localcal sim ...`: serve the simulated cell's devices on real transports until killed.

  sim tracker  the tracker emulator on a pseudo-terminal (first stdout line: its /dev/pts/N)
  sim ur       the loopback UR controller on 127.0.0.N (ur-rtde talks to it unmodified)
  sim cell     both on one Cell in one process (prints the two URLs to open); --tracker tpi serves the
               TPI emulator in place of the serial tracker
  sim tpi      a Leica emScon TPI server emulator on 127.0.0.N:700 (the `tpi://` tracker)

Two processes share one arm through --state FILE (the Cell's memory-mapped dynamic state).
"""

from __future__ import annotations

import signal
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import typer

from collector.errors import UserError

if TYPE_CHECKING:
    from drivers.sim.cell import Cell
    from drivers.sim.tracker_emulator import FaultPlan

sim_app = typer.Typer(no_args_is_help=True, help="Serve simulated devices: tracker on a pty, UR on loopback.")

CELL_OPT = typer.Option(None, "--cell", help="cell config TOML (default: the shipped cell)")
STATE_OPT = typer.Option(None, "--state", help="shared state file: the same arm in another process")
FAULT_OPT = typer.Option(None, "--fault", help="KEY=VALUE fault setting (repeatable)")
TPI_FAULTS_OPT = typer.Option(None, "--faults", help="KIND@N (the N-th measurement, from 0) or split: beam, "
                              "error, stall, drop, garbage, split (repeatable or comma-separated)")


def register(app: typer.Typer) -> None:
    app.add_typer(sim_app, name="sim")


def build_cell(cell: Path | None, state: Path | None) -> Cell:
    from drivers.sim.cell import Cell, CellConfig

    return Cell(CellConfig.load(cell), shared_state=state)


def parse_faults(items: list[str]) -> FaultPlan | None:
    """--fault KEY=VALUE items into a FaultPlan: seed=3, p_drop=0.01, latency_s=0.2, babble_bytes_s=960,
    at_command=N:KIND, at_line=N:KIND (repeatable)."""
    from drivers.sim.tracker_emulator import FaultPlan

    if not items:
        return None
    fields = {"seed": int, **{n: float for n in FaultPlan.__dataclass_fields__ if n.startswith("p_")},
              "latency_s": float, "babble_bytes_s": float}
    kwargs: dict[str, Any] = {"at_line": {}, "at_command": {}}  # FaultPlan's fields, of mixed types
    for item in items:
        key, eq, value = item.partition("=")
        try:
            if not eq:
                raise ValueError
            if key in ("at_line", "at_command"):
                n, _, kind = value.partition(":")
                kwargs[key][int(n)] = kind
            elif key in fields:
                kwargs[key] = fields[key](value)
            else:
                raise KeyError
        except KeyError:
            known = ", ".join([*fields, "at_line", "at_command"])
            raise UserError(f"--fault {item}: unknown fault setting '{key}' (known: {known})") from None
        except ValueError:
            msg = f"--fault {item}: use KEY=VALUE, e.g. p_drop=0.01 or at_command=5:disconnect"
            raise UserError(msg) from None
    return FaultPlan(**kwargs)


def check_host(host: str) -> str:
    """The controller's own check (IPv4 in 127.0.0.0/8), before any cell is built."""
    from drivers.sim.ur_controller import check_loopback

    try:
        return check_loopback(host)
    except ValueError as exc:
        raise UserError(str(exc)) from None


def _interrupt(*_: object) -> None:
    raise KeyboardInterrupt  # leave serve_forever() cleanly; closing its fds under select() would crash it


class _Server(Protocol):
    """What a simulator's server offers here (the tracker's PtyServer, the TPI emulator's server)."""

    def serve_forever(self) -> None: ...
    def close(self) -> None: ...


def _serve_until_killed(server: _Server) -> None:
    """Run server.serve_forever() in this thread; SIGTERM/SIGINT end it and close the server."""
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()


@sim_app.command("tracker")
def sim_tracker(
    cell: Path = CELL_OPT,
    state: Path = STATE_OPT,
    baud: int = typer.Option(115200, "--baud", help="nominal baud rate of the pty"),
    fault: list[str] | None = FAULT_OPT,
    byte_time: bool = typer.Option(False, "--byte-time", help="pace replies at 10 bits per byte of --baud"),
    warmup_s: float = typer.Option(0.0, "--warmup-s", help="answer BUSY for this long after start"),
) -> None:
    """Serve the tracker emulator on a pseudo-terminal; prints its path first, serves until killed."""
    from drivers.sim.tracker_emulator import serve_pty

    faults = parse_faults(fault or [])
    server = serve_pty(build_cell(cell, state), faults=faults, baud=baud, byte_time=byte_time,
                       warmup_s=warmup_s)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupt)  # before the path is printed: killable from then on
    typer.echo(server.path)
    _serve_until_killed(server)


@sim_app.command("ur")
def sim_ur(
    host: str = typer.Option(..., "--host", help="loopback address to bind, 127.0.0.N"),
    cell: Path = CELL_OPT,
    state: Path = STATE_OPT,
    version: str = typer.Option("5.11.0", "--version", help="reported UR software version (5.11.0 | 10.7.0)"),
    verbose: bool = typer.Option(False, "--verbose", help="log protocol events on stderr"),
) -> None:
    """Serve the loopback UR controller on HOST until killed (prints a ready line).

    SIGUSR1 = protective stop, SIGUSR2 = drop every connection, SIGTERM = exit."""
    import logging

    from drivers.sim import ur_controller

    level = logging.INFO if verbose else logging.WARNING
    logging.basicConfig(level=level, format="ur_controller: %(message)s")
    check_host(host)
    ur_controller.parse_version(version)  # before the cell is built
    ur_controller.serve(host, build_cell(cell, state), version)


@sim_app.command("cell")
def sim_cell(
    host: str = typer.Option(..., "--host", help="loopback address for the UR controller, 127.0.0.N"),
    cell: Path = CELL_OPT,
    version: str = typer.Option("5.11.0", "--version", help="reported UR software version"),
    baud: int = typer.Option(115200, "--baud", help="nominal baud rate of the tracker pty"),
    tracker: str = typer.Option("serial", "--tracker", help="serial: the serial tracker on a pty | tpi: "
                                "the emScon TPI emulator on HOST:--tpi-port (3D SMRs and a 6DoF probe)"),
    tpi_port: int = typer.Option(700, "--tpi-port", min=1, max=65535, help="TCP port of --tracker tpi"),
) -> None:
    """Both devices on one Cell: prints `tracker serial:/dev/pts/N` (or `tracker tpi://HOST:PORT`),
    `robot ur://HOST`, serves till killed."""
    from drivers.sim import tpi_emulator, ur_controller
    from drivers.sim.tracker_emulator import PtyServer, serve_pty

    if tracker not in ("serial", "tpi"):
        raise UserError(f"--tracker {tracker}: serial or tpi")
    check_host(host)
    the_cell = build_cell(cell, None)
    if tracker == "tpi":
        try:
            emulator = tpi_emulator.TpiEmulator(the_cell)
            tpi = tpi_emulator.TpiServer(emulator, host, tpi_port).start()
        except OSError as exc:
            raise UserError(f"--host {host} --tpi-port {tpi_port}: cannot listen there: "
                            f"{exc.strerror or exc}") from None
        server: tpi_emulator.TpiServer | PtyServer = tpi
        url = tpi.url
    else:
        pty = serve_pty(the_cell, baud=baud).start()
        server, url = pty, f"serial:{pty.path}"
    try:
        typer.echo(f"tracker {url}")
        typer.echo(f"robot ur://{host}")
        ur_controller.serve(host, the_cell, version)
    finally:
        server.close()


@sim_app.command("tpi")
def sim_tpi(
    host: str = typer.Option(..., "--host", help="loopback address to bind, 127.0.0.N"),
    port: int = typer.Option(700, "--port", min=1, max=65535, help="TCP port (emScon's is 700)"),
    cell: Path = CELL_OPT,
    state: Path = STATE_OPT,
    faults: list[str] | None = TPI_FAULTS_OPT,
    init_s: float = typer.Option(0.2, "--init-s", min=0.0, help="how long Initialize takes"),
) -> None:
    """Serve an emScon TPI emulator on HOST:PORT until killed (prints a ready line); one client at a time."""
    from drivers.sim import tpi_emulator

    try:
        tpi_emulator.check_loopback(host)
        plan = tpi_emulator.parse_faults(faults or [])
    except ValueError as exc:
        raise UserError(str(exc)) from None
    emulator = tpi_emulator.TpiEmulator(build_cell(cell, state), plan, init_s=init_s)
    try:
        server = tpi_emulator.TpiServer(emulator, host, port)
    except OSError as exc:
        raise UserError(f"--host {host} --port {port}: cannot listen there: {exc.strerror or exc}") from None
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupt)
    typer.echo(f"tpi_emulator: ready on {server.url}")
    _serve_until_killed(server)
