"""`localcal import | build | eval | correct`: the offline side, from measured files to corrected poses.

Data files (DATA) are read by collector.importers; every command takes the raw files directly with
--format/--preset/--mapping, so `import` is only a check-and-normalise step. Normalised formats:

- SMR data → campaign CSV, one row per pose, header
  ``target,fiducial,q1_deg,...,qN_deg,smr1_x_mm,smr1_y_mm,smr1_z_mm,smr2_x_mm,...,smr3_z_mm``;
  fiducial 0 is the target pose itself, target -1 a pose without target (dense data).
- 6-DOF data → canonical CSV ``target,fiducial,q1_deg,...,qN_deg,x_mm,y_mm,z_mm,rx_deg,ry_deg,rz_deg``:
  the end-effector pose in the sensor frame, (rx, ry, rz) its rotation vector in degrees.
- Plate file (--plate, SMR data): JSON or TOML, ``holders_mm = [[x, y, z], [..], [..]]`` (the three holder
  centres in any plate frame, e.g. from the drawing) and optional ``tool_mm = [x, y, z]`` (plate frame);
  without it the plate is the Procrustes mean shape of all measured triplets.
- Column mapping (--mapping, 6-DOF data): TOML, see collector/presets/ipa-ur10.toml (--preset ipa-ur10).
- Poses to correct (POSES) → CSV ``x_mm,y_mm,z_mm,rx_deg,ry_deg,rz_deg`` (rotation vector, sensor/world
  frame) or a JSON list of objects with those keys (or of six-number lists).

Each command is a thin wrapper over the plain functions below (tests call them directly).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from calib import se3
from calib.dataset import PoseSet
from calib.kinematics import RobotModel
from collector import importers, report
from collector.errors import UserError

DEFAULT_HOLDOUT = 200
FormatOpt = Annotated[str | None, typer.Option("--format", help="campaign | 6dof (default: from the header)")]
PresetOpt = Annotated[str | None, typer.Option(help="6-DOF column preset, e.g. ipa-ur10")]
MappingOpt = Annotated[Path | None, typer.Option(help="6-DOF column mapping TOML file")]
PlateOpt = Annotated[Path | None, typer.Option(help="nominal plate geometry (JSON/TOML) for SMR data")]
ToolOpt = Annotated[str | None, typer.Option("--tool-mm", help="tool point 'x,y,z' in the plate frame, mm")]
RobotOpt = Annotated[str | None, typer.Option(help="built-in robot model (ur10, ur10e, ur5e, kuka-lwr4p)")]
UrdfOpt = Annotated[Path | None, typer.Option(help="URDF file of the robot (with --flange)")]
FlangeOpt = Annotated[str | None, typer.Option(help="flange frame name in the URDF")]


# ---- plain functions ----------------------------------------------------------------------------
def parse_tool(text: str | None) -> np.ndarray | None:
    """'x,y,z' in mm → (3,) array."""
    if text is None:
        return None
    try:
        v = np.array([float(c) for c in text.split(",")])
    except ValueError:
        v = np.array([])
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise UserError(f"--tool-mm {text!r}: expected three numbers 'x,y,z' in mm")
    return v


def resolve_model(
    robot: str | None = None, urdf: Path | None = None, flange: str | None = None, default: str | None = None
) -> RobotModel:
    """The robot model from --robot, --urdf/--flange, or a default (preset or table); one is required."""
    if robot and urdf:
        raise UserError("give either --robot or --urdf, not both")
    if urdf:
        if not flange:
            raise UserError("--urdf needs --flange FRAME (the flange frame's name in the URDF)")
        return RobotModel.load(urdf, flange=flange)
    name = robot or default
    if not name:
        raise UserError("which robot? give --robot MODEL or --urdf FILE --flange FRAME")
    return RobotModel.load(name)


def load_data(
    path: Path, fmt: str | None = None, preset: str | None = None, mapping: Path | None = None,
    plate: Path | None = None, tool: str | None = None,
) -> PoseSet:
    return importers.read_poses(path, fmt=fmt, preset=preset, mapping=mapping, plate=plate,
                                tool_mm=parse_tool(tool))


def check_joints(poses: PoseSet, model: RobotModel) -> None:
    n = poses.q_rad.shape[1]
    if n != model.n_joints:
        raise UserError(
            f"{Path(poses.source).name}: {n} joints per pose but robot model {model.name} "
            f"has {model.n_joints}"
        )


def import_data(poses: PoseSet, out: Path) -> dict:
    """Write the normalised file (campaign CSV for SMR data, canonical 6-DOF CSV otherwise); summary."""
    if poses.smr_mm is not None:
        importers.write_campaign_csv(poses, out)
    else:
        importers.write_6dof_csv(poses, out)
    summary = report.data_summary(poses)
    summary["written"] = str(out)
    return summary


def build(
    poses: PoseSet, model: RobotModel, *, solver: str = "shah", loss: str = "linear",
    neighbours: int = 16, sigma_threshold_deg: float = 0.04, provenance: dict | None = None,
) -> object:
    """The calibration table of a campaign (global + one entry per target)."""
    from calib import calibrate

    check_joints(poses, model)
    plate = poses.meta.get("plate")
    if not poses.has_targets:
        dense = getattr(calibrate, "build_dense_table", None)
        if dense is None:
            raise UserError(
                f"{Path(poses.source).name}: dense data without targets: this version builds tables from "
                "target campaigns only (use `localcal eval --holdout` to assess dense data)"
            )
        return dense(poses, model, N=neighbours, solver=solver, provenance=provenance)
    return calibrate.build_table(poses, model, plate, solver=solver, loss=loss,
                                 provenance=provenance, sigma_threshold_deg=sigma_threshold_deg)


def table_summary(table: object) -> dict:
    """A table's stored quality: global rms, per-entry rms (median/max), flagged entries."""
    rot = np.degrees(np.asarray(table.rot_rms_rad))
    pos = np.asarray(table.pos_rms_mm)
    flagged = [int(t) for t, f in zip(table.target_id, table.flags, strict=True) if f]
    g = table.global_quality
    return {
        "robot": table.robot.get("name", "") if isinstance(table.robot, dict) else str(table.robot),
        "solver": table.solver.get("name", "") if isinstance(table.solver, dict) else str(table.solver),
        "entries": len(table.target_id),
        "global": {"rot_rms_deg": g["rot_rms_deg"], "pos_rms_mm": g["pos_rms_mm"], "n_poses": g["n_poses"]},
        "rot_rms_median_deg": float(np.median(rot)), "rot_rms_max_deg": float(rot.max()),
        "pos_rms_median_mm": float(np.median(pos)), "pos_rms_max_mm": float(pos.max()),
        "flagged": flagged,
        "flags": {str(int(t)): list(f) for t, f in zip(table.target_id, table.flags, strict=True) if f},
    }


