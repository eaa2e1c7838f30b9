"""`localcal validate report | plan`: the ISO 9283 pose accuracy and repeatability test.

Thin typer wrappers over collector.validate (services imported inside the commands, so `--help` is fast).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from collector.errors import UserError

validate_app = typer.Typer(no_args_is_help=True,
                           help="ISO 9283 pose accuracy and repeatability: plan the test, report it.")


def cmd_report(
    data: Annotated[Path, typer.Argument(help="validation SESSION folder or measurement file with commanded "
                                              "poses (ipa-ur10 series D)")],
    out: Annotated[Path, typer.Option("-o", "--out", help="folder for validation.html/.json/.png (created)")],
    robot: Annotated[str | None, typer.Option(help="built-in robot model (default: the data's)")] = None,
    table: Annotated[Path | None, typer.Option(
        help="calibration table: also what it predicts at these joints")] = None,
    corrector: Annotated[str | None, typer.Option(help="the table's corrector (default: the table's own)")]
    = None,
    json_out: Annotated[bool, typer.Option("--json", help="print every number as JSON, nothing else")]
    = False,
) -> None:
    """ISO 9283 AP and RP per pose (accuracy only for one cycle per pose), HTML + JSON in OUT."""
    from collector import offline, report_html, validate

    if not data.exists():
        raise FileNotFoundError(f"no such file or folder: {data}")
    if corrector is not None and table is None:
        raise UserError("--corrector applies to --table; give the table too")
    tab = offline.load_table(table) if table is not None else None
    if data.is_dir():
        raise UserError(f"{data}: validation sessions are not supported yet; give a measurement file "
                                 "with commanded poses")
    cmd = validate.read_commanded(data)
    model = offline.resolve_model(robot, None, None, cmd.poses.meta.get("model"))
    offline.check_joints(cmd.poses, model)
    d = validate.offline_report(cmd, model, tab, corrector, table_path=str(table or ""))
    written = report_html.write_validation(d, out)
    if json_out:
        typer.echo(offline.to_json(d))
        return
    for n in d["notes"]:
        typer.echo(f"note: {n}", err=True)
    for b in d["blocks"]:
        s = b["summary"]
        typer.echo(f"{b['label']}: AP_P mean {s['AP_P_mean_mm']:.3f} mm, median "
                   f"{s['AP_P_median_mm']:.3f} mm, "
                   f"max {s['AP_P_max_mm']:.3f} mm over {s['n_poses']} poses "
                   f"(registration rms {b['registration']['pos_rms_mm']:.3f} mm)")
    typer.echo(f"wrote {written[-1]}")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the root app."""
    validate_app.command("report")(cmd_report)
    app.add_typer(validate_app, name="validate")
