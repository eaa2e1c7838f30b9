"""`localcal validate report | plan`: the ISO 9283 pose accuracy and repeatability test.

Thin typer wrappers over collector.services.validate (services imported inside the commands, so `--help`
is fast).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from collector.cli.plan import (
    AccelOpt,
    CellOpt,
    ForceOpt,
    JsonOpt,
    OutOpt,
    RobotOpt,
    SamplesOpt,
    SettleOpt,
    SpeedOpt,
    TrackerPoseOpt,
)
from collector.errors import UserError

if TYPE_CHECKING:  # numpy is imported by the commands, not by `localcal --help`
    import numpy as np

validate_app = typer.Typer(no_args_is_help=True,
                           help="ISO 9283 pose accuracy and repeatability: plan the test, report it.")


def cmd_report(
    data: Annotated[Path, typer.Argument(help="validation SESSION folder or measurement file with commanded "
                                              "poses (ipa-ur10 series D)")],
    out: Annotated[Path, typer.Option("-o", "--out", help="folder for validation.html/.json/.png (created)")],
    more: Annotated[list[Path] | None, typer.Argument(
        help="more validation sessions, side by side (e.g. nominal and corrected)")] = None,
    robot: Annotated[str | None, typer.Option(help="built-in robot model (default: the data's)")] = None,
    table: Annotated[Path | None, typer.Option(
        help="calibration table: also what it predicts at these joints")] = None,
    corrector: Annotated[str | None, typer.Option(help="the table's corrector (default: the table's own)")]
    = None,
    pdf: Annotated[bool, typer.Option("--pdf", help="also validation.pdf, printed by headless Chromium")]
    = False,
    json_out: Annotated[bool, typer.Option("--json", help="print every number as JSON, nothing else")]
    = False,
) -> None:
    """ISO 9283 AP and RP per pose (accuracy only for one cycle per pose), HTML + JSON in OUT."""
    from collector.reporting import browser, report_html
    from collector.services import offline, validate

    exe = browser.require() if pdf else None  # before the work: say at once how to get Chromium

    more = more or []
    for f in (data, *more):
        if not f.exists():
            raise FileNotFoundError(f"no such file or folder: {f}")
    if corrector is not None and table is None:
        raise UserError("--corrector applies to --table; give the table too")
    tab = offline.load_table(table) if table is not None else None
    if data.is_dir() or more:
        folders = [data, *more]
        if tab is not None:
            raise UserError("--table applies to a measurement file; a validation session names its table")
        for f in folders:
            if not f.is_dir():
                raise UserError(f"{f}: not a session folder (several DATA must all be validation sessions)")
        d = validate.session_report(folders, robot or "")
    else:
        cmd = validate.read_commanded(data)
        model = offline.resolve_model(robot, None, None, cmd.poses.meta.get("model"))
        offline.check_joints(cmd.poses, model)
        d = validate.offline_report(cmd, model, tab, corrector, table_path=str(table or ""))
    written = report_html.write_validation(d, out)
    if exe is not None:
        written.append(browser.print_pdf(written[-1], out / "validation.pdf", exe))
    if json_out:
        typer.echo(offline.to_json(d))
        return
    for n in d["notes"]:
        typer.echo(f"note: {n}", err=True)
    for b in d["blocks"]:
        s = b["summary"]
        if d["kind"] == "session":
            typer.echo(_session_line(b))
            continue
        typer.echo(f"{b['label']}: AP_P mean {s['AP_P_mean_mm']:.3f} mm, median "
                   f"{s['AP_P_median_mm']:.3f} mm, "
                   f"max {s['AP_P_max_mm']:.3f} mm over {s['n_poses']} poses "
                   f"(registration rms {b['registration']['pos_rms_mm']:.3f} mm)")
    typer.echo("wrote " + " and ".join(str(w) for w in written if w.suffix in (".html", ".pdf")))


def _session_line(b: dict) -> str:
    parts = [f"{p['pose']} AP_P {p['AP_P_mm']:.3f} mm RP_l "
             + ("—" if p["RP_l_mm"] is None else f"{p['RP_l_mm']:.3f} mm") for p in b["poses"]]
    return f"{b['label']} ({b['cycles']} cycles): " + "; ".join(parts)


def _parse(text: str | None, n: int, option: str, unit: str) -> np.ndarray | None:
    from collector.formats import numbers, vectors

    return None if text is None else vectors.parse_vector(text, n, option, unit, numbers.POS_LIMIT)


def cmd_plan(
    out: OutOpt = None,
    robot: RobotOpt = None,
    table: Annotated[Path | None, typer.Option(
        help="calibration table: its global registration places the cube, its corrector the joints")] = None,
    corrector: Annotated[str | None, typer.Option(help="the table's corrector (default: the table's own)")]
    = None,
    nominal: Annotated[bool, typer.Option(
        "--nominal", help="joints from the robot's own model and the table's global registration")] = False,
    cube: Annotated[str | None, typer.Option(
        help="auto: the largest cube (1000..100 mm) about the centre whose poses pass every check")] = None,
    cube_centre: Annotated[str | None, typer.Option(
        help="cube centre 'x,y,z' (mm, robot base) [default: the measured target nearest the middle of all]")]
    = None,
    cube_size_mm: Annotated[float | None, typer.Option(help="cube edge (mm)")] = None,
    plane: Annotated[str, typer.Option(help="diagonal plane C1-C2-C7-C8 | C2-C3-C8-C5 | C3-C4-C5-C6 | "
                                            "C4-C1-C6-C7")] = "C1-C2-C7-C8",
    orientation: Annotated[str | None, typer.Option(
        help="tool orientation 'rx,ry,rz' (rotation vector, deg, robot base) [default: that target's]")] \
        = None,
    cycles: Annotated[int, typer.Option(min=1, max=1000, help="cycles (ISO 9283: 30)")] = 30,
    seed_deg: Annotated[str | None, typer.Option(
        help="joints 'q1,...' (deg) in the wanted configuration [default: that target's]")] = None,
    cell: CellOpt = None,
    tracker_pose: TrackerPoseOpt = None,
    samples: SamplesOpt = 50,
    speed_deg_s: SpeedOpt = 20.0,
    accel_deg_s2: AccelOpt = 40.0,
    settle_s: SettleOpt = 0.3,
    force: ForceOpt = False,
    json_out: JsonOpt = False,
) -> None:
    """Plan the ISO 9283 test: P1-P5 on the cube's diagonal plane, --cycles cycles; SESSION/plan.json for
    `localcal run`."""
    import numpy as np

    from calib import iso9283, se3
    from collector.campaign import planning
    from collector.services import offline, validate

    if out is None:
        raise UserError("give -o SESSION (the session folder to write plan.json into)")
    if table is None:
        raise UserError("give --table TABLE: its global registration places the cube and commands it "
                        "(--nominal) or its corrector does (--corrector)")
    if nominal and corrector is not None:
        raise UserError("give either --nominal or --corrector, not both")
    if cube not in (None, "auto"):
        raise UserError(f"--cube {cube!r}: only 'auto' (or give --cube-size-mm)")
    if (cube == "auto") == (cube_size_mm is not None):
        raise UserError("give either --cube auto or --cube-size-mm L")
    if cube_size_mm is not None and not cube_size_mm > 0:
        raise UserError(f"--cube-size-mm must be > 0, got {cube_size_mm}")
    try:
        iso9283.check_plane(plane)
    except ValueError as exc:
        raise UserError(f"--plane: {exc}") from None
    tab = offline.load_table(table)
    model = offline.resolve_model(robot or None, None, None, tab.robot.get("name"))
    name = "global" if nominal else validate.table_corrector(tab, corrector)
    centre = _parse(cube_centre, 3, "--cube-centre", "mm")
    ori = _parse(orientation, 3, "--orientation", "deg")
    R = None if ori is None else se3.from_rotvec(np.radians(ori))[:3, :3]
    setup = planning.resolve_setup(cell, tracker_pose)
    opts = planning.Options(speed_deg_s=speed_deg_s, accel_deg_s2=accel_deg_s2, settle_s=settle_s,
                            samples=samples).capped()
    for w in opts.warnings:
        typer.echo(f"localcal: warning: {w}", err=True)
    if setup.view is None:
        typer.echo("localcal: note: no tracker position: the visibility checks are skipped (give --cell or "
                   "--tracker-pose)", err=True)
    t = validate.plan_test(tab, model, name, setup, cycles=cycles, table_path=str(table), centre_mm=centre,
                           edge_mm=cube_size_mm, R=R, plane=plane, q_seed=offline.parse_seed(seed_deg, model),
                           speed_deg_s=opts.speed_deg_s, accel_deg_s2=opts.accel_deg_s2, settle_s=settle_s,
                           samples=samples)
    plan, tp, edge, c, bad = t.plan, t.poses, t.edge_mm, t.centre_mm, t.failures
    extra = plan.extra
    summary = planning.summary(plan) | {"validation": extra["validation"]}
    if not bad or force:
        written, notes = planning.write_plan(plan, out)
        summary["plan_file"] = str(written)
        for n in notes:
            typer.echo(f"localcal: note: {n}", err=True)
    if json_out:
        typer.echo(offline.to_json(summary))
    elif not bad or force:
        typer.echo(f"ISO 9283 test, {tp.mode} ({name}): cube {edge:g} mm at ({c[0]:.1f}, {c[1]:.1f}, "
                   f"{c[2]:.1f}) mm, plane {plane}, {cycles} cycles, {plan.n_poses} poses, "
                   f"about {plan.estimate['duration_s'] / 60:.1f} min")
        forced = " (checks failed, recorded in the plan: --force)" if bad else ""
        typer.echo(f"wrote {summary['plan_file']}{forced}")
    if bad and not force:
        raise UserError("plan checks failed, nothing written (--force writes it anyway): " + " | ".join(bad))


def register(app: typer.Typer) -> None:
    """Add this module's commands to the root app."""
    validate_app.command("report")(cmd_report)
    validate_app.command("plan")(cmd_plan)
    app.add_typer(validate_app, name="validate")
