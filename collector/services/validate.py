"""`localcal validate plan | report`: the ISO 9283 pose accuracy and repeatability test (calib.iso9283) on a
cell, and offline on measured data with commanded poses. Plain functions; the CLI is
collector.cli.validate, the page collector.reporting.report_html.validation_page.

The test on a cell (plan → `localcal run` → report): the ISO cube in the base frame of a table's global
registration Y0, P1-P5 on its diagonal plane with one orientation, commanded as world poses Y0⁻¹ P_i
through the table's corrector (or, --nominal, its global calibration) with joints seeded in one arm
configuration; each cycle of each pose is one plan pose, visited in the ISO order. The report compares the
attained poses Y0 S (S from the SMR triplets on the table's plate) with P_i: the registration that
commanded the test judges it, nothing is refitted.

Data with commanded poses: the ipa-ur10 files (``Goal x … Goal yaw``: the commanded TCP pose in the
controller's base frame, m and rad roll-pitch-yaw = extrinsic x-y-z; that frame is the DH base turned 180°
about z) with the joints read back and the probe pose measured in the tracker frame.

Registration (tracker → robot base), stated in every result: the least-squares rigid transform of the
measured probe positions onto the commanded TCP positions (Kabsch; no scale), and the probe-frame → TCP
rotation as the chordal mean of the per-pose ones. A best fit on the validation data itself: it takes up
any constant offset and rotation of the robot's errors, so AP is the error beyond a rigid placement of the
robot in the cell (the usual practice when the base frame is not measured separately), and the mean
orientation deviation over all poses is zero by construction (the per-pose AP_a, AP_b, AP_c remain). The
probe's origin is taken as the TCP's: a constant offset between them in the tool frame is a constant
offset in the base frame when the orientation is held (series D), and the fit takes it up.

The table's prediction ("--table"): where the table says the robot really was at the joints read back,
C(q) T_cmd with C(q) = FK(q) X(q) X0⁻¹ FK(q)⁻¹ the base-frame displacement of the flange that the table
predicts (FK X(q) = Y0 S_pred(q): Y0 Y_k⁻¹ FK X_k for nearest-local, FK X0 E(q) for a residual field),
compared with the measurement through the same kind of registration. It assumes the commanded TCP is the
table's end effector or near it (series D's TCP: 109 mm out along the flange axis, series B's probe 93 mm).
This is the validation the data allows without commanding corrected joints, and is labelled as such.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from calib import calibrate, correctors, iso9283, se3
from calib import table as table_mod
from calib.dataset import PoseSet
from calib.kinematics import RobotModel
from calib.se3 import Array
from calib.table import CalibrationTable
from collector.errors import UserError
from collector.formats import measurements, tables

if TYPE_CHECKING:  # imported where used: the validation commands load them only when they plan
    from calib.plan import Plan
    from collector.campaign.planning import Setup

GOAL_POS = ("Goal x", "Goal y", "Goal z")
GOAL_RPY = ("Goal roll", "Goal pitch", "Goal yaw")
# the ipa-ur10 controller's base frame in the DH base frame (the data's README)
CONTROLLER_IN_DH = se3.make(Rotation.from_euler("z", 180.0, degrees=True).as_matrix(), np.zeros(3))
REPEATABILITY_NOTE = ("one cycle per pose: accuracy only; repeatability (RP) needs the same pose attained "
                      "in repeated cycles")


@dataclass(frozen=True)
class Commanded:
    """Measured data with the pose each measurement was commanded to (robot base frame, mm)."""

    poses: PoseSet  # joints read back, S = measured probe pose (sensor frame)
    T_cmd: Array  # (N, 4, 4) commanded TCP pose in the DH base frame
    source: str


@dataclass(frozen=True)
class Registration:
    """Sensor (tracker) → robot base Y, probe frame → TCP rotation W (4x4, no translation), fit rms."""

    Y: Array
    W: Array
    pos_rms_mm: float
    n_poses: int
    method: str

    def to_dict(self) -> dict:
        return {"method": self.method, "n_poses": self.n_poses, "pos_rms_mm": self.pos_rms_mm,
                "Y_sensor_to_base": _six(self.Y), "W_probe_to_tcp": _six(self.W)}


def _six(T: Array) -> dict:
    return {**dict(zip(("x_mm", "y_mm", "z_mm"), map(float, T[:3, 3]), strict=True)),
            **dict(zip(("rx_deg", "ry_deg", "rz_deg"), map(float, np.degrees(se3.to_rotvec(T))),
                       strict=True))}


# ---- reading --------------------------------------------------------------------------------------
def has_commanded(path: Path) -> bool:
    """Whether a measurement file carries commanded poses (the ipa-ur10 Goal columns)."""
    try:
        with open(path, encoding="utf-8-sig") as f:
            head = f.readline()
    except (OSError, UnicodeDecodeError):
        return False
    return all(c in head.split(";") for c in GOAL_POS + GOAL_RPY)


def read_commanded(path: Path) -> Commanded:
    """An ipa-ur10 measurement file with its Goal columns; one-line errors for anything else."""
    path = Path(path)
    if not has_commanded(path):
        raise UserError(f"{path.name}: no commanded poses (expected the ipa-ur10 columns "
                        f"{', '.join(GOAL_POS + GOAL_RPY)}); give a validation SESSION or such a file")
    poses = measurements.read_poses(path, preset="ipa-ur10")
    t = tables.read_table(path, separator=";")
    p_mm = 1000.0 * t.columns(list(GOAL_POS), ",")
    rpy = t.columns(list(GOAL_RPY), ",")
    if len(p_mm) != len(poses):
        raise UserError(f"{path.name}: {len(p_mm)} commanded poses for {len(poses)} measurements")
    G = se3.make(Rotation.from_euler("xyz", rpy).as_matrix(), p_mm)
    return Commanded(poses, CONTROLLER_IN_DH @ G, str(path))


# ---- registration ---------------------------------------------------------------------------------
def kabsch(src: Array, dst: Array) -> Array:
    """The rigid transform (4, 4) minimising Σ |T src_j − dst_j|² over points (N, 3) (no scale)."""
    cs, cd = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return se3.make(R, cd - R @ cs)


def register(T_ref: Array, S: Array) -> Registration:
    """Best-fit registration of measured poses S (sensor frame) onto reference poses T_ref (base frame):
    Y by Kabsch on the positions, W = chordal mean of (Y S_j)ᵀ T_ref_j rotations."""
    Y = kabsch(S[:, :3, 3], T_ref[:, :3, 3])
    M = (np.swapaxes((Y @ S)[:, :3, :3], -1, -2) @ T_ref[:, :3, :3]).sum(0)
    W = se3.make(se3.project_to_so3(M), np.zeros(3))
    res = se3.apply(Y, S[:, :3, 3]) - T_ref[:, :3, 3]
    return Registration(Y, W, float(np.sqrt((res ** 2).sum(-1).mean())), len(S),
                        "best fit on these poses (Kabsch on positions, chordal mean of the tool rotation)")


def attained(reg: Registration, S: Array) -> Array:
    """The measured poses as TCP poses in the base frame: Y S W."""
    return reg.Y @ S @ reg.W


# ---- what a table predicts -----------------------------------------------------------------------
def table_prediction(table: CalibrationTable, q: Array, model: RobotModel, corrector: str
                     ) -> tuple[Array, dict]:
    """C(q) (M, 4, 4): the base-frame correction of the flange pose the table predicts at joints q (the
    module docstring), and where it comes from (entries / region)."""
    table.check_model(model)
    R = model.fk(q)
    if corrector == "global":
        return np.broadcast_to(np.eye(4), R.shape).copy(), {"corrector": "global"}
    if corrector == "nearest-local":
        usable = np.flatnonzero(table.usable)
        if usable.size == 0:
            raise UserError("every entry of the table is degenerate: only its global calibration is usable")
        near = calibrate.neighbours(np.asarray(table.q_centre_rad)[usable], q, 1, exclude_self=False)
        k = usable[near[:, 0]]
        S_pred = se3.inv(np.asarray(table.Y)[k]) @ R @ np.asarray(table.X)[k]
        d = np.abs(q - np.asarray(table.q_centre_rad)[k]).sum(-1)
        lo, hi = np.asarray(table.domain_lo_rad)[k], np.asarray(table.domain_hi_rad)[k]
        inside = ((q >= lo) & (q <= hi)).all(-1)
        info = {"corrector": corrector, "entry_distance_median_deg": float(np.degrees(np.median(d))),
                "n_inside": int(inside.sum()), "inside_means": "inside the joint domain of the nearest entry"}
    else:
        state = correctors.state_of(table, model)
        if state is None or (corrector == "field" and state.field_gp is None) or (
                corrector == "field-idw" and state.field_idw is None):
            raise UserError(f"--corrector {corrector}: the table holds no state for it (build the table "
                            f"with --corrector {corrector})")
        Xq, *_, nearest = state.predict_field(corrector, q, model)
        S_pred = se3.inv(table.Y0) @ R @ Xq
        inside = state.region.inside(nearest)
        info = {"corrector": corrector, "nearest_median_deg": float(np.degrees(np.median(nearest))),
                "n_inside": int(inside.sum()), "inside_means": "inside the table's measured region "
                f"(nearest measured pose within {np.degrees(state.region.max_rad):.1f}° of joint distance)"}
    C = table.Y0 @ S_pred @ table.X0_inv @ se3.inv(R)
    return C, info


def table_corrector(table: CalibrationTable, corrector: str | None) -> str:
    """The corrector to evaluate: the one asked for, else the table's default (auto → its choice)."""
    name = corrector or table.default_corrector
    if name == "auto":
        name = table.correctors["auto"] if table.correctors else "nearest-local"
    if name not in correctors.CHOICES or name == "auto":
        names = ", ".join(c for c in correctors.CHOICES if c != "auto")
        raise UserError(f"--corrector {name!r}: one of {names}")
    return name