def evaluate(
    poses: PoseSet, model: RobotModel, *, solver: str = "shah", holdout: int | None = None, seed: int = 0,
    neighbours: int = 16, sigma_threshold_deg: float = 0.04,
) -> dict:
    """The paper's comparison: per-target global vs local for campaigns, holdout for dense data."""
    from calib import metrics

    check_joints(poses, model)
    head = {"data": poses.source, "robot": model.name, "solver": solver}
    if poses.has_targets and holdout is None:
        c = metrics.compare(poses, model, solver, sigma_threshold_deg=sigma_threshold_deg,
                            plate=poses.meta.get("plate"))
        return {"mode": "campaign", **head, **c.to_dict()}
    h = metrics.holdout_evaluation(poses, model, holdout or DEFAULT_HOLDOUT, seed=seed, N=neighbours)
    out = {"mode": "holdout", **head, "seed": seed, "neighbours": neighbours, **h.to_dict()}
    if poses.smr_mm is not None:
        out["rigid_body"] = metrics.rigid_summary(poses.smr_mm)
    return out


def evaluate_table(table: object, poses: PoseSet | None = None, model: RobotModel | None = None) -> dict:
    """A table's stored quality and, given data, the errors of its global and local entries on them.

    Each data pose is predicted through the table's global (X0, Y0) and through the usable (not degenerate)
    entry nearest in joint space (the runtime's 'joint' choice, with the measured joints): eta and p of Eq. 4.
    """
    from calib import calibrate, metrics

    out = {"mode": "table", **table_summary(table)}
    if poses is None:
        return out
    check_joints(poses, model)
    table.check_model(model)
    R = model.fk(poses.q_rad)
    usable = np.flatnonzero(table.usable)  # degenerate entries are never used, as in the correction
    if usable.size == 0:
        raise UserError("every entry of the table is degenerate: only its global calibration is usable")
    near = calibrate.neighbours(np.asarray(table.q_centre_rad)[usable], poses.q_rad, 1, exclude_self=False)
    k = usable[near[:, 0]]
    eg, pg = metrics.target_errors(R, poses.S, table.X0, table.Y0)
    el, pl = metrics.target_errors(R, poses.S, np.asarray(table.X)[k], np.asarray(table.Y)[k])
    out["data"] = {
        "source": poses.source, "n_poses": len(poses),
        "eta_global_median_deg": float(np.degrees(np.median(eg))), "p_global_median_mm": float(np.median(pg)),
        "eta_local_median_deg": float(np.degrees(np.median(el))), "p_local_median_mm": float(np.median(pl)),
        "n_local_worse": int(((el > eg) | (pl > pg)).sum()),
    }
    return out


