"""The offline services behind `localcal import | build | eval | correct`: plain functions over PoseSets,
tables and files, which the CLI (collector.cli.offline), the demo, the campaign engine and the tests call
directly. No typer here; errors are UserError/ValueError lines that the CLI shows as one line.

Normalised formats:
- SMR data → campaign CSV, one row per pose, header
  ``target,fiducial,q1_deg,...,qN_deg,smr1_x_mm,smr1_y_mm,smr1_z_mm,smr2_x_mm,...,smr3_z_mm``;
  fiducial 0 is the target pose itself, target -1 a pose without target (dense data).
- 6-DOF data → canonical CSV ``target,fiducial,q1_deg,...,qN_deg,x_mm,y_mm,z_mm,rx_deg,ry_deg,rz_deg``:
  the end-effector pose in the sensor frame, (rx, ry, rz) its rotation vector in degrees.
- Plate file (--plate, SMR data): JSON or TOML, ``holders_mm = [[x, y, z], [..], [..]]`` (the three holder
  centres in any plate frame, e.g. from the drawing) and optional ``tool_mm = [x, y, z]`` (plate frame);
  without it the plate is the Procrustes mean shape of all measured triplets.
- Column mapping (--mapping, 6-DOF data): TOML, see collector/formats/presets/ipa-ur10.toml
  (--preset ipa-ur10).
- Poses to correct (POSES) → CSV ``x_mm,y_mm,z_mm,rx_deg,ry_deg,rz_deg`` (rotation vector, sensor/world
  frame) or a JSON list of objects with those keys (or of six-number lists).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np

from calib import calibrate, correct, correctors, evaluation, metrics, se3
from calib import table as tbl
from calib.correctors import registry
from calib.correctors.state import build_dense
from calib.dataset import PoseSet
from calib.kinematics import BUILTIN_MODELS, RobotModel
from calib.summaries import CorrectorSummary
from calib.table import CalibrationTable
from collector.campaign import session
from collector.errors import UserError
from collector.formats import campaign_csv, measurements, numbers, output_paths, sixdof, vectors
from collector.reporting import environment, report
from collector.reporting.evaluation_docs import (
    CampaignEvaluation,
    CrossValidation,
    Evaluation,
    EvaluationHead,
    HoldoutEvaluation,
    NoRepeat,
)

DEFAULT_HOLDOUT = 200
LOSSES = ("linear", "soft_l1", "huber", "cauchy")
# A global fit this poor is no robot error: the model, the joint units or the data are wrong.
IMPLAUSIBLE_POS_MM = 20.0
IMPLAUSIBLE_ROT_DEG = 1.0


def parse_tool(text: str | None) -> np.ndarray | None:
    """'x,y,z' in mm → (3,) array: plain finite numbers within the plausible range."""
    if text is None:
        return None
    return vectors.parse_vector(text, 3, "--tool-mm", "x,y,z mm", numbers.POS_LIMIT)


def resolve_model(
    robot: str | None = None, urdf: Path | None = None, flange: str | None = None, default: str | None = None
) -> RobotModel:
    """The robot model from --robot, --urdf/--flange, or a default (preset or table); one is required.

    A default names a built-in model only: a table (or preset) never makes the tool read a file."""
    if robot and urdf:
        raise UserError("give either --robot or --urdf, not both")
    if urdf:
        if not flange:
            raise UserError("--urdf needs --flange FRAME (the flange frame's name in the URDF)")
        return RobotModel.load(urdf, flange=flange)
    name = robot or default
    if not name:
        raise UserError("which robot? give --robot MODEL or --urdf FILE --flange FRAME")
    if not robot and name not in BUILTIN_MODELS:
        raise UserError(f"the data or table names robot '{name}', which is no built-in model: give --robot "
                        "MODEL or --urdf FILE --flange FRAME")
    return RobotModel.load(name)


def load_data(
    path: Path, fmt: str | None = None, preset: str | None = None, mapping: Path | None = None,
    plate: Path | None = None, tool: str | None = None, separator: str | None = None,
    decimal: str | None = None, drift_correct: bool = False,
) -> PoseSet:
    """A measurement file as the command-line options describe it, or a campaign session folder.
    separator/decimal: the layout of a localcal CSV (campaign, canonical 6-DOF) split by another
    character or written with decimal commas. drift_correct: a session's drift (its reference visits)
    removed, linear in time between them."""
    if Path(path).is_dir():
        return session.read_poses(Path(path), drift_correct=drift_correct)
    if drift_correct:
        raise UserError(f"{Path(path).name}: --drift-correct needs a session folder (its reference visits "
                        "and measurement times); a CSV has neither")
    try:
        return measurements.read_poses(path, fmt=fmt, preset=preset, mapping=mapping, plate=plate,
                                    tool_mm=parse_tool(tool), separator=separator, decimal=decimal)
    except np.linalg.LinAlgError as exc:  # readers bound every value, so this is a bug: name the file
        raise UserError(f"{Path(path).name}: numerical failure while reading the poses ({exc})") from exc


def check_joints(poses: PoseSet, model: RobotModel) -> None:
    """The data's joint count must be the model's."""
    n = poses.q_rad.shape[1]
    if n != model.n_joints:
        raise UserError(
            f"{Path(poses.source).name}: {n} joints per pose but robot model {model.name} "
            f"has {model.n_joints}"
        )


def radians_warning(name: str, q_rad: np.ndarray, min_rows: int = 3) -> str | None:
    """A warning when every joint value of at least min_rows rows is within ±2π 'degrees': joints
    written in radians into q*_deg columns (shared by build/eval and plan)."""
    q_deg = np.degrees(np.asarray(q_rad, dtype=float))
    if len(q_deg) >= min_rows and np.all(np.abs(q_deg) <= 2 * np.pi):  # every |q| <= 6.28 'degrees'
        return (f"{name}: every joint value is within ±{2 * np.pi:.2f}°: are the joints in radians? "
                "q*_deg columns are degrees")
    return None


def joint_warnings(poses: PoseSet, model: RobotModel) -> list[str]:
    """Joint values no robot of this model reads back: wrong units (rad vs deg) or wrong model."""
    out = [w for w in [radians_warning(Path(poses.source).name, poses.q_rad)] if w]
    outside = ~model.within_limits(poses.q_rad)
    if outside.any():
        out.append(f"{Path(poses.source).name}: {int(outside.sum())} of {len(poses)} poses are outside the "
                   f"{model.name} joint limits (first: pose {int(np.argmax(outside))}): check the "
                   "joint units and the robot model")
    return out


def fit_warnings(robot: str, p_mm: float | None, eta_deg: float | None) -> list[str]:
    """A global fit too poor to come from robot errors: the model, the joint units or the data are wrong."""
    if p_mm is None or eta_deg is None or (p_mm <= IMPLAUSIBLE_POS_MM and eta_deg <= IMPLAUSIBLE_ROT_DEG):
        return []
    return [f"the global calibration fits poorly ({p_mm:.1f} mm, {eta_deg:.2f}°): check the robot model "
            f"({robot}), the joint units and the data"]


def import_data(poses: PoseSet, out: Path) -> dict:
    """Write the normalised file (campaign CSV for SMR data, canonical 6-DOF CSV otherwise); summary.
    The summary is computed first: a failure there must not have replaced a good output already."""
    summary = report.data_summary(poses)
    if poses.smr_mm is not None:
        campaign_csv.write_campaign_csv(poses, out)
    else:
        sixdof.write_6dof_csv(poses, out)
    summary["written"] = str(out)
    return summary


def check_solver(solver: str) -> calibrate.Solver:
    """--solver, checked: one of calib.calibrate.SOLVERS."""
    if solver not in calibrate.SOLVERS:
        raise UserError(f"--solver: unknown solver '{solver}' (choose from {', '.join(calibrate.SOLVERS)})")
    return cast(calibrate.Solver, solver)


def check_choice(choice: str) -> correct.Choice:
    """--choice, checked: the entry choice of nearest-local (calib.correct)."""
    if choice not in ("joint", "cartesian"):
        raise UserError(f"--choice {choice!r}: joint or cartesian")
    return cast(correct.Choice, choice)


def check_loss(solver: str, loss: str) -> None:
    """--loss names a robust loss of the refinement; with the linear solver it would be silently unused."""
    if loss not in LOSSES:
        raise UserError(f"--loss {loss!r}: one of {', '.join(LOSSES)}")
    if loss != "linear" and solver != "shah+refine":
        raise UserError(f"--loss {loss} applies to the refinement only: add --solver shah+refine")


def build(
    poses: PoseSet, model: RobotModel, *, solver: str = "shah", loss: str = "linear",
    neighbours: int | None = None, sigma_threshold_deg: float = 0.04, provenance: dict | None = None,
    corrector: str = registry.DEFAULT,
) -> CalibrationTable:
    """The calibration table: global + one entry per target, or per pose from its N nearest (dense data),
    and every corrector's fitted state (calib.correctors), so `correct` predicts an error and a bound
    whatever the corrector; the GP field only when `corrector` needs it (field, auto)."""
    check_joints(poses, model)
    sv = check_solver(solver)
    check_loss(solver, loss)
    if corrector not in registry.choices():
        raise UserError(f"--corrector {corrector!r}: one of {', '.join(registry.choices())}")
    N = check_neighbours(poses, neighbours)
    plate = poses.meta.get("plate")
    if not poses.has_targets:
        if loss != "linear":
            raise UserError("dense data: tables use the linear solver only; drop --loss")
        # the table's local calibrations in a thread beside the correctors' state (the same table as
        # build_dense_table then attach)
        return build_dense(poses, model, corrector, plate=plate, N=N, solver=sv, provenance=provenance,
                           sigma_threshold_deg=sigma_threshold_deg)
    tab = calibrate.build_table(poses, model, plate, solver=sv, loss=loss,
                                provenance=provenance, sigma_threshold_deg=sigma_threshold_deg)
    correctors.attach(tab, poses, model, corrector, N=N, solver=sv)
    return tab


def global_residual(poses: PoseSet, model: RobotModel) -> dict:
    """The global calibration's fit over all poses: position and rotation RMS (mm, deg)."""
    he = calibrate.global_calibration(model.fk(poses.q_rad), poses.S)
    return {"pos_rms_mm": float(he.pos_rms_mm), "rot_rms_deg": float(np.degrees(he.rot_rms_rad))}


