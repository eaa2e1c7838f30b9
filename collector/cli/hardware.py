"""`localcal robot ...` and `localcal tracker ...`: operator checks of the hardware, one device at a time.

Thin typer wrappers over collector.services.hardware, imported inside each command so that `localcal --help`
does not load numpy, scipy and the drivers.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable, Mapping

import typer

from collector.cli.output import emit_json
from collector.errors import UserError

# collector.services.hardware's caps of a hand-commanded move, repeated for --help (imports nothing heavy)
MAX_SPEED_DEG_S = 30.0
MAX_ACCEL_DEG_S2 = 60.0

robot_app = typer.Typer(no_args_is_help=True, help="Check and jog a robot (fake, ur://HOST).")
tracker_app = typer.Typer(no_args_is_help=True, help="Check a tracker, measure one SMR (fake, serial:PORT).")


def register(app: typer.Typer) -> None:
    app.add_typer(robot_app, name="robot")
    app.add_typer(tracker_app, name="tracker")


def confirm_real_robot(yes: bool, question: str) -> Callable[[str], bool]:
    """The confirmation of a move of a non-loopback robot: --yes, or 'y' typed on a terminal.

    A piped or redirected answer is no confirmation (`echo y | localcal robot move ...` is refused), and
    declining ('n' or end of input) is exit 1 (typer.Abort), like every declined prompt.
    """
    def confirm(host: str) -> bool:
        if yes:
            return True
        if not sys.stdin.isatty():
            raise UserError(f"refusing to move the real robot at {host}: stdin is not a terminal, so only "
                            "--yes confirms (a piped answer is not a confirmation)")
        if not typer.confirm(question.format(host=host)):
            raise typer.Abort()
        return True

    return confirm


# ---- commands -----------------------------------------------------------------------------------------
def _show(report: Mapping[str, object], as_json: bool, lines: Iterable[str]) -> None:
    """A command's result: the report as one JSON object (--json), else its lines of text."""
    if as_json:
        emit_json(report)
    else:
        typer.echo("\n".join(lines))


def _table(rows: Iterable[tuple[str, object]]) -> list[str]:
    """'label value' lines, the values aligned one column after the longest label."""
    rows = list(rows)
    width = max(len(label) for label, _ in rows) + 1
    return [f"{label:<{width}}{value}" for label, value in rows]


def _deg(values: Iterable[float] | None) -> str:
    return "-" if values is None else ", ".join(f"{v:.3f}" for v in values)


@robot_app.command("status")
def robot_status_cmd(
    url: str = typer.Argument(..., help="fake | ur://HOST"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
) -> None:
    """Connection, controller mode, safety state and joint angles (deg)."""
    from collector.services.hardware import robot_status

    d = robot_status(url)
    _show(d, as_json, _table([("robot", url), ("connected", d["connected"]),
                              ("mode", f"{d['mode']}{' (moving)' if d['moving'] else ''}"),
                              ("safety", d["safety"]), ("joints_deg", _deg(d["joints_deg"]))]))


@robot_app.command("move")
def robot_move_cmd(
    url: str = typer.Argument(..., help="fake | ur://HOST"),
    joints: str = typer.Option(..., "--joints", help="target joints in degrees: 'a,b,c,d,e,f'"),
    speed_deg_s: float = typer.Option(10.0, "--speed-deg-s", help=f"joint speed (cap {MAX_SPEED_DEG_S:g})"),
    accel_deg_s2: float = typer.Option(20.0, "--accel-deg-s2", help=f"accel (cap {MAX_ACCEL_DEG_S2:g})"),
    model: str | None = typer.Option(
        None, "--model", help="robot model (ur10, ur5e, ... or URDF) whose joint limits apply; "
        "default: the fake cell's model, +-360 deg for a UR"),
    yes: bool = typer.Option(False, "--yes", help="do not ask before moving a real (non-loopback) robot"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
) -> None:
    """One guarded joint move (limits, speed and acceleration checked before it is sent)."""
    from collector.services.hardware import MoveInterrupted, robot_move

    question = f"Move the REAL robot at {{host}} to [{joints}] deg? Keep the e-stop near"
    confirm = confirm_real_robot(yes, question)
    try:
        d = robot_move(url, joints, speed_deg_s, accel_deg_s2, model, confirm)
    except MoveInterrupted as stop:  # Ctrl-C, SIGTERM, SIGHUP: says whether the arm was read back at rest
        typer.echo(f"localcal: error: {stop}", err=True)
        # SystemExit, not typer.Exit: the CLI answers exit code 130 with "everything measured so far is
        # kept", which a move that measures nothing must not say
        raise SystemExit(stop.exit_code) from None
    tol = ""
    if "arrive_tol_deg" in d:  # what "moved" was checked against
        tol = f" (every joint within {d['arrive_tol_deg']:.3g} deg of the target)"
    lines = [f"limits {d['limits']}", f"moved {url} to joints_deg {_deg(d['joints_deg'])}{tol}"]
    if "controller" in d:
        lines.append(f"controller {d['controller']}")
    _show(d, as_json, lines)


@tracker_app.command("status")
def tracker_status_cmd(
    url: str = typer.Argument(..., help="fake | serial:PORT_OR_URL | fake-serial | tpi://HOST"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
) -> None:
    """Connection, state, identity and temperature of the tracker."""
    from collector.services.hardware import tracker_status

    d = tracker_status(url)
    temp = "-" if d["temperature_c"] is None else f"{d['temperature_c']:.2f}"
    _show(d, as_json, _table([("tracker", url), ("connected", d["connected"]), ("state", d["state"]),
                              ("identity", d["identity"]), ("temperature_c", temp)]))


@tracker_app.command("measure")
def tracker_measure_cmd(
    url: str = typer.Argument(..., help="fake | serial:PORT_OR_URL | fake-serial | tpi://HOST"),
    holder: int = typer.Option(..., "--holder", help="SMR holder 1, 2 or 3"),
    samples: int = typer.Option(50, "--samples", help="samples to average"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
) -> None:
    """Average N samples of the SMR in one holder: point (mm), per-axis std (mm), state."""
    from collector.services.hardware import tracker_measure

    d = tracker_measure(url, holder, samples)
    _show(d, as_json, [
        f"holder {d['holder']}  state {d['state']}  n_samples {d['n_samples']}",
        f"x_mm {d['x_mm']:.4f}  y_mm {d['y_mm']:.4f}  z_mm {d['z_mm']:.4f}",
        f"std_mm {d['std_x_mm']:.4f} {d['std_y_mm']:.4f} {d['std_z_mm']:.4f}",
    ])