def correct_poses(table: object, T_S: np.ndarray, model: RobotModel, *, choice: str = "joint",
                  ik: bool = True) -> dict:
    """World/sensor-frame poses → robot-frame poses (and joints) through the table.

    Returns {"poses": one dict per pose (x_mm..rz_deg, q*_deg with IK (None where it failed), entry =
    target id or -1 for the global calibration, in_domain, ik_ok), "warnings": [calib.correct's warnings]}.
    """
    from calib import correct

    if choice not in ("joint", "cartesian"):
        raise UserError(f"--choice {choice!r}: joint or cartesian")
    c = correct.correct(table, T_S, model, choice=choice, ik=ik)
    T_R = np.asarray(c.T_R).reshape(-1, 4, 4)
    n = len(T_R)
    rv = np.degrees(se3.to_rotvec(T_R))
    entry = np.asarray(c.entry).reshape(n)
    in_domain = np.asarray(c.in_domain).reshape(n)
    q = np.degrees(np.asarray(c.q_rad).reshape(n, -1))
    ik_ok = np.asarray(c.ik_ok).reshape(n)
    ids = np.asarray(table.target_id)
    rows = []
    for i in range(n):
        row = dict(zip(("x_mm", "y_mm", "z_mm"), map(float, T_R[i, :3, 3]), strict=True))
        row.update(zip(("rx_deg", "ry_deg", "rz_deg"), map(float, rv[i]), strict=True))
        if ik:  # joints of a failed IK are no answer: left empty, never printed as one
            row.update({f"q{j + 1}_deg": float(v) if ik_ok[i] else None for j, v in enumerate(q[i])})
        row["entry"] = int(ids[entry[i]]) if entry[i] >= 0 else -1
        row["in_domain"] = bool(in_domain[i])
        row["ik_ok"] = bool(ik_ok[i]) if ik else None
        rows.append(row)
    return {"poses": rows, "warnings": [str(w) for w in c.warnings]}


def write_corrections(result: dict, out: Path) -> None:
    """JSON (the --json document) for a .json suffix, else CSV: x_mm..rz_deg, q*_deg, entry, in_domain,
    ik_ok, one row per pose; warnings become '#' comment lines at the top."""
    if out.suffix.lower() == ".json":
        out.write_text(json.dumps(report.jsonable(result), indent=1) + "\n")
        return
    rows = result["poses"]
    cols = list(rows[0])
    with open(out, "w") as f:
        for w in result["warnings"]:
            f.write(f"# warning: {w}\n")
        f.write(",".join(cols) + "\n")
        for r in rows:
            f.write(",".join("" if r[c] is None else f"{r[c]:.9f}" if isinstance(r[c], float) else str(r[c])
                             for c in cols) + "\n")