def drift_effect(raw: PoseSet, corrected: PoseSet, model: RobotModel) -> dict:
    """What --drift-correct did: the drift it removed (largest offset of a reference visit, mm) and the
    global calibration's residual before and after."""
    d = corrected.meta.get("drift") or {}
    return {"max_drift_removed_mm": d.get("max_offset_mm"), "reference_visits": len(d.get("reference_visits",
                                                                                              [])),
            "global_before": global_residual(raw, model), "global_after": global_residual(corrected, model)}


def drift_report(poses: PoseSet) -> dict | None:
    """Drift against time for eval's JSON, when the data has reference visits (a session with drift
    checks): per reference visit its time (s from the first), mean offset (mm), RMS, max, in tolerance."""
    d = poses.meta.get("drift")
    if not d:
        return None
    return {"corrected": bool(d.get("corrected")), "tolerance_mm": d.get("tolerance_mm"),
            "max_offset_mm": d.get("max_offset_mm"), "reference_visits": d.get("reference_visits")}


def table_summary(table: CalibrationTable) -> dict:
    """A table's stored quality: global rms, per-entry rms (median/max), flagged entries."""
    rot = np.degrees(np.asarray(table.rot_rms_rad))
    pos = np.asarray(table.pos_rms_mm)
    flagged = [int(t) for t, f in zip(table.target_id, table.flags, strict=True) if f]
    g = table.global_quality
    return {
        "robot": table.robot.get("name", ""),
        "solver": table.solver.get("name", ""),
        "entries": len(table.target_id),
        "global": {"rot_rms_deg": g["rot_rms_deg"], "pos_rms_mm": g["pos_rms_mm"], "n_poses": g["n_poses"]},
        "rot_rms_median_deg": float(np.median(rot)), "rot_rms_max_deg": float(rot.max()),
        "pos_rms_median_mm": float(np.median(pos)), "pos_rms_max_mm": float(pos.max()),
        "flagged": flagged,
        "flags": {str(int(t)): list(f) for t, f in zip(table.target_id, table.flags, strict=True) if f},
        "n_usable": int(np.sum(table.usable)),
        "corrector": table.default_corrector,
        "auto_choice": None if table.correctors is None else table.correctors["auto"],
        # the cross-validated figures of every corrector (over the CV poses of the build's data)
        "cross_validation": None if table.correctors is None else table.correctors.get("cross_validation"),
    }


