"""`localcal robot ...` and `localcal tracker ...`: operator checks of the hardware, one device at a time.

Each command is a thin wrapper over a plain function returning a dict (tests call those directly).
Device faults surface as DriverError / UserError; collector/cli.py turns them into one line.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable

import numpy as np
import typer

from collector.errors import UserError
from drivers.registry import open_robot, open_tracker

# Caps of a hand-commanded move: slow enough to hit the e-stop in time.
MAX_SPEED_DEG_S = 30.0
MAX_ACCEL_DEG_S2 = 60.0

robot_app = typer.Typer(no_args_is_help=True, help="Check and jog a robot (fake, ur://HOST).")
tracker_app = typer.Typer(no_args_is_help=True, help="Check a tracker, measure one SMR (fake, serial:PORT).")


def register(app: typer.Typer) -> None:
    app.add_typer(robot_app, name="robot")
    app.add_typer(tracker_app, name="tracker")


# ---- plain functions ----------------------------------------------------------------------------------
def parse_joints_deg(text: str, n_joints: int | None = None) -> np.ndarray:
    """'a,b,c,d,e,f' in degrees -> radians; UserError naming the bad value."""
    parts = [p.strip() for p in text.split(",")]
    values = []
    for i, p in enumerate(parts, start=1):
        try:
            v = float(p)
        except ValueError:
            msg = f"--joints: value {i} '{p}' is not a number (degrees, e.g. 0,-90,90,-90,-90,0)"
            raise UserError(msg) from None
        if not np.isfinite(v):
            raise UserError(f"--joints: value {i} '{p}' is not a finite number")
        values.append(v)
    if n_joints is not None and len(values) != n_joints:
        raise UserError(f"--joints: got {len(values)} values, the robot has {n_joints} joints")
    return np.radians(values)


def robot_status(url: str) -> dict:
    """Connection, controller mode, safety state and joints (deg). Read-only (a UR gets no control
    script, its running program is left alone), so no confirmation is asked."""
    with open_robot(url, read_only=True) as robot:
        st = robot.status()
    return {
        "url": url,
        "connected": st.connected,
        "mode": st.mode,
        "safety": str(st.safety),
        "moving": st.moving,
        "joints_deg": None if st.q_rad is None else [round(float(v), 4) for v in np.degrees(st.q_rad)],
    }


def robot_move(
    url: str,
    joints_deg: str,
    speed_deg_s: float = 10.0,
    accel_deg_s2: float = 20.0,
    model: str | None = None,
    confirm: Callable[[str], bool] | None = None,
) -> dict:
    """One guarded joint move; returns the joints read back (deg). confirm(host) is asked for a real robot.

    Joint limits: the model's (`model`, or the fake cell's), else the backend's default, which the
    result names; speed and acceleration are capped at MAX_SPEED_DEG_S / MAX_ACCEL_DEG_S2 on top.
    """
    q = parse_joints_deg(joints_deg)
    robot = open_robot(url, model=model, confirm=confirm)
    n = len(robot.limits.lower_rad)
    if len(q) != n:
        raise UserError(f"--joints: got {len(q)} values, the robot has {n} joints")
    robot.limits = dataclasses.replace(  # the hand-move caps replace the backend's default caps
        robot.limits,
        max_speed_rad_s=float(np.radians(MAX_SPEED_DEG_S)),
        max_accel_rad_s2=float(np.radians(MAX_ACCEL_DEG_S2)),
    )
    limits = (f"{getattr(robot, 'limits_source', 'backend limits')}; speed <= "
              f"{np.degrees(robot.limits.max_speed_rad_s):g} deg/s, accel <= "
              f"{np.degrees(robot.limits.max_accel_rad_s2):g} deg/s^2")
    with robot:
        q_back = robot.move_joints(q, float(np.radians(speed_deg_s)), float(np.radians(accel_deg_s2)))
    return {
        "url": url,
        "limits": limits,
        "target_deg": [round(float(v), 4) for v in np.degrees(q)],
        "joints_deg": [round(float(v), 4) for v in np.degrees(q_back)],
    }


def tracker_status(url: str) -> dict:
    with open_tracker(url) as tracker:
        st = tracker.status()
    return {
        "url": url,
        "connected": st.connected,
        "state": str(st.state),
        "identity": st.identity,
        "temperature_c": st.temperature_c,
    }


def tracker_measure(url: str, holder: int, samples: int) -> dict:
    if holder not in (1, 2, 3):
        raise UserError(f"--holder must be 1, 2 or 3, got {holder}")
    if samples < 1:
        raise UserError(f"--samples must be >= 1, got {samples}")
    with open_tracker(url) as tracker:
        m = tracker.measure(holder, samples)
    out: dict = {"url": url, "holder": m.holder, "state": str(m.state), "n_samples": m.n_samples}
    for axis, p, s in zip("xyz", m.point_mm, m.std_mm, strict=True):
        out[f"{axis}_mm"] = round(float(p), 5)
        out[f"std_{axis}_mm"] = round(float(s), 5)
    if m.faults:
        out["faults"] = list(m.faults)
    return out


# ---- commands -----------------------------------------------------------------------------------------
def _print(data: dict, as_json: bool, lines: list[str]) -> None:
    typer.echo(json.dumps(data) if as_json else "\n".join(lines))


@robot_app.command("status")
def robot_status_cmd(
    url: str = typer.Argument(..., help="fake | ur://HOST"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
) -> None:
    """Connection, controller mode, safety state and joint angles (deg)."""
    d = robot_status(url)
    joints = "-" if d["joints_deg"] is None else ", ".join(f"{v:.3f}" for v in d["joints_deg"])
    _print(d, as_json, [
        f"robot      {url}",
        f"connected  {d['connected']}",
        f"mode       {d['mode']}{' (moving)' if d['moving'] else ''}",
        f"safety     {d['safety']}",
        f"joints_deg {joints}",
    ])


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

    def confirm(host: str) -> bool:
        return yes or typer.confirm(f"Move the REAL robot at {host} to [{joints}] deg? Keep the e-stop near")

    d = robot_move(url, joints, speed_deg_s, accel_deg_s2, model, confirm)
    _print(d, as_json, [f"limits {d['limits']}",
                        f"moved {url} to joints_deg " + ", ".join(f"{v:.3f}" for v in d["joints_deg"])])


@tracker_app.command("status")
def tracker_status_cmd(
    url: str = typer.Argument(..., help="fake | serial:PORT_OR_URL | fake-serial"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
) -> None:
    """Connection, state, identity and temperature of the tracker."""
    d = tracker_status(url)
    temp = "-" if d["temperature_c"] is None else f"{d['temperature_c']:.2f}"
    _print(d, as_json, [
        f"tracker       {url}",
        f"connected     {d['connected']}",
        f"state         {d['state']}",
        f"identity      {d['identity']}",
        f"temperature_c {temp}",
    ])


@tracker_app.command("measure")
def tracker_measure_cmd(
    url: str = typer.Argument(..., help="fake | serial:PORT_OR_URL | fake-serial"),
    holder: int = typer.Option(..., "--holder", help="SMR holder 1, 2 or 3"),
    samples: int = typer.Option(50, "--samples", help="samples to average"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
) -> None:
    """Average N samples of the SMR in one holder: point (mm), per-axis std (mm), state."""
    d = tracker_measure(url, holder, samples)
    _print(d, as_json, [
        f"holder {d['holder']}  state {d['state']}  n_samples {d['n_samples']}",
        f"x_mm {d['x_mm']:.4f}  y_mm {d['y_mm']:.4f}  z_mm {d['z_mm']:.4f}",
        f"std_mm {d['std_x_mm']:.4f} {d['std_y_mm']:.4f} {d['std_z_mm']:.4f}",
    ])