# ---- the result ------------------------------------------------------------------------------------
def summary(st: iso9283.PoseStatistics) -> dict:
    """Over all poses: mean, median, 95th percentile and max of AP_P; mean and std of each component."""
    ap = st.AP_P_mm
    abc = np.degrees(st.AP_abc_rad)
    out: dict[str, float | None]
    out = {"n_poses": len(ap), "AP_P_mean_mm": float(ap.mean()), "AP_P_median_mm": float(np.median(ap)),
           "AP_P_p95_mm": float(np.percentile(ap, 95)), "AP_P_max_mm": float(ap.max())}
    for m, k in enumerate("xyz"):
        v = st.AP_xyz_mm[:, m]
        out[f"AP_{k}_mean_mm"], out[f"AP_{k}_std_mm"] = float(v.mean()), _std(v)
    for m, k in enumerate("abc"):
        out[f"AP_{k}_mean_deg"], out[f"AP_{k}_std_deg"] = float(abc[:, m].mean()), _std(abc[:, m])
    out["AP_abc_max_deg"] = float(np.abs(abc).max())
    rp = st.RP_l_mm[np.isfinite(st.RP_l_mm)]
    out["RP_l_max_mm"] = float(rp.max()) if rp.size else None
    return out


def _std(v: Array) -> float | None:
    return float(np.std(v, ddof=1)) if len(v) > 1 else None