def corrector_names(corrector: str) -> tuple[str, ...]:
    """--corrector NAME | all → the correctors to evaluate (global always, as the reference)."""
    if corrector == registry.ALL:
        return registry.choices()
    if corrector not in registry.choices():
        raise UserError(f"--corrector {corrector!r}: one of {', '.join(registry.choices())}, or "
                        f"{registry.ALL}")
    return (registry.GLOBAL, corrector)


def check_neighbours(poses: PoseSet, neighbours: int | None, holdout: int | None = None) -> int:
    """--neighbours N only means something for dense data or a hold-out; given for a target campaign's
    own comparison (or table) it would be silently unused: an error."""
    if neighbours is not None and poses.has_targets and holdout is None:
        raise UserError(f"--neighbours {neighbours}: a target campaign's local calibrations use each "
                        "target's own fiducials; --neighbours applies to dense data and to --holdout")
    return 16 if neighbours is None else neighbours


def evaluate(
    poses: PoseSet, model: RobotModel, *, solver: str = "shah", holdout: int | None = None, seed: int = 0,
    neighbours: int | None = None, sigma_threshold_deg: float = 0.04, corrector: str = "nearest-local",
) -> Evaluation:
    """The paper's comparison: per-target global vs local for campaigns, holdout for dense data, and
    "correctors": each named corrector's figures over ALL test poses (calib.correctors).

    "warnings" lists joint values or a global fit that no robot of this model can produce."""
    check_joints(poses, model)
    sv = check_solver(solver)
    names = corrector_names(corrector)
    N = check_neighbours(poses, neighbours, holdout)
    out: Evaluation
    if poses.has_targets and holdout is None:
        sol = calibrate.solve_campaign(poses, model, poses.meta.get("plate"), solver=sv)
        c = evaluation.comparison_of(sol, sigma_threshold_deg=sigma_threshold_deg).to_dict()
        ch = evaluation.campaign_correctors(poses, model, sv, names=names, sol=sol)
        glob = (c["p_global_median_mm"], c["eta_global_median_deg"])
        figures = ch.to_dict()
        out = CampaignEvaluation(
            mode="campaign", **_head(poses, model, solver, corrector, figures, ch.auto, ch.cv, glob), **c)
    else:
        H = DEFAULT_HOLDOUT if holdout is None else holdout
        h = evaluation.holdout_evaluation(poses, model, H, seed=seed, N=N, solver=sv).to_dict()
        ch = evaluation.holdout_correctors(poses, model, H, seed=seed, N=N, solver=sv, names=names)
        glob = (h["p_global_median_mm"], h["eta_global_median_deg"])
        figures = ch.to_dict()
        out = HoldoutEvaluation(
            mode="holdout", seed=seed, neighbours=N,
            **_head(poses, model, solver, corrector, figures, ch.auto, ch.cv, glob), **h)
        if poses.smr_mm is not None:
            out["rigid_body"] = metrics.rigid_summary(poses.smr_mm)
    if (drift := drift_report(poses)) is not None:
        out["drift"] = drift
    if (env := environment.for_data(poses.source)) is not None:  # a session: its weather and drift checks
        out["environment"] = env
    return out