def _load_table(path: Path) -> object:
    from calib import table as tbl

    if not path.is_file():
        raise FileNotFoundError(f"no such table file: {path}")
    return tbl.load(path)


def _is_table(path: Path) -> bool:
    if path.suffix.lower() != ".json" or not path.is_file():
        return False
    try:
        with open(path) as f:
            return f.read(1).strip() == "{"
    except OSError:
        return False


def _emit_json(obj: object) -> None:
    typer.echo(json.dumps(report.jsonable(obj), indent=1))


# ---- commands -----------------------------------------------------------------------------------
def cmd_import(
    file: Annotated[Path, typer.Argument(help="measurement file (campaign CSV or 6-DOF CSV)")],
    out: Annotated[Path, typer.Option("-o", "--out", help="normalised CSV to write")],
    fmt: FormatOpt = None, preset: PresetOpt = None, mapping: MappingOpt = None, plate: PlateOpt = None,
    tool: ToolOpt = None, json_out: Annotated[bool, typer.Option("--json", help="summary as JSON")] = False,
) -> None:
    """Check a measurement file and write it in the normalised format; print a one-screen summary."""
    poses = load_data(file, fmt, preset, mapping, plate, tool)
    summary = import_data(poses, out)
    if json_out:
        _emit_json(summary)
    else:
        report.print_renderable(report.render_data_summary(summary))
        typer.echo(f"wrote {out}")


def cmd_build(
    data: Annotated[Path, typer.Argument(help="measurement file (campaign or 6-DOF CSV)")],
    out: Annotated[Path, typer.Option("-o", "--out", help="calibration table JSON to write")],
    robot: RobotOpt = None, urdf: UrdfOpt = None, flange: FlangeOpt = None,
    solver: Annotated[str, typer.Option(help="shah | shah+refine")] = "shah",
    loss: Annotated[str, typer.Option(help="refinement loss: linear | soft_l1 | huber | cauchy")] = "linear",
    neighbours: Annotated[int, typer.Option(help="poses per local calibration, dense data")] = 16,
    sigma_threshold_deg: Annotated[float, typer.Option(help="flag targets with sigma_k above this")] = 0.04,
    fmt: FormatOpt = None, preset: PresetOpt = None, mapping: MappingOpt = None, plate: PlateOpt = None,
    tool: ToolOpt = None,
) -> None:
    """Build the calibration table (global + local hand-eye calibrations) and write it as JSON."""
    from calib import table as tbl

    poses = load_data(data, fmt, preset, mapping, plate, tool)
    model = resolve_model(robot, urdf, flange, poses.meta.get("model"))
    table = build(poses, model, solver=solver, loss=loss, neighbours=neighbours,
                  sigma_threshold_deg=sigma_threshold_deg, provenance={"data": str(data)})
    tbl.save(table, out)
    summary = table_summary(table)
    report.print_renderable(report.render_table_summary(summary))
    for warning in fit_warnings(summary):
        typer.echo(f"warning: {warning}", err=True)
    typer.echo(f"wrote {out}")


# A global fit this poor is no robot error: the model, the joint units or the data are wrong.
IMPLAUSIBLE_POS_RMS_MM = 20.0
IMPLAUSIBLE_ROT_RMS_DEG = 1.0


def fit_warnings(summary: dict) -> list[str]:
    """Warnings for a global fit too poor to come from robot errors (wrong model, units or data)."""
    g = summary["global"]
    if g["pos_rms_mm"] > IMPLAUSIBLE_POS_RMS_MM or g["rot_rms_deg"] > IMPLAUSIBLE_ROT_RMS_DEG:
        fit = f"{g['pos_rms_mm']:.1f} mm, {g['rot_rms_deg']:.2f} deg rms"
        return [f"the global calibration fits poorly ({fit}): check the robot model ({summary['robot']}), "
                "the joint units and the data"]
    return []