def _block(key: str, label: str, T_ref: Array, S: Array, what: str) -> dict:
    """One column of the result: registration, summary and per-pose figures of one cycle per pose."""
    reg = register(T_ref, S)
    st = iso9283.pose_statistics(T_ref, attained(reg, S)[:, None])
    return {"key": key, "label": label, "what": what, "registration": reg.to_dict(), "summary": summary(st),
            **st.to_dict([str(i) for i in range(len(S))])}


def offline_report(data: Commanded, model: RobotModel, table: CalibrationTable | None = None,
                   corrector: str | None = None, table_path: str = "") -> dict:
    """The ISO 9283 figures of measured data as run (nominal) and, with a table, as the table predicts."""
    poses = data.poses
    blocks = [_block("nominal", "nominal (as run)", data.T_cmd, poses.S,
                     "commanded TCP pose vs the measured pose, after the registration stated")]
    notes = [REPEATABILITY_NOTE]
    if table is not None:
        name = table_corrector(table, corrector)
        C, info = table_prediction(table, poses.q_rad, model, name)
        blk = _block("table", f"predicted by the table ({name})", C @ data.T_cmd, poses.S,
                     "where the table says the robot was at the joints read back, vs the measurement, after "
                     "the same kind of registration: the prediction at the joints as run, not a run with "
                     "corrected joints")
        blk.update(table=table_path, **info)
        blocks.append(blk)
        out_n = len(poses) - info.get("n_inside", len(poses))
        if out_n:
            notes.append(f"{out_n} of {len(poses)} poses are not {info['inside_means']}: there the table's "
                         "prediction is an extrapolation, not a validation of it")
    return {"kind": "offline", "source": data.source, "robot": model.name, "n_poses": len(poses), "cycles": 1,
            "frame": FRAME, "formulas": FORMULAS, "notes": notes, "blocks": blocks,
            "software": {"name": "localcal", "version": table_mod.software_version()}}