def _head(poses: PoseSet, model: RobotModel, solver: str, corrector: str,
          figures: dict[str, CorrectorSummary], auto: str, cv: dict[str, CorrectorSummary],
          glob: tuple[float | None, float | None]) -> EvaluationHead:
    """What every evaluation holds beside its comparison or hold-out figures."""
    return EvaluationHead(source=poses.source, robot=model.name, solver=solver, corrector=corrector,
                 correctors=figures, no_repeat=no_repeat_figures(figures),
                 cross_validation=CrossValidation(auto_choice=auto, correctors=cv),
                 warnings=joint_warnings(poses, model) + fit_warnings(model.name, *glob))


def no_repeat_figures(figures: dict[str, CorrectorSummary]) -> NoRepeat:
    """The headline medians over the test poses without a repeat in training (no training pose within
    REPEAT_DEG, Eq.-10 distance) beside how many there are: a repeat of a measured pose flatters every
    corrector (global from its "global" figures, local from nearest-local's, None where not evaluated)."""
    def medians(name: str) -> tuple[float | None, float | None]:
        f = figures.get(name)
        if f is None:
            return None, None
        return f.get("eta_median_no_repeat_deg"), f.get("p_median_no_repeat_mm")
    glob = figures[registry.GLOBAL]
    (eg, pg), (el, pl) = medians(registry.GLOBAL), medians(registry.DEFAULT)
    return NoRepeat(repeat_deg=correctors.REPEAT_DEG, n=glob["n"], n_no_repeat=glob.get("n_no_repeat"),
                    eta_global_median_deg=eg, p_global_median_mm=pg, eta_local_median_deg=el,
                    p_local_median_mm=pl)