def cmd_eval(
    data: Annotated[Path, typer.Argument(help="measurement file, or a calibration table (JSON)")],
    robot: RobotOpt = None, urdf: UrdfOpt = None, flange: FlangeOpt = None,
    json_out: Annotated[bool, typer.Option("--json", help="print the summary as JSON, nothing else")] = False,
    holdout: Annotated[int | None, typer.Option(help=f"held-out poses (default {DEFAULT_HOLDOUT})")] = None,
    seed: Annotated[int, typer.Option(help="random seed of the holdout split")] = 0,
    neighbours: Annotated[int, typer.Option(help="poses per local calibration in the holdout")] = 16,
    sigma_threshold_deg: Annotated[float, typer.Option(help="flag targets with sigma_k above this")] = 0.04,
    solver: Annotated[str, typer.Option(help="shah | shah+refine")] = "shah",
    with_data: Annotated[Path | None, typer.Option("--data", help="with a TABLE: data to evaluate it on")]
    = None,
    fmt: FormatOpt = None, preset: PresetOpt = None, mapping: MappingOpt = None, plate: PlateOpt = None,
    tool: ToolOpt = None,
) -> None:
    """Global vs local calibration errors (the paper's comparison), or a table's stored quality."""
    if _is_table(data):
        table = _load_table(data)
        poses = model = None
        if with_data is not None:
            poses = load_data(with_data, fmt, preset, mapping, plate, tool)
            model = resolve_model(robot, urdf, flange, table.robot.get("name"))
        result = evaluate_table(table, poses, model)
        if json_out:
            _emit_json(result)
            return
        report.print_renderable(report.render_table_summary(result))
        if "data" in result:
            report.print_renderable(report.render_table_data(result["data"]))
        return
    poses = load_data(data, fmt, preset, mapping, plate, tool)
    model = resolve_model(robot, urdf, flange, poses.meta.get("model"))
    result = evaluate(poses, model, solver=solver, holdout=holdout, seed=seed, neighbours=neighbours,
                      sigma_threshold_deg=sigma_threshold_deg)
    if json_out:
        _emit_json(result)
    else:
        report.print_renderable(report.render_comparison(result))


def cmd_correct(
    table_path: Annotated[Path, typer.Argument(metavar="TABLE", help="calibration table JSON")],
    poses_path: Annotated[Path, typer.Argument(metavar="POSES", help="poses to correct: CSV or JSON")],
    choice: Annotated[str, typer.Option(help="entry choice: joint | cartesian")] = "joint",
    no_ik: Annotated[bool, typer.Option("--no-ik", help="skip inverse kinematics (poses only)")] = False,
    out: Annotated[Path | None, typer.Option("-o", "--out", help="write results (CSV or .json)")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="print results as JSON, nothing else")] = False,
    robot: RobotOpt = None, urdf: UrdfOpt = None, flange: FlangeOpt = None,
) -> None:
    """Turn world/sensor-frame poses into robot-frame poses and joints through the local calibrations."""
    table = _load_table(table_path)
    model = resolve_model(robot, urdf, flange, table.robot.get("name"))
    result = correct_poses(table, importers.read_world_poses(poses_path), model, choice=choice, ik=not no_ik)
    if out is not None:
        write_corrections(result, out)
    if json_out:
        _emit_json(result)
        return
    report.print_renderable(report.render_corrections(result["poses"]))
    for w in result["warnings"]:
        typer.echo(f"localcal: warning: {w}", err=True)
    if out is not None:
        typer.echo(f"wrote {out}")


def register(app: typer.Typer) -> None:
    """Add the offline commands to the root app."""
    app.command("import")(cmd_import)
    app.command("build")(cmd_build)
    app.command("eval")(cmd_eval)
    app.command("correct")(cmd_correct)
