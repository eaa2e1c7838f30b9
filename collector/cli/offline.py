"""`localcal import | build | eval | correct`: the offline commands, thin typer wrappers over
collector.services.offline (the services: file formats are described there and in the README).

Services are imported inside each command: `localcal --help` must not pay for scipy and pinocchio.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from calib.correctors import registry
from collector.cli.output import emit_json, warn
from collector.errors import UserError

FormatOpt = Annotated[str | None, typer.Option("--format", help="campaign | 6dof (default: from the header)")]
PresetOpt = Annotated[str | None, typer.Option(help="6-DOF column preset, e.g. ipa-ur10")]
MappingOpt = Annotated[Path | None, typer.Option(help="6-DOF column mapping TOML file")]
PlateOpt = Annotated[Path | None, typer.Option(help="nominal plate geometry (JSON/TOML) for SMR data")]
ToolOpt = Annotated[str | None, typer.Option("--tool-mm", help="tool point 'x,y,z' in the plate frame, mm")]
SeparatorOpt = Annotated[str | None, typer.Option(
    help="field separator of a campaign / canonical 6-DOF CSV (default ','; a mapping has its own)")]
DecimalOpt = Annotated[str | None, typer.Option(
    help="decimal mark of a campaign / canonical 6-DOF CSV: . or ,")]
RobotOpt = Annotated[str | None, typer.Option(help="built-in robot model (ur10, ur10e, ur5e, kuka-lwr4p)")]
UrdfOpt = Annotated[Path | None, typer.Option(help="URDF file of the robot (with --flange)")]
FlangeOpt = Annotated[str | None, typer.Option(help="flange frame name in the URDF")]
SolverOpt = Annotated[str, typer.Option(help="shah | shah+refine")]
SigmaOpt = Annotated[float, typer.Option(min=0.0, help="flag targets whose sigma_k (deg) is above this")]
NeighboursOpt = Annotated[int | None, typer.Option(
    min=3, help="poses per local calibration (dense data or --holdout; default 16)")]
_CORRECTORS = " | ".join(registry.choices())  # the registry's names (light: no numerics imported)
CorrectorOpt = Annotated[str, typer.Option(help=f"{_CORRECTORS} (eval: also {registry.ALL})")]
DEFAULT_HOLDOUT = 200  # collector.services.offline.DEFAULT_HOLDOUT, repeated: --help imports nothing heavy


OUT_HELP = ("overwritten if it exists (written to a temporary file, then renamed); never an input, a link, "
            "a device or a read-only file")


# ---- commands -----------------------------------------------------------------------------------
def cmd_import(
    file: Annotated[Path, typer.Argument(help="measurement file (campaign CSV or 6-DOF CSV)")],
    out: Annotated[Path, typer.Option("-o", "--out", help=f"normalised CSV to write; {OUT_HELP}")],
    fmt: FormatOpt = None, preset: PresetOpt = None, mapping: MappingOpt = None, plate: PlateOpt = None,
    tool: ToolOpt = None, separator: SeparatorOpt = None, decimal: DecimalOpt = None,
    json_out: Annotated[bool, typer.Option("--json", help="print the summary as JSON, nothing else")] = False,
) -> None:
    """Check a measurement file and write it in the normalised format; print a one-screen summary."""
    from collector.formats import output_paths
    from collector.reporting import report
    from collector.services import offline

    output_paths.check_output_path(out, [file, mapping, plate])
    poses = offline.load_data(file, fmt, preset, mapping, plate, tool, separator, decimal)
    summary = offline.import_data(poses, out)
    if json_out:
        emit_json(summary)
    else:
        report.print_renderable(report.render_data_summary(summary))
        typer.echo(f"wrote {out}")


def cmd_build(
    data: Annotated[Path, typer.Argument(help="measurement file (campaign or 6-DOF CSV)")],
    out: Annotated[Path, typer.Option("-o", "--out", help=f"calibration table JSON to write; {OUT_HELP}")],
    robot: RobotOpt = None, urdf: UrdfOpt = None, flange: FlangeOpt = None, solver: SolverOpt = "shah",
    loss: Annotated[str, typer.Option(help="robust loss of shah+refine: linear | soft_l1 | huber | cauchy")]
    = "linear",
    neighbours: NeighboursOpt = None, sigma_threshold_deg: SigmaOpt = 0.04,
    corrector: CorrectorOpt = registry.DEFAULT,
    fmt: FormatOpt = None, preset: PresetOpt = None, mapping: MappingOpt = None, plate: PlateOpt = None,
    tool: ToolOpt = None, separator: SeparatorOpt = None, decimal: DecimalOpt = None,
    force: Annotated[bool, typer.Option("--force", help="build a session with another --robot than its "
                                        "plan names")] = False,
    drift_correct: Annotated[bool, typer.Option(
        "--drift-correct", help="a session with drift checks: remove the tracker drift its reference visits "
        "measured, linear in time between them, from every measurement (off by default; its effect is "
        "printed)")] = False,
) -> None:
    """Build the calibration table (global + local hand-eye calibrations) and write it as JSON."""
    from calib import table as tbl
    from collector.formats import output_paths
    from collector.reporting import report
    from collector.services import offline

    output_paths.check_output_path(out, [data, mapping, plate, urdf])
    offline.check_loss(solver, loss)
    poses = offline.load_data(data, fmt, preset, mapping, plate, tool, separator, decimal,
                              drift_correct=drift_correct)
    planned = poses.meta.get("model") if data.is_dir() else None
    if planned and (robot or urdf) and robot != planned and not force:
        raise UserError(f"{data}: the session was planned and measured for {planned}, not "
                        f"{robot or urdf}; build it with --robot {planned} (or --force to use another model)")
    model = offline.resolve_model(robot, urdf, flange, poses.meta.get("model"))
    provenance: dict = {"data": str(data)}
    if drift_correct:
        effect = offline.drift_effect(offline.load_data(data), poses, model)
        provenance["drift_correct"] = effect
        b, a = effect["global_before"], effect["global_after"]
        typer.echo(f"drift removed: up to {effect['max_drift_removed_mm']:.3f} mm (from "
                   f"{effect['reference_visits']} reference visits, linear in time between them); global "
                   f"residual {b['pos_rms_mm']:.4f} mm / {b['rot_rms_deg']:.5f}° before, "
                   f"{a['pos_rms_mm']:.4f} mm / {a['rot_rms_deg']:.5f}° after")
    table = offline.build(poses, model, solver=solver, loss=loss, neighbours=neighbours,
                          sigma_threshold_deg=sigma_threshold_deg, provenance=provenance,
                          corrector=corrector)
    tbl.save(table, out)
    summary = offline.table_summary(table)
    report.print_renderable(report.render_table_summary(summary))
    g = summary["global"]
    warn(offline.joint_warnings(poses, model)
          + offline.fit_warnings(model.name, g["pos_rms_mm"], g["rot_rms_deg"]))
    typer.echo(f"wrote {out}")


def cmd_eval(
    data: Annotated[Path, typer.Argument(help="measurement file (CSV), or a calibration table (.json)")],
    robot: RobotOpt = None, urdf: UrdfOpt = None, flange: FlangeOpt = None,
    json_out: Annotated[bool, typer.Option("--json", help="print the summary as JSON, nothing else")] = False,
    holdout: Annotated[int | None, typer.Option(
        min=1, help=f"held-out test poses (dense data: default {DEFAULT_HOLDOUT}; a campaign: use holdout)")]
    = None,
    seed: Annotated[int, typer.Option(help="random seed of the holdout split")] = 0,
    neighbours: NeighboursOpt = None, sigma_threshold_deg: SigmaOpt = 0.04, solver: SolverOpt = "shah",
    corrector: CorrectorOpt = registry.DEFAULT,
    with_data: Annotated[Path | None, typer.Option("--data", help="with a TABLE: data to evaluate it on")]
    = None,
    fmt: FormatOpt = None, preset: PresetOpt = None, mapping: MappingOpt = None, plate: PlateOpt = None,
    tool: ToolOpt = None, separator: SeparatorOpt = None, decimal: DecimalOpt = None,
    drift_correct: Annotated[bool, typer.Option(
        "--drift-correct", help="a session with drift checks: evaluate with its drift removed (as build)")]
    = False,
) -> None:
    """Global vs local calibration errors (the paper's comparison), or a table's stored quality; a session
    with drift checks adds its drift against time."""
    from collector.reporting import environment, report
    from collector.services import offline

    if offline.is_table(data):
        table = offline.load_table(data)
        poses = model = None
        if with_data is not None:
            poses = offline.load_data(with_data, fmt, preset, mapping, plate, tool, separator, decimal)
            model = offline.resolve_model(robot, urdf, flange, table.robot.get("name"))
        doc = offline.evaluate_table(table, poses, model)
        doc["environment"] = environment.for_table(table.provenance, data)  # drift correction, weather
        warn(doc["warnings"])
        if json_out:
            emit_json(doc)
            return
        report.print_renderable(report.render_table_summary(doc))
        if "data" in doc:
            report.print_renderable(report.render_table_data(doc["data"]))
        report.print_renderable(environment.render(doc.get("environment")))
        return
    if with_data is not None:
        raise UserError(f"--data goes with a calibration table; {data.name} is measurement data")
    poses = offline.load_data(data, fmt, preset, mapping, plate, tool, separator, decimal,
                              drift_correct=drift_correct)
    model = offline.resolve_model(robot, urdf, flange, poses.meta.get("model"))
    result = offline.evaluate(poses, model, solver=solver, holdout=holdout, seed=seed, neighbours=neighbours,
                              sigma_threshold_deg=sigma_threshold_deg, corrector=corrector)
    warn(result["warnings"])
    if json_out:
        emit_json(result)
        return
    report.print_renderable(report.render_comparison(result))
    report.print_renderable(environment.render(result.get("environment")))


def cmd_correct(
    table_path: Annotated[Path, typer.Argument(metavar="TABLE", help="calibration table JSON")],
    poses_path: Annotated[Path, typer.Argument(
        metavar="POSES", help="sensor/world-frame poses: CSV x_mm,y_mm,z_mm,rx_deg,ry_deg,rz_deg (rotation "
        "vector) [+ q1_deg..qN_deg: the joints near each pose, in the wanted arm configuration] or a JSON "
        "list of such objects")],
    choice: Annotated[str, typer.Option(help="entry choice: joint | cartesian")] = "joint",
    no_ik: Annotated[bool, typer.Option("--no-ik", help="skip inverse kinematics (poses only)")] = False,
    out: Annotated[Path | None, typer.Option("-o", "--out", help=f"results, CSV or .json; {OUT_HELP}")]
    = None,
    json_out: Annotated[bool, typer.Option("--json", help="print results as JSON, nothing else")] = False,
    robot: RobotOpt = None, urdf: UrdfOpt = None, flange: FlangeOpt = None,
    corrector: Annotated[str | None, typer.Option(
        help=f"{_CORRECTORS} (default: the table's)")] = None,
    seed_deg: Annotated[str | None, typer.Option(
        "--seed-deg", help="joints 'q1,...,qn' (deg) in the wanted arm configuration: the IK seed")]
    = None,
) -> None:
    """Turn world/sensor-frame poses into robot-frame poses and joints through the local calibrations."""
    from collector.formats import output_paths, world_poses
    from collector.reporting import report
    from collector.services import offline

    if out is not None:
        output_paths.check_output_path(out, [table_path, poses_path, urdf])
    table = offline.load_table(table_path)
    model = offline.resolve_model(robot, urdf, flange, table.robot.get("name"))
    T_S, q_file = world_poses.read_seeded_poses(poses_path)
    q_seed = offline.seeds(q_file, offline.parse_seed(seed_deg, model), model)
    result = offline.correct_poses(table, T_S, model, choice=choice, ik=not no_ik, corrector=corrector,
                                   q_seed=q_seed)
    if out is not None:
        offline.write_corrections(result, out)
    warn(result["warnings"])
    if json_out:
        emit_json(result)
        return
    report.print_renderable(report.render_corrections(result["poses"]))
    if out is not None:
        typer.echo(f"wrote {out}")


def register(app: typer.Typer) -> None:
    """Add the offline commands to the root app."""
    app.command("import")(cmd_import)
    app.command("build")(cmd_build)
    app.command("eval")(cmd_eval)
    app.command("correct")(cmd_correct)