FRAME = "robot base (the model's DH base frame); angles about its x, y, z axes"
FORMULAS = {
    "AP_P": "sqrt(AP_x² + AP_y² + AP_z²), (AP_x, AP_y, AP_z) = mean attained position − commanded position",
    "AP_abc": "mean of rotvec(R_attained R_commandedᵀ): small angles about the base x, y, z axes",
    "RP_l": "l̄ + 3 S_l, l_j = |attained_j − mean attained|, S_l = sqrt(Σ (l_j − l̄)² / (n − 1))",
    "RP_abc": "± 3 S_a (S_b, S_c): sample standard deviation of the angles over the n cycles",
}


# ---- the test plan (localcal validate plan) --------------------------------------------------------
PLAN_KIND = "iso9283"
AUTO_EDGES_MM = (1000.0, 800.0, 600.0, 500.0, 400.0, 300.0, 200.0, 150.0, 100.0)


@dataclass(frozen=True)
class TestPoses:
    """The five ISO poses: end-effector poses in the base frame of the table's global registration (Y0),
    the same poses in the sensor (world) frame, and the joints that command them."""

    T_base: Array  # (5, 4, 4)
    T_world: Array  # (5, 4, 4) = Y0⁻¹ T_base
    q_rad: Array  # (5, n)
    ik_ok: np.ndarray  # (5,)
    mode: str  # nominal | corrected
    corrector: str  # global for nominal
    in_domain: np.ndarray  # (5,) inside an entry's domain (nearest-local) or the measured region (fields)
    p_pred_mm: Array  # (5,) the corrector's predicted position error (NaN without a corrector block)
    bound95_p_mm: Array  # (5,) its 95 % bound


def anchor(table: CalibrationTable) -> tuple[Array, Array, Array]:
    """The default place of the cube: the measured target nearest the middle (median) of all of them, in
    the table's base frame: its position (3,), orientation (3, 3) and joints (n,) (the seed, so the test
    runs in the arm configuration the table measured there)."""
    T = table.Y0 @ np.asarray(table.S_target)
    usable = np.flatnonzero(table.usable) if np.any(table.usable) else np.arange(len(T))
    p = T[usable, :3, 3]
    k = usable[np.argmin(np.linalg.norm(p - np.median(p, axis=0), axis=1))]
    return T[k, :3, 3], T[k, :3, :3], np.asarray(table.q_centre_rad)[k]


def solve_joints(table: CalibrationTable, model: RobotModel, T_base: Array, corrector: str,
                 q_seed: Array | None = None) -> TestPoses:
    """Joints for the poses through the table's corrector ('global': the robot's own model and the global
    registration), all seeded in one arm configuration: P1's (from q_seed or the table's nearest entry)."""
    from calib import correct

    T_world = se3.inv(table.Y0) @ T_base
    first = correct.correct(table, T_world[:1], model, corrector=corrector, ik=True, q_seed=q_seed)
    seed = np.asarray(first.q_rad)[0]
    c = correct.correct(table, T_world, model, corrector=corrector, ik=True,
                        q_seed=np.broadcast_to(seed, (len(T_base), model.n_joints)))
    return TestPoses(T_base, T_world, np.asarray(c.q_rad), np.asarray(c.ik_ok, dtype=bool),
                     "nominal" if corrector == "global" else "corrected", corrector,
                     np.asarray(c.in_domain, dtype=bool).reshape(len(T_base)), _or_nan(c.p_pred_mm, 5),
                     _or_nan(c.bound95_p_mm, 5))