def evaluate_table(
    table: CalibrationTable, poses: PoseSet | None = None, model: RobotModel | None = None
) -> dict:
    """A table's stored quality and, given data, the errors of its global and local entries on them
    (calib.evaluation.table_on_data)."""
    out = {"mode": "table", **table_summary(table), "warnings": []}
    if poses is None:
        return out
    if model is None:
        raise UserError("evaluating a table on data needs the robot model")
    check_joints(poses, model)
    out["data"] = d = evaluation.table_on_data(table, poses, model)
    out["warnings"] = joint_warnings(poses, model) + fit_warnings(
        model.name, d["p_global_median_mm"], d["eta_global_median_deg"])
    return out


def parse_seed(text: str | None, model: RobotModel) -> np.ndarray | None:
    """--seed-deg 'q1,...,qn' (degrees) → (n,) radians: the arm configuration the poses are wanted in."""
    if text is None:
        return None
    return np.radians(vectors.parse_vector(text, model.n_joints, "--seed-deg", "joint angles q1,... deg",
                                           numbers.JOINT_LIMIT))


def seeds(q_file: np.ndarray | None, q_option: np.ndarray | None, model: RobotModel) -> np.ndarray | None:
    """The IK seeds of a correction: the POSES file's joints per pose, or --seed-deg for all (not both)."""
    if q_file is not None and q_option is not None:
        raise UserError("the poses file has joint columns: drop --seed-deg (or the columns)")
    if q_file is not None and q_file.shape[1] != model.n_joints:
        raise UserError(f"the poses file has {q_file.shape[1]} joint columns; robot model {model.name} has "
                        f"{model.n_joints} joints")
    return q_file if q_file is not None else q_option


def correct_poses(table: CalibrationTable, T_S: np.ndarray, model: RobotModel, *, choice: str = "joint",
                  ik: bool = True, corrector: str | None = None, q_seed: np.ndarray | None = None) -> dict:
    """World/sensor-frame poses → robot-frame poses (and joints) through the table.

    Returns {"corrector", "poses": one dict per pose (x_mm..rz_deg, q*_deg with IK (None where it
    failed), entry = target id or -1 for the global calibration or a field, in_domain (entry domain or
    measured region), ik_ok, and with a corrector block (every table `build` writes) the predicted
    p_pred_mm, eta_pred_deg, their 95 % bounds bound95_p_mm, bound95_eta_deg and fallback), "warnings":
    [calib.correct's warnings]}.
    q_seed: joints (n,) or (M, n) in the wanted arm configuration (a table may hold the same pose in
    several)."""
    ch = check_choice(choice)
    if corrector is not None and corrector not in registry.choices():
        raise UserError(f"--corrector {corrector!r}: one of {', '.join(registry.choices())}")
    if corrector is not None and (corrector == registry.AUTO or not registry.get(corrector).uses_entries) \
            and choice != "joint":
        raise UserError(f"--choice {choice} selects a nearest-local entry; it does not apply to --corrector "
                        f"{corrector}")
    c = correct.correct(table, T_S, model, choice=ch, ik=ik, corrector=corrector, q_seed=q_seed)
    T_R = np.asarray(c.T_R).reshape(-1, 4, 4)
    n = len(T_R)
    rv = np.degrees(se3.to_rotvec(T_R))
    entry = np.asarray(c.entry).reshape(n)
    in_domain = np.asarray(c.in_domain).reshape(n)
    q = np.degrees(np.asarray(c.q_rad).reshape(n, -1))
    ik_ok = np.asarray(c.ik_ok).reshape(n)
    ids = np.asarray(table.target_id)
    pred = _Predictions.of(c, n)
    rows = []
    for i in range(n):
        row: dict[str, float | int | bool | None] = dict(
            zip(("x_mm", "y_mm", "z_mm"), map(float, T_R[i, :3, 3]), strict=True))
        row.update(zip(("rx_deg", "ry_deg", "rz_deg"), map(float, rv[i]), strict=True))
        if ik:  # joints of a failed IK are no answer: left empty, never printed as one
            row.update({f"q{j + 1}_deg": float(v) if ik_ok[i] else None for j, v in enumerate(q[i])})
        row["entry"] = int(ids[entry[i]]) if entry[i] >= 0 else -1
        row["in_domain"] = bool(in_domain[i])
        row["ik_ok"] = bool(ik_ok[i]) if ik else None
        if pred is not None:
            row["p_pred_mm"] = _num_or_none(pred.p_mm[i])
            row["eta_pred_deg"] = _num_or_none(pred.eta_deg[i])
            row["bound95_p_mm"] = _num_or_none(pred.bound_p_mm[i])
            row["bound95_eta_deg"] = _num_or_none(pred.bound_eta_deg[i])
            row["fallback"] = bool(pred.fallback[i])
        rows.append(row)
    return {"corrector": c.corrector, "poses": rows, "warnings": [str(w) for w in c.warnings]}


@dataclass
class _Predictions:
    """A correction's predicted errors and 95 % bounds per pose (mm, deg), flat."""

    p_mm: np.ndarray
    eta_deg: np.ndarray
    bound_p_mm: np.ndarray
    bound_eta_deg: np.ndarray
    fallback: np.ndarray

    @classmethod
    def of(cls, c: correct.Correction, n: int) -> _Predictions | None:
        if c.p_pred_mm is None or c.eta_pred_rad is None or c.bound95_p_mm is None or c.fallback is None:
            return None
        be = np.full(n, np.nan) if c.bound95_eta_rad is None else np.ravel(c.bound95_eta_rad)
        return cls(np.ravel(c.p_pred_mm), np.degrees(np.ravel(c.eta_pred_rad)), np.ravel(c.bound95_p_mm),
                   np.degrees(be), np.ravel(c.fallback))


def _num_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def write_corrections(result: dict, out: Path) -> None:
    """JSON (the --json document) for a .json suffix, else CSV: x_mm..rz_deg, q*_deg, entry, in_domain,
    ik_ok, one row per pose, the header first (any CSV reader opens it; the warnings are on stderr and in
    the JSON, never inside the CSV). Written atomically."""
    if out.suffix.lower() == ".json":
        output_paths.write_checked(out, to_json(result) + "\n")
        return
    rows = result["poses"]
    cols = list(rows[0])
    lines = [",".join(cols)]
    lines += [",".join("" if r[c] is None else f"{r[c]:.9f}" if isinstance(r[c], float) else str(r[c])
                       for c in cols) for r in rows]
    output_paths.write_checked(out, "\n".join(lines) + "\n")


def load_table(path: Path) -> CalibrationTable:
    """A calibration table file (calib.table.load validates it field by field)."""
    if path.is_dir():
        raise UserError(f"{path}: is a folder, not a table file")
    if not path.exists():
        raise FileNotFoundError(f"no such table file: {path}")
    if not path.is_file():  # /dev/null, a FIFO: reading would mislead or block
        raise UserError(f"{path}: is a {output_paths.node_kind(path.stat().st_mode) or 'special file'}, "
                        "not a table file")
    return tbl.load(path)


def is_table(path: Path) -> bool:
    """Measurement data are CSV; a .json DATA argument is a calibration table (and is validated as one)."""
    return path.suffix.lower() == ".json"


def to_json(obj: object) -> str:
    """The --json document: plain types, NaN/inf as null (strict JSON, never NaN tokens)."""
    return json.dumps(report.jsonable(obj), indent=1, allow_nan=False)