def _num(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _or_nan(a: Array | None, n: int) -> Array:
    return np.full(n, np.nan) if a is None else np.asarray(a, dtype=float).reshape(n)


def cycle_plan(model: RobotModel, tp: TestPoses, cycles: int, *, speed_deg_s: float = 20.0,
               accel_deg_s2: float = 40.0, settle_s: float = 0.3, samples: int = 50,
               envelope_margin_deg: float = 2.0, extra: dict | None = None) -> Plan:
    """The campaign plan of the test: ISO poses P1..P5 as targets 1..5, each cycle of a pose its own plan
    pose (fiducial = cycle, offset 0: the engine records a pose once), visited cycle by cycle in the ISO
    order P1, P5, P4, P3, P2, so every pose is approached from the same pose each cycle."""
    from calib import plan as cplan

    n = model.n_joints
    plan = cplan.build_plan(
        model, tp.q_rad, np.arange(1, 6), np.zeros((cycles - 1, n)), "target", pattern="iso9283-cycles",
        speed_rad_s=np.radians(speed_deg_s), accel_rad_s2=np.radians(accel_deg_s2), settle_s=settle_s,
        samples=samples, envelope_margin_rad=np.radians(envelope_margin_deg), optimize=False, extra=extra)
    seq = iso9283.cycle_sequence(cycles)  # ISO pose index per visit
    cyc = np.repeat(np.arange(cycles), 5)
    vp = seq * cycles + cyc  # build_plan numbers target k's cycle c as pose k * cycles + c
    vh: list[tuple[int, ...]] = [cplan.HOLDERS] * len(vp)
    est = cplan.estimate(plan.q_rad, vp, vh, speed_rad_s=plan.speed_rad_s, accel_rad_s2=plan.accel_rad_s2,
                         settle_s=settle_s, samples=samples, smr_move_s=0.0)
    from dataclasses import replace

    return replace(plan, visit_pose=vp, visit_holders=vh, estimate=est)


def check_plan(plan: Plan, model: RobotModel, setup: Setup, link_radius_mm: float) -> dict:
    """Every pre-motion check of a campaign plan (joint limits, configuration, visibility, planes,
    self-collision, the joint paths in visit order) on the test's poses, as plan.checks; the checks'
    inputs are recorded in the plan (check_setup) so that `run` re-checks it as it does any plan."""
    from calib import plan_checks
    from collector.campaign import planning

    cs = planning.CheckSetup.of(setup, planning.Options(link_radius_mm=link_radius_mm))
    plan.check_setup = cs.to_json()
    return plan_checks.checks_json(planning.plan_checks_of(model, plan, cs))


def plan_failures(checks: dict) -> list[str]:
    return [f"{name}: {c.get('detail', '')}" for name, c in checks.items() if not c.get("ok", True)]


def make_test(table: CalibrationTable, model: RobotModel, centre_mm: Array | None, edge_mm: float | None,
              R: Array | None, plane: str, corrector: str, q_seed: Array | None, setup: Setup,
              link_radius_mm: float) -> tuple[TestPoses, float, Array, dict]:
    """The test poses of a given cube, or (edge None) the largest cube of AUTO_EDGES_MM about the centre
    whose poses all have joints and pass every check; centre, orientation and seed default to anchor's.
    Returns the poses, the edge, the centre and the checks of one cycle."""
    c0, R0, q0 = anchor(table)
    centre = c0 if centre_mm is None else np.asarray(centre_mm, dtype=float)
    R = R0 if R is None else R
    q_seed = q0 if q_seed is None else q_seed
    for edge in (AUTO_EDGES_MM if edge_mm is None else (edge_mm,)):
        tp = solve_joints(table, model, iso9283.cube_poses(centre, edge, R, plane), corrector, q_seed)
        ok = bool(tp.ik_ok.all())
        checks = check_plan(cycle_plan(model, tp, 1), model, setup, link_radius_mm) if ok else {}
        if tp.ik_ok.all() and not plan_failures(checks):
            return tp, edge, centre, checks
        if edge_mm is not None:
            return tp, edge, centre, checks
    raise UserError(f"--cube auto: no cube of {AUTO_EDGES_MM[-1]:g} mm or more about ({centre[0]:.0f}, "
                    f"{centre[1]:.0f}, {centre[2]:.0f}) mm has joints for all five poses passing every check")


@dataclass(frozen=True)
class TestPlan:
    """A planned ISO test: the campaign plan (checks attached), its poses, cube edge and centre."""

    plan: Plan
    poses: TestPoses
    edge_mm: float
    centre_mm: Array
    failures: list[str]


def plan_test(table: CalibrationTable, model: RobotModel, corrector: str, setup: Setup, *, cycles: int,
              table_path: str = "", centre_mm: Array | None = None, edge_mm: float | None = None,
              R: Array | None = None, plane: str = iso9283.DEFAULT_PLANE, q_seed: Array | None = None,
              speed_deg_s: float = 20.0, accel_deg_s2: float = 40.0, settle_s: float = 0.3,
              samples: int = 50) -> TestPlan:
    """The ISO test's plan ('global': nominal): the cube (auto when edge_mm is None), its poses through the
    corrector, `cycles` cycles in the ISO order, every campaign check run and recorded (failures listed;
    the caller decides whether to write it). One-line error when a pose has no joints."""
    link = setup.view.link_radius_mm if setup.view is not None else 60.0
    tp, edge, c, _ = make_test(table, model, centre_mm, edge_mm, R, plane, corrector, q_seed, setup, link)
    if not tp.ik_ok.all():
        bad = ", ".join(f"P{i + 1}" for i in np.flatnonzero(~tp.ik_ok))
        raise UserError(f"no joints for {bad} in the seed's arm configuration: choose another cube")
    extra = validation_extra(tp, table, table_path, c, edge, plane, cycles) | setup.info
    plan = cycle_plan(model, tp, cycles, speed_deg_s=speed_deg_s, accel_deg_s2=accel_deg_s2,
                      settle_s=settle_s, samples=samples, extra=extra)
    plan.checks = check_plan(plan, model, setup, link)
    return TestPlan(plan, tp, edge, c, plan_failures(plan.checks))


def validation_extra(tp: TestPoses, table: CalibrationTable, table_path: str, centre: Array, edge: float,
                     plane: str, cycles: int) -> dict:
    """plan.extra["validation"]: what `validate report SESSION` needs (commanded poses, registration)."""
    six = lambda T: [*map(float, T[:3, 3]), *map(float, np.degrees(se3.to_rotvec(T)))]  # noqa: E731
    return {"validation": {
        "kind": PLAN_KIND, "mode": tp.mode, "corrector": tp.corrector, "table": table_path,
        "cycles": cycles, "cube": {"centre_mm": list(map(float, centre)), "edge_mm": float(edge),
                                   "plane": plane, "fraction": iso9283.CORNER_FRACTION},
        "poses_base": [six(T) for T in tp.T_base], "poses_world": [six(T) for T in tp.T_world],
        "in_domain": [bool(x) for x in tp.in_domain],
        "p_pred_mm": [_num(x) for x in tp.p_pred_mm], "bound95_p_mm": [_num(x) for x in tp.bound95_p_mm],
        "Y0": six(table.Y0), "X0": six(table.X0), "plate": table.plate,
        "units": "x_mm, y_mm, z_mm, rx_deg, ry_deg, rz_deg (rotation vector); base = the table's Y0 frame",
    }}


# ---- a recorded test (validate report SESSION) -------------------------------------------------------
def _from_six(v: object) -> Array:
    a = np.asarray(v, dtype=float).reshape(-1, 6)
    return se3.from_rotvec(np.radians(a[:, 3:]), a[:, :3])


def session_block(folder: Path) -> dict:
    """One recorded ISO test: per pose P1-P5 over its cycles, attained = Y0 S (the table's registration,
    the same one that commanded it), S from the SMR triplets on the table's plate geometry."""
    from calib import triplet
    from calib.plan import HOLDERS
    from collector.campaign import session

    s = session.Session.open(folder)
    v = s.plan.extra.get("validation")
    if not isinstance(v, dict) or v.get("kind") != PLAN_KIND:
        raise UserError(f"{folder}: not an ISO 9283 validation session (plan one with `localcal validate "
                        "plan`)")
    rec = s.read()
    poses = s.complete_poses(rec)
    if not poses:
        raise UserError(f"{folder}: no complete pose recorded yet (run `localcal run` on it)")
    P = np.array([[rec.state.smr[(p, h)]["point_mm"] for h in HOLDERS] for p in poses], dtype=float)
    plate = (triplet.PlateGeometry.from_dict(v["plate"]) if v.get("plate")
             else triplet.PlateGeometry.from_measurements(P))
    S, _ = triplet.register(plate, P)
    cycles = int(v["cycles"])
    T_att = np.full((5, cycles, 4, 4), np.nan)
    idx = np.array(poses)
    T_att[s.plan.target[idx] - 1, s.plan.fiducial[idx]] = _from_six(v["Y0"])[0] @ S
    T_cmd = _from_six(v["poses_base"])
    missing = int(np.isnan(T_att[..., 0, 0]).sum())
    st = iso9283.pose_statistics(T_cmd, T_att)
    nominal = v["mode"] == "nominal"
    label = "nominal" if nominal else f"corrected ({v['corrector']})"
    how = "the robot's model and the global registration" if nominal else f"the table's {v['corrector']}"
    reg = {"method": "the table's global registration Y0 (not refitted)", "n_poses": len(poses),
           "pos_rms_mm": float("nan"), "Y_sensor_to_base": _six(_from_six(v["Y0"])[0]),
           "W_probe_to_tcp": _six(np.eye(4))}
    return {"key": v["mode"], "label": label, "session": str(folder), "cycles": cycles,
            "robot": s.plan.robot.get("name", ""),
            "missing_cycles": missing,
            "what": f"commanded through {how}, {cycles} cycles in the ISO order P1, P5, P4, P3, P2",
            "registration": reg,
            "cube": v["cube"], "in_domain": v.get("in_domain", [True] * 5), "summary": summary(st),
            "p_pred_mm": v.get("p_pred_mm"), "bound95_p_mm": v.get("bound95_p_mm"),
            "prediction": _prediction(v),
            **st.to_dict()}


def _prediction(v: dict) -> dict:
    """Median predicted position error and 95 % bound over P1-P5 when the plan's corrector gave them."""
    out = {}
    for k in ("p_pred_mm", "bound95_p_mm"):
        x = np.array([np.nan if e is None else e for e in v.get(k) or []], dtype=float)
        out[f"{k[:-3]}_median_mm"] = float(np.median(x)) if x.size and np.isfinite(x).all() else None
    return out


def session_report(folders: list[Path], robot: str) -> dict:
    """One or more recorded ISO tests side by side (e.g. nominal and corrected on the same cube)."""
    blocks = [session_block(f) for f in folders]
    robot = robot or blocks[0]["robot"]
    notes = [f"{b['label']}: {b['missing_cycles']} cycle(s) missing (skipped or not yet run)"
             for b in blocks if b["missing_cycles"]]
    for b in blocks:
        out = [f"P{i + 1}" for i, ok in enumerate(b["in_domain"]) if not ok]
        if out and b["key"] == "corrected":
            notes.append(f"{b['label']}: {', '.join(out)} outside the table's domain when planned (nearest-"
                         "local: the global calibration was used there; fields: extrapolated)")
    if any(b["cycles"] < 2 for b in blocks):
        notes.append(REPEATABILITY_NOTE)
    cubes = {json_key(b["cube"]) for b in blocks}
    if len(cubes) > 1:
        notes.append("the sessions test different cubes: compare their figures with care")
    return {"kind": "session", "source": ", ".join(str(f) for f in folders), "robot": robot,
            "n_poses": 5, "cycles": max(b["cycles"] for b in blocks), "frame": "robot base of the table's "
            "global registration (Y0); angles about its x, y, z axes", "formulas": FORMULAS, "notes": notes,
            "blocks": blocks, "software": {"name": "localcal", "version": table_mod.software_version()}}


def json_key(d: dict) -> str:
    import json

    return json.dumps(d, sort_keys=True)
