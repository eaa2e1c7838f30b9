"""The services behind `localcal plan | teach`: targets files, patterns, the tracker's setup, the checks,
writing the plan into a session folder and the dry-run report. No typer here; the demo calls
`sample_plan` directly. Errors are UserError/ValueError lines naming the file, line and field.

Files (degrees, mm; the unit is in every column name):
- TARGETS.csv: header ``target,q1_deg,...,qN_deg`` (N = the robot's joints), one target per row; target
  ids are unique integers. `teach` appends to it (creating it with the header), one row per Enter,
  refusing joints within DUPLICATE_TOL_DEG of a row already there.
- Pattern file (--pattern FILE.csv): header ``q1_deg,...,qN_deg``, one fiducial's joint offset from its
  target per row (at least two rows, none all zero, no repeats).
  collector/formats/presets/patterns/ has examples.
- The plan: SESSION/plan.json (calib.plan, schema "localcal.plan"), with the inputs of its checks in
  `check_setup` so that `verify_plan` re-runs every check from the file alone before any motion.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calib import plan as cplan
from calib import plan_checks, se3
from calib.errors import InputError
from calib.kinematics import RobotModel
from calib.plan import PLAN_FILE, Plan
from calib.plan_checks import Plane
from calib.visibility import TrackerView
from collector.errors import UserError
from collector.formats import numbers, tables, text_files, vectors
from collector.formats import plate as plate_files
from drivers.base import MotionLimits, Robot, TrackerMode
from drivers.sim.cell import CellConfig, rpy_matrix

PATTERN_DIR = Path(__file__).resolve().parent.parent / "formats" / "presets" / "patterns"
_CAPS = MotionLimits(np.zeros(1), np.zeros(1))  # the guard's default speed/acceleration caps
MAX_SPEED_DEG_S = float(np.degrees(_CAPS.max_speed_rad_s))
MAX_ACCEL_DEG_S2 = float(np.degrees(_CAPS.max_accel_rad_s2))
PROBES = tuple(TrackerMode)  # --probe: what the tracker measures (3d SMRs, a 6dof probe)
SELECTION_MARGIN_DEG = 2.0  # sample_plan keeps targets visible with this much acceptance angle to spare


@dataclass
class Setup:
    """Where the tracker is and what it looks at: the inputs of the visibility checks."""

    view: TrackerView | None
    holders_mm: np.ndarray | None  # (3, 3) holder centres, flange frame
    facing: np.ndarray  # (3,) SMR aperture axis, flange frame
    info: dict = field(default_factory=dict)  # provenance for plan.extra
    planes: list[Plane] = field(default_factory=list)  # the cell's floor, tables, walls (not the mounting)


@dataclass
class Options:
    """Motion, measurement and check settings of a plan (degrees and seconds as named)."""

    order: str = "target"
    speed_deg_s: float = 20.0
    accel_deg_s2: float = 40.0
    settle_s: float = 0.3
    samples: int = 50
    sample_rate_hz: float = cplan.DEFAULT_SAMPLE_RATE_HZ
    smr_move_s: float = cplan.DEFAULT_SMR_MOVE_S
    smrs: int = 1  # 1: one SMR the operator moves between holders; 3: one in each holder, no moves
    envelope_margin_deg: float = 2.0
    link_radius_mm: float = 60.0
    mount_clearance_mm: float = plan_checks.MOUNT_CLEARANCE_MM  # capsules over the mounting plane
    path_step_deg: float = plan_checks.PATH_STEP_DEG
    optimize: bool = True
    start_deg: list[float] | None = None
    probe: TrackerMode | str = TrackerMode.POINT_3D  # 3d: SMRs in the holders; 6dof: a probe, one per pose
                                                     # (a word from the CLI: capped() makes it a TrackerMode)
    tool_mm: list[float] | None = None  # 6dof: probe frame -> end-effector frame [x, y, z, rx, ry, rz deg]
    drift_check: str | None = None  # every:N-targets | every:M-min
    reference_deg: list[float] | None = None  # the drift checks' reference pose (default: the first pose)
    drift_nest_mm: list[float] | None = None  # or a fixed nest SMR (tracker frame): no motion for it
    drift_tol_rms_mm: float = cplan.DRIFT_TOL_RMS_MM
    drift_tol_max_mm: float = cplan.DRIFT_TOL_MAX_MM
    warnings: list[str] = field(default_factory=list)

    def capped(self) -> Options:
        """Speed and acceleration within the guard's caps (drivers.base.MotionLimits); a warning if cut."""
        if self.smrs not in (1, 3):
            raise UserError(f"smrs must be 1 (one hand-moved SMR, --smr manual) or 3 (one in each holder, "
                            f"--smr auto), got {self.smrs}")
        if self.order not in cplan.ORDERS:
            raise UserError(f"--order must be one of {', '.join(cplan.ORDERS)}, got {self.order!r}")
        for name, val in (("--speed-deg-s", self.speed_deg_s), ("--accel-deg-s2", self.accel_deg_s2),
                          ("--sample-rate-hz", self.sample_rate_hz), ("path step", self.path_step_deg)):
            if not (np.isfinite(val) and val > 0):
                raise UserError(f"{name} must be > 0, got {val}")
        if self.speed_deg_s > MAX_SPEED_DEG_S:
            self.warnings.append(f"--speed-deg-s {self.speed_deg_s:g} capped to the robot guard's "
                                 f"{MAX_SPEED_DEG_S:.1f} deg/s")
            self.speed_deg_s = MAX_SPEED_DEG_S
        if self.accel_deg_s2 > MAX_ACCEL_DEG_S2:
            self.warnings.append(f"--accel-deg-s2 {self.accel_deg_s2:g} capped to the robot guard's "
                                 f"{MAX_ACCEL_DEG_S2:.1f} deg/s²")
            self.accel_deg_s2 = MAX_ACCEL_DEG_S2
        if not (np.isfinite(self.mount_clearance_mm) and 0 <= self.mount_clearance_mm <= 1e5):
            raise UserError(f"--mount-clearance-mm must be 0..100000, got {self.mount_clearance_mm}")
        if self.probe not in PROBES:
            raise UserError(f"--probe must be one of {', '.join(PROBES)}, got {self.probe!r}")
        self.probe = TrackerMode(self.probe)
        if self.tool_mm is not None and self.probe is not TrackerMode.POSE_6DOF:
            raise UserError("--tool-mm declares a 6DoF probe's tool offset: give it with --probe 6dof")
        if self.probe is TrackerMode.POSE_6DOF and self.order != "target":
            raise UserError("--order holder moves one SMR between holders: a 6DoF probe plan has no holders")
        if self.drift_check is not None:
            try:
                cplan.parse_drift_every(self.drift_check)
            except ValueError as exc:
                raise UserError(str(exc)) from None
            if self.probe is TrackerMode.POINT_3D and self.smrs == 1 and self.drift_nest_mm is None:
                raise UserError("drift checks re-measure the three SMRs at the reference pose: they need "
                                "--smr auto (or --probe 6dof, or a nest: --drift-nest)")
        if self.drift_nest_mm is not None and (self.drift_check is None or self.reference_deg is not None):
            raise UserError("--drift-nest is the drift checks' reference: give it with --drift-check, "
                            "instead of --reference-pose")
        if not (self.drift_tol_rms_mm > 0 and self.drift_tol_max_mm > 0):
            raise UserError("--drift-tol-mm must be > 0")
        return self

    def probe_entry(self) -> dict:
        """The plan's `probe` entry: {} for SMRs."""
        if self.probe != TrackerMode.POSE_6DOF:
            return {}
        tool = {"tool_mm": list(map(float, self.tool_mm))} if self.tool_mm else {}
        return {"kind": TrackerMode.POSE_6DOF.value, **tool}


def smr_count(mode: str) -> int:
    """--smr manual | auto (the engine's modes) as the number of SMRs on the plate: 1 or 3."""
    counts = {"manual": 1, "auto": 3}
    if mode not in counts:
        raise UserError(f"--smr must be manual or auto, got {mode!r}")
    return counts[mode]


# ---- inputs ---------------------------------------------------------------------------------------
def joint_header(n: int) -> list[str]:
    return [f"q{i + 1}_deg" for i in range(n)]


def read_targets(path: Path, n_joints: int, separator: str = ",", decimal: str = ".",
                 ) -> tuple[np.ndarray, np.ndarray]:
    """TARGETS.csv → (ids (K,), joints (K, n) rad); a wrong header or value is one line with file:line."""
    table = _read_csv(path, separator, decimal)
    want = ["target", *joint_header(n_joints)]
    if table.header != want:
        raise UserError(f"{table.where(1)}: header must be {','.join(want)} (joint space, degrees, "
                        f"{n_joints} joints), got {','.join(table.header)}")
    ids = table.column("target", integer=True)
    q = table.columns(joint_header(n_joints), decimal)
    seen: dict[int, int] = {}
    for i, line in zip(ids, table.lines, strict=True):
        if int(i) in seen:
            raise UserError(f"{table.where(line)}: target {int(i)} repeats (first on line {seen[int(i)]})")
        seen[int(i)] = line
    return ids.astype(int), np.radians(q)


def _read_csv(path: Path, separator: str, decimal: str) -> tables.Table:
    """A targets or pattern CSV; a header split by another separator says which `plan` option reads it."""
    tables.check_layout(separator, decimal)
    path = Path(path)
    lines = [ln for ln in text_files.read_text(path).splitlines()
             if ln.strip() and not ln.lstrip().startswith("#")]
    if lines and separator not in lines[0]:
        other = next((c for c in (";", "\t", ",", "|") if c != separator and c in lines[0]), None)
        if other is not None:
            raise UserError(f"{path.name}: the header is split by {other!r}, not by {separator!r}: give "
                            f"`plan --separator {other!r}` (and --decimal ',' for decimal commas)")
    return tables.read_table(path, separator)


def read_pattern(path: Path, n_joints: int, separator: str = ",", decimal: str = ".") -> np.ndarray:
    """A pattern file → offsets (F, n) rad."""
    table = _read_csv(path, separator, decimal)
    want = joint_header(n_joints)
    if table.header != want:
        raise UserError(f"{table.where(1)}: pattern header must be {','.join(want)} (joint offsets in "
                        f"degrees, one fiducial per row), got {','.join(table.header)}")
    offs = table.columns(want, decimal)
    for k, line in enumerate(table.lines):
        if not np.any(offs[k]):
            raise UserError(f"{table.where(line)}: an all-zero offset is the target itself (fiducial 0)")
        if k and np.any(np.all(offs[:k] == offs[k], axis=1)):
            raise UserError(f"{table.where(line)}: this offset repeats an earlier row")
    if len(offs) < 2:
        raise UserError(f"{table.where()}: a pattern needs at least two fiducials (a local calibration "
                        "needs three poses with the target)")
    return np.radians(offs)


def resolve_pattern(pattern: str | None, n_joints: int, separator: str = ",", decimal: str = "."
                    ) -> tuple[str, np.ndarray]:
    """(name, offsets rad): a built-in pattern, a shipped pattern name, or a pattern file."""
    name = pattern or cplan.default_pattern(n_joints)
    if name in cplan.PATTERNS:
        try:
            return name, cplan.pattern_offsets(name, n_joints)
        except ValueError as exc:
            raise UserError(f"--pattern {exc}") from None
    path = Path(name)
    if not path.exists() and (PATTERN_DIR / f"{name}.csv").is_file():
        path = PATTERN_DIR / f"{name}.csv"
    if not path.exists():
        raise UserError(f"--pattern {name!r}: not {' or '.join(cplan.PATTERNS)} nor a pattern file")
    return path.name, read_pattern(path, n_joints, separator, decimal)


def parse_numbers(text: str, n: int, option: str, unit: str,
                  limit: tuple[float, str] = numbers.POS_LIMIT) -> np.ndarray:
    """'a,b,c' → (n,) floats through the one CLI vector parser (collector.formats.vectors), or a one-line
    error naming the option, the count and the unit."""
    return vectors.parse_vector(text, n, option, unit, limit)


def read_plate_holders(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """The plate file of the offline commands (collector.formats.plate: JSON or TOML ``holders_mm``,
    collinear holders refused), read as holder centres in the FLANGE frame (for planning the plate's frame
    is the flange's), and the optional ``smr_facing`` (SMR aperture axis, flange frame; flange z by
    default)."""
    h = plate_files.read_holders(path, "for planning needs")
    return h.holders_mm, h.smr_facing


def setup_from_cell(cfg: CellConfig, source: str = "cell") -> Setup:
    """The simulated cell's tracker, acceptance limits and plate."""
    view = TrackerView(np.asarray(cfg.tracker_position_mm, dtype=float), cfg.acceptance_half_angle_deg,
                       cfg.min_range_mm, cfg.max_range_mm, cfg.link_radius_mm, cfg.los_clearance_mm)
    planes = [Plane.from_json(d, f"{source}: [[planes]] {k + 1}") for k, d in enumerate(cfg.planes)]
    for pl in planes:
        if pl.height_mm(view.tracker_mm) <= 0:
            raise UserError(f"{source}: the tracker at {view.tracker_mm.tolist()} mm is behind plane "
                            f"{pl.name!r}: its normal must point to the robot's (and the tracker's) side")
    R = rpy_matrix(np.radians(cfg.tracker_rpy_deg))  # the tracker pose as --tracker-pose gives it
    pose = [*map(float, cfg.tracker_position_mm), *np.degrees(se3.rotvec_of(R)).tolist()]
    return Setup(view, np.asarray(cfg.holders_mm, dtype=float), np.asarray(cfg.smr_facing, dtype=float),
                 {"cell": source, "tracker_position_mm": list(map(float, cfg.tracker_position_mm)),
                  "tracker_pose": pose}, planes)


def resolve_setup(
    cell: Path | None = None, tracker_pose: str | None = None, plate: Path | None = None,
    acceptance_deg: float | None = None, link_radius_mm: float | None = None, default_cell: bool = False,
) -> Setup:
    """The tracker setup from --cell or --tracker-pose 'x,y,z,rx,ry,rz' (mm, rotation vector deg, the
    tracker frame in the robot base; else the shipped cell's if default_cell, else none), and the plate
    from --plate (else the cell's or the shipped one)."""
    if cell is not None and tracker_pose is not None:
        raise UserError("give either --cell or --tracker-pose, not both")
    if cell is not None or (default_cell and tracker_pose is None):
        s = setup_from_cell(CellConfig.load(cell), str(cell) if cell else "default cell")
    else:
        default = CellConfig.default()
        s = Setup(None, np.asarray(default.holders_mm, dtype=float), np.array([0.0, 0.0, 1.0]),
                  {"plate": "shipped default cell's plate"})
        if tracker_pose is not None:
            v = parse_numbers(tracker_pose, 6, "--tracker-pose", "x,y,z mm, rx,ry,rz deg")
            numbers.check_range(v[3:], f"--tracker-pose {tracker_pose!r}", numbers.ANGLE_LIMIT)
            Y = se3.from_rotvec(np.radians(v[3:]), v[:3])
            s.view = TrackerView(Y[:3, 3])
            s.info["tracker_pose"] = v.tolist()
    if plate is not None:
        s.holders_mm, facing = read_plate_holders(plate)
        s.facing = s.facing if facing is None else facing
        s.info["plate"] = str(plate)
    if s.view is not None and (acceptance_deg is not None or link_radius_mm is not None):
        tv = s.view
        acc = tv.acceptance_half_angle_deg if acceptance_deg is None else acceptance_deg
        rad = tv.link_radius_mm if link_radius_mm is None else link_radius_mm
        try:
            s.view = TrackerView(tv.tracker_mm, acc, tv.min_range_mm, tv.max_range_mm, rad,
                                 tv.los_clearance_mm)
        except ValueError as exc:
            raise UserError(f"--acceptance-deg/--link-radius-mm: {exc}") from None
    return s


# ---- building and checking ---------------------------------------------------------------------------
@dataclass(frozen=True)
class CheckSetup:
    """Everything the checks of a plan run with; a plan file's `check_setup` (degrees and mm)."""

    view: TrackerView | None
    holders_mm: np.ndarray | None
    facing: np.ndarray
    planes: tuple[Plane, ...]
    link_radius_mm: float = 60.0
    min_dexterity: float = plan_checks.MIN_DEXTERITY
    path_step_deg: float = plan_checks.PATH_STEP_DEG
    envelope_margin_deg: float = 2.0
    start_deg: tuple[float, ...] | None = None

    @classmethod
    def of(cls, setup: Setup, opts: Options) -> CheckSetup:
        """The checks' inputs of a setup and options: the mounting plane first, then the cell's planes."""
        planes = (plan_checks.mounting_plane(opts.mount_clearance_mm), *setup.planes)
        return cls(setup.view, setup.holders_mm, np.asarray(setup.facing, dtype=float), planes,
                   float(opts.link_radius_mm), plan_checks.MIN_DEXTERITY, float(opts.path_step_deg),
                   float(opts.envelope_margin_deg), None if opts.start_deg is None else tuple(opts.start_deg))

    @property
    def start_rad(self) -> np.ndarray | None:
        return None if self.start_deg is None else np.radians(self.start_deg)

    def to_json(self) -> dict:
        v = self.view
        return {
            "tracker": None if v is None else {
                "position_mm": v.tracker_mm.tolist(),
                "acceptance_half_angle_deg": v.acceptance_half_angle_deg,
                "min_range_mm": v.min_range_mm, "max_range_mm": v.max_range_mm,
                "link_radius_mm": v.link_radius_mm, "los_clearance_mm": v.los_clearance_mm},
            "holders_mm": None if self.holders_mm is None else np.asarray(self.holders_mm, float).tolist(),
            "smr_facing": self.facing.tolist(), "link_radius_mm": self.link_radius_mm,
            "min_dexterity": self.min_dexterity, "path_step_deg": self.path_step_deg,
            "envelope_margin_deg": self.envelope_margin_deg,
            "start_deg": None if self.start_deg is None else list(self.start_deg),
            "planes": [p.to_json() for p in self.planes],
        }

    @classmethod
    def from_json(cls, d: dict, n_joints: int, where: str = "check_setup") -> CheckSetup:
        """Read a plan's check_setup; anything missing or malformed is one ValueError line."""
        def num(x: Any, what: str, lo: float = 0.0) -> float:  # checked here: any JSON value may come
            if not plan_checks._is_number(x) or x < lo:
                raise InputError(f"{where}.{what} must be a number >= {lo:g}, got {x!r}")
            return float(x)

        def arr(x: object, shape: tuple[int, ...], what: str) -> np.ndarray:
            try:
                a = np.asarray(x, dtype=float)
            except (TypeError, ValueError):
                a = np.full(1, np.nan)
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise InputError(f"{where}.{what} must be {' x '.join(map(str, shape))} numbers")
            return a

        need = ("tracker", "holders_mm", "smr_facing", "link_radius_mm", "min_dexterity", "path_step_deg",
                "envelope_margin_deg", "start_deg", "planes")
        missing = [k for k in need if k not in d]
        if missing:
            raise InputError(f"{where} lacks {', '.join(missing)}")
        t = d["tracker"]
        view = None
        if t is not None:
            if not isinstance(t, dict):
                raise InputError(f"{where}.tracker must be an object or null")
            try:
                view = TrackerView(arr(t.get("position_mm"), (3,), "tracker.position_mm"),
                                   *(num(t.get(k), f"tracker.{k}") for k in (
                                       "acceptance_half_angle_deg", "min_range_mm", "max_range_mm",
                                       "link_radius_mm", "los_clearance_mm")))
            except ValueError as exc:
                raise InputError(exc if str(exc).startswith(where) else f"{where}.tracker: {exc}") from None
        holders = None if d["holders_mm"] is None else arr(d["holders_mm"], (3, 3), "holders_mm")
        planes = d["planes"]
        if not isinstance(planes, list):
            raise InputError(f"{where}.planes must be a list")
        step = num(d["path_step_deg"], "path_step_deg")
        if not 0 < step <= 10:
            raise InputError(f"{where}.path_step_deg must be in (0, 10], got {step:g}")
        start = (None if d["start_deg"] is None
                 else tuple(arr(d["start_deg"], (n_joints,), "start_deg").tolist()))
        return cls(view, holders, arr(d["smr_facing"], (3,), "smr_facing"),
                   tuple(Plane.from_json(p, f"{where}.planes[{k}]") for k, p in enumerate(planes)),
                   num(d["link_radius_mm"], "link_radius_mm"), num(d["min_dexterity"], "min_dexterity"), step,
                   num(d["envelope_margin_deg"], "envelope_margin_deg"), start)


def checks_for(model: RobotModel, targets_rad: np.ndarray, offsets_rad: np.ndarray, q: np.ndarray,
               target_index: np.ndarray, fiducial: np.ndarray, cs: CheckSetup,
               target_names: np.ndarray | None = None, visit_pose: np.ndarray | None = None,
               within_targets: bool = False) -> list[plan_checks.CheckResult]:
    """Every check of poses q with the check setup; the joint paths are the visits' transits (only
    those within a target's group if within_targets, from the start otherwise) and target -> fiducial."""
    vp = np.zeros(0, dtype=int) if visit_pose is None else visit_pose
    start = None if within_targets else cs.start_rad
    paths = plan_checks.plan_paths(targets_rad, q, target_index, fiducial, vp, start, target_names,
                                   transits="within" if within_targets else "all")
    return plan_checks.run_checks(
        model, targets_rad, q, target_index, fiducial, offsets_rad=offsets_rad, view=cs.view,
        holders_flange_mm=cs.holders_mm, facing_flange=cs.facing, link_radius_mm=cs.link_radius_mm,
        min_dexterity=cs.min_dexterity, target_names=target_names, planes=cs.planes, paths=paths,
        path_step_deg=cs.path_step_deg)


def plan_checks_of(model: RobotModel, plan: Plan, cs: CheckSetup) -> list[plan_checks.CheckResult]:
    """Every check of a plan, its visits' transits in their order included."""
    index = {int(t): k for k, t in enumerate(plan.target_id)}
    k = np.array([index[int(t)] for t in plan.target])
    results = checks_for(model, plan.target_q_rad, plan.offsets_rad, plan.q_rad, k, plan.fiducial, cs,
                         plan.target_id, plan.visit_pose)
    return results + (reference_checks(model, plan, cs) if plan.drift.get("q_deg") is not None else [])


def reference_checks(model: RobotModel, plan: Plan, cs: CheckSetup) -> list[plan_checks.CheckResult]:
    """The drift checks' reference pose and the moves to and from it: clear of every plane and of
    self-collision, the SMRs (or the probe) seen by the tracker. A failure marks the plan poses the
    reference visits sit between."""
    q_ref = np.radians(np.asarray(plan.drift["q_deg"], dtype=float))
    V = len(plan.visit_pose)
    q_from, q_to, mark, labels = [], [], [], []
    for k, v in enumerate(plan.drift["before_visits"]):
        before = int(plan.visit_pose[v - 1]) if v > 0 else None
        after = int(plan.visit_pose[v]) if v < V else None
        came = plan.q_rad[before] if before is not None else cs.start_rad
        if came is not None:
            q_from.append(came)
            q_to.append(q_ref)
            mark.append(before if before is not None else after)
            labels.append(f"reference visit {k}: move in")
        if after is not None:
            q_from.append(q_ref)
            q_to.append(plan.q_rad[after])
            mark.append(after)
            labels.append(f"reference visit {k}: move out")
    n = plan.n_joints
    paths = plan_checks.Paths(np.reshape(q_from, (-1, n)), np.reshape(q_to, (-1, n)),
                              np.asarray(mark, dtype=int), labels)
    r = plan_checks.check_paths(model, paths, plan.n_poses, cs.planes, cs.link_radius_mm, cs.holders_mm,
                                cs.path_step_deg)
    out = [dataclasses.replace(r, name="reference_paths")]
    pose = [plan_checks.check_planes(model, q_ref[None], cs.planes, cs.link_radius_mm, cs.holders_mm)]
    if cs.view is not None and cs.holders_mm is not None:
        pose += plan_checks.check_visibility(cs.view, model, q_ref[None], cs.holders_mm, cs.facing)
    bad = [c for c in pose if not c.ok]
    flag = np.zeros(plan.n_poses, dtype=bool)
    if bad:
        flag[int(plan.visit_pose[0])] = True  # the plan's first visit follows the first reference visit
    detail = ("the reference pose fails: " + "; ".join(f"{c.name}: {c.detail}" for c in bad)) if bad \
        else "the reference pose is clear of every plane and seen by the tracker"
    return [*out, plan_checks.CheckResult("reference_pose", flag, detail)]


def make_plan(model: RobotModel, ids: np.ndarray, targets_rad: np.ndarray, pattern: str,
              offsets_rad: np.ndarray, setup: Setup, opts: Options, extra: dict | None = None) -> Plan:
    """Build the plan, run every check on its poses and paths, record them and their inputs in it."""
    opts.capped()
    start = None if opts.start_deg is None else np.radians(opts.start_deg)
    try:
        plan = cplan.build_plan(
            model, targets_rad, ids, offsets_rad, opts.order, pattern=pattern,
            speed_rad_s=np.radians(opts.speed_deg_s), accel_rad_s2=np.radians(opts.accel_deg_s2),
            settle_s=opts.settle_s, samples=opts.samples,
            envelope_margin_rad=np.radians(opts.envelope_margin_deg),
            start_rad=start, optimize=opts.optimize, sample_rate_hz=opts.sample_rate_hz,
            smr_move_s=opts.smr_move_s if opts.smrs == 1 else 0.0,
            extra=(extra or {}) | setup.info | {"smr": "manual" if opts.smrs == 1 else "auto"},
            probe=opts.probe_entry())
    except ValueError as exc:
        raise UserError(str(exc)) from None
    plan.estimate["smrs"] = opts.smrs
    plan.estimate["smr"] = "manual" if opts.smrs == 1 else "auto"
    cs = CheckSetup.of(setup, opts)
    plan.check_setup = cs.to_json()
    if opts.drift_check is not None:
        q_ref = None if opts.reference_deg is None else np.radians(opts.reference_deg)
        try:
            plan = cplan.with_drift_checks(plan, opts.drift_check, q_ref, opts.drift_tol_rms_mm,
                                           opts.drift_tol_max_mm, model, nest_mm=opts.drift_nest_mm)
        except ValueError as exc:
            raise UserError(str(exc)) from None
    plan.checks = plan_checks.checks_json(plan_checks_of(model, plan, cs))
    return plan


def failures(plan: Plan) -> list[str]:
    """One line per failed check: its name and detail (which names the offending poses)."""
    return [f"{name}: {c.get('detail', '')}" for name, c in plan.checks.items() if not c.get("ok", True)]


def plan_from_targets(targets: Path, model: RobotModel, pattern: str | None, setup: Setup,
                      opts: Options, separator: str = ",", decimal: str = ".") -> Plan:
    """`localcal plan TARGETS.csv`: the targets file's targets with the pattern's fiducials."""
    from collector.services.offline import radians_warning

    ids, q = read_targets(targets, model.n_joints, separator, decimal)
    warning = radians_warning(Path(targets).name, q, min_rows=1)
    if warning:
        opts.warnings.append(warning)
    name, offs = resolve_pattern(pattern, model.n_joints, separator, decimal)
    return make_plan(model, ids, q, name, offs, setup, opts, {"targets_file": str(targets)})


def sample_plan(
    cell_config: CellConfig | None, n_targets: int, seed: int = 0, *, pattern: str | None = None,
    order: str = "target", setup: Setup | None = None, max_rounds: int = 30, **opts: object,
) -> Plan:
    """A plan of n_targets random reachable targets whose poses and joint paths pass every check in the
    cell, starting from the cell's home joints; seeded. Three SMRs in place unless smrs=1. Targets are
    kept only if the tracker sees every SMR with SELECTION_MARGIN_DEG of acceptance angle to spare,
    since the true arm differs from the nominal one the checks use.

    Candidates are checked group by group (poses, target -> fiducial paths, the moves within the group);
    the moves between groups depend on the order, so the plan is built and checked, and the target a
    bad move goes to is replaced by a new candidate, for at most max_rounds rounds in all.

    opts: any Options field (speed_deg_s, samples, ...)."""
    cfg = cell_config or CellConfig.default()
    if n_targets < 1:
        raise UserError(f"--sample-targets must be >= 1, got {n_targets}")
    model = RobotModel.load(cfg.model)
    setup = setup or setup_from_cell(cfg, "default cell" if cell_config is None else "cell config")
    if setup.view is None:
        raise UserError("sampling targets needs a tracker position (give --cell or --tracker-pose)")
    name, offs = resolve_pattern(pattern, model.n_joints)
    o = Options(order=order, **({"smrs": 3} | opts))  # type: ignore[arg-type]  # opts: Options' own fields
    if o.start_deg is None and cfg.home_deg:
        o.start_deg = list(map(float, cfg.home_deg))
    v, holders = setup.view, setup.holders_mm
    if holders is None:
        raise UserError("sampling targets needs the plate's holders (give --cell or --plate)")
    strict_view = TrackerView(v.tracker_mm, max(v.acceptance_half_angle_deg - SELECTION_MARGIN_DEG, 1.0),
                              v.min_range_mm, v.max_range_mm, v.link_radius_mm, v.los_clearance_mm)
    strict = Setup(strict_view, holders, setup.facing, planes=setup.planes)
    cs = CheckSetup.of(strict, o.capped())
    rng = np.random.default_rng(seed)
    fixed = (2,) if model.n_joints == 7 else ()
    margin = float(np.abs(offs).max()) + np.radians(1.0)
    fid_order = cplan.group_order(offs, o.optimize)
    F1 = len(offs) + 1
    extra = {"sampled": {"n_targets": n_targets, "seed": seed, "selection_margin_deg": SELECTION_MARGIN_DEG}}
    found: list[np.ndarray] = []
    dropped = 0
    for _ in range(max_rounds):
        if len(found) < n_targets:
            try:
                cand = cplan.sample_targets(model, v.tracker_mm, holders, max(4 * n_targets, 64),
                                            rng, margin_rad=margin, fixed_joints=fixed,
                                            max_view_deg=strict_view.acceptance_half_angle_deg)
            except ValueError as exc:
                raise UserError(str(exc)) from None
            cand = cand[_cheap_pass(model, cand, offs, cs)]
            if not len(cand):
                continue
            q, k, f = cplan.joint_plan(cand, offs)
            vp = (np.arange(len(cand))[:, None] * F1 + fid_order[None]).reshape(-1)
            res = checks_for(model, cand, offs, q, k, f, cs, visit_pose=vp, within_targets=True)
            good = ~plan_checks.failed(res).reshape(len(cand), -1).any(axis=1)
            found.extend(cand[good])
        if len(found) < n_targets:
            continue
        bad = _bad_moves_between(model, np.array(found[:n_targets]), offs, o, cs)
        if not bad.any():
            plan = make_plan(model, np.arange(n_targets), np.array(found[:n_targets]), name, offs, setup, o,
                             extra | {"sampled": extra["sampled"] | {"replaced": dropped}})
            if not failures(plan):
                return plan
            ref = plan.checks.get("reference_pose", {})
            if not ref.get("ok", True):  # no choice of targets mends the reference pose itself
                raise UserError(f"--reference-pose: {ref.get('detail', '')}")
            bad = np.zeros(n_targets, dtype=bool)  # not expected: the groups and moves passed
            for c in plan.checks.values():
                bad[plan.target[c["poses"]]] = True
        dropped += int(bad.sum())
        found = [t for t, b in zip(found[:n_targets], bad, strict=True) if not b] + found[n_targets:]
    raise UserError(f"found only {min(len(found), n_targets)} of {n_targets} targets whose poses and joint "
                    f"paths pass every check in {max_rounds} rounds of sampling ({dropped} dropped for the "
                    "moves between them): ask for fewer targets, another --seed, or a smaller "
                    "--mount-clearance-mm")


# ---- the re-check before motion ------------------------------------------------------------------
ENVELOPE_TOL_DEG = 1e-6  # a plan file holds degrees to 1e-9
POSE_TOL_DEG = 1e-6


@dataclass(frozen=True)
class PlanVerdict:
    """What re-checking a plan file found. problems: the file is not what `localcal plan` wrote (edited
    by hand, or inconsistent): never run it. failed_checks: checks that fail when re-run (a plan written
    with --force): run only when forced."""

    problems: list[str]
    failed_checks: list[str]

    @property
    def ok(self) -> bool:
        return not self.problems and not self.failed_checks


def verify_plan(plan: Plan, model: RobotModel | None = None) -> PlanVerdict:
    """Re-derive and re-run everything a plan claims, from the plan alone: each pose from its target and
    pattern row, the visits (every pose measured with each holder once), the envelope (the poses' box
    plus the recorded margin, within the joint limits), and every check with the recorded check_setup,
    compared with the stored results. model: the robot (default: the built-in model the plan names,
    which must match its URDF hash)."""
    problems: list[str] = []
    model = model or _plan_model(plan, problems)
    if model is None:
        return PlanVerdict(problems, [])
    if tuple(plan.robot.get("joint_names", ())) != tuple(model.joint_names):
        problems.append(f"the plan's joint names {plan.robot.get('joint_names')} are not {model.name}'s "
                        f"{list(model.joint_names)}")
        return PlanVerdict(problems, [])
    structure, broken = _structure_problems(plan)
    problems += structure
    cs = None
    if not plan.check_setup:
        problems.append("the plan records no check_setup (the inputs of its checks): it cannot be "
                        "re-checked; plan it again with `localcal plan`")
    else:
        try:
            cs = CheckSetup.from_json(plan.check_setup, model.n_joints)
        except ValueError as exc:
            problems.append(f"check_setup: {exc}")
    problems += _envelope_problems(plan, model, cs)
    if cs is not None and not any(p.mounting for p in cs.planes):
        problems.append("check_setup.planes lacks the robot's mounting plane (`localcal plan` always "
                        "checks it)")
    if cs is None or broken:  # poses that name no target or pattern row: nothing to re-run the checks on
        return PlanVerdict(problems, [])
    results = plan_checks_of(model, plan, cs)
    failed_checks = [f"{r.name}: {r.detail}" for r in results if not r.ok]
    rerun = plan_checks.checks_json(results)
    for name in sorted(set(rerun) | set(plan.checks)):
        stored, now = plan.checks.get(name), rerun.get(name)
        if not isinstance(stored, dict):
            problems.append(f"check {name} is not recorded in the plan (re-run: {_verdict(now)})")
        elif now is None:
            problems.append(f"the plan records a check {name!r} that this localcal does not run")
        elif (stored.get("ok") is not now["ok"] or stored.get("poses", []) != now["poses"]
              or bool(stored.get("skipped", False)) != bool(now.get("skipped", False))):
            problems.append(f"check {name}: the plan records {_verdict(stored)} but re-run it is "
                            f"{_verdict(now)}")
    return PlanVerdict(problems, failed_checks)


def _verdict(c: dict | None) -> str:
    if not isinstance(c, dict):
        return "nothing"
    poses = c.get("poses", [])
    poses = poses if isinstance(poses, list) else [poses]
    state = "skipped" if c.get("skipped") else ("ok" if c.get("ok") else "FAIL")
    return state + (f" at poses {poses[:N_POSES_SHOWN]}{' ...' if len(poses) > N_POSES_SHOWN else ''}"
                    if poses else "")


N_POSES_SHOWN = 8


def _plan_model(plan: Plan, problems: list[str]) -> RobotModel | None:
    name = str(plan.robot.get("name", ""))
    try:
        model = RobotModel.load(name)
    except ValueError:
        problems.append(f"robot {name!r} is not a built-in model: give its URDF to re-check the plan")
        return None
    if model.urdf_sha256 != plan.robot.get("urdf_sha256") or model.flange != plan.robot.get("flange"):
        problems.append(f"the plan's robot is not the built-in {name} (URDF hash or flange differ)")
        return None
    return model


def _structure_problems(plan: Plan) -> tuple[list[str], bool]:
    """Targets, poses and visits that do not fit together, and poses that are not target + pattern row;
    True when a pose names no listed target or pattern row (the checks cannot be re-run)."""
    out: list[str] = []
    ids = [int(t) for t in plan.target_id]
    if len(set(ids)) != len(ids):
        out.append("target ids repeat in targets")
    index = {t: k for k, t in enumerate(ids)}
    unknown = sorted({int(t) for t in plan.target} - set(index))
    if unknown:
        return out + [f"poses name target(s) {unknown[:5]} that targets does not list"], True
    F1 = len(plan.offsets_rad) + 1
    if np.any((plan.fiducial < 0) | (plan.fiducial >= F1)):
        return out + [f"a pose names a fiducial outside 0..{F1 - 1} (the pattern has {F1 - 1} rows)"], True
    k = np.array([index[int(t)] for t in plan.target])
    pairs = k * F1 + plan.fiducial
    if len(np.unique(pairs)) != len(pairs) or len(pairs) != len(ids) * F1:
        out.append(f"poses are not each target's {F1} poses (target and {F1 - 1} fiducials) exactly once")
    full = np.concatenate([np.zeros((1, plan.n_joints)), plan.offsets_rad])
    want = plan.target_q_rad[k] + full[plan.fiducial]
    off = np.degrees(np.abs(plan.q_rad - want).max(axis=-1))
    for p in np.flatnonzero(off > POSE_TOL_DEG)[:5]:
        out.append(f"pose {p} (target {plan.target[p]}, fiducial {plan.fiducial[p]}) differs by "
                   f"{off[p]:.6g}° from its target + pattern row {plan.fiducial[p]}")
    if (off > POSE_TOL_DEG).sum() > 5:
        out.append(f"... {(off > POSE_TOL_DEG).sum()} poses differ from their target + pattern row in all")
    if plan.sixdof:
        if sorted(int(p) for p in plan.visit_pose) != list(range(plan.n_poses)):
            out.append("visits do not measure every pose of the 6DoF probe plan exactly once")
        return out, False
    measured = sorted((int(p), int(h)) for p, hs in zip(plan.visit_pose, plan.visit_holders, strict=True)
                      for h in hs)
    if measured != [(p, h) for p in range(plan.n_poses) for h in cplan.HOLDERS]:
        seen = set(measured)
        missing = [(p, h) for p in range(plan.n_poses) for h in cplan.HOLDERS if (p, h) not in seen]
        twice = len(measured) - len(seen)
        out.append("visits do not measure every pose with each holder exactly once ("
                   + (f"missing {missing[:3]}{' ...' if len(missing) > 3 else ''}" if missing else "")
                   + ("; " if missing and twice else "") + (f"{twice} repeated" if twice else "") + ")")
    return out, False


def _envelope_problems(plan: Plan, model: RobotModel, cs: CheckSetup | None) -> list[str]:
    """The envelope must hold every pose, stay within the joint limits and be no wider than the poses'
    box (and the start) plus the recorded margin."""
    out: list[str] = []
    lo, hi = np.degrees(plan.envelope_lo_rad), np.degrees(plan.envelope_hi_rad)
    q = np.degrees(plan.q_rad)
    outside = (q < lo - ENVELOPE_TOL_DEG) | (q > hi + ENVELOPE_TOL_DEG)
    if outside.any():
        p, j = np.argwhere(outside)[0]
        out.append(f"pose {p} joint {j + 1} at {q[p, j]:.3f}° is outside the plan's envelope "
                   f"[{lo[j]:.3f}, {hi[j]:.3f}]°")
    beyond = (lo < np.degrees(model.lower_rad) - ENVELOPE_TOL_DEG) | (hi > np.degrees(model.upper_rad)
                                                                       + ENVELOPE_TOL_DEG)
    if beyond.any():
        out.append(f"the envelope leaves the {model.name} joint limits at joint(s) "
                   f"{[int(j) + 1 for j in np.flatnonzero(beyond)]}")
    if cs is None:
        return out
    box = q if cs.start_deg is None else np.concatenate([q, np.asarray(cs.start_deg)[None]])
    if plan.drift.get("q_deg") is not None:  # the reference pose of the drift checks is visited too
        box = np.concatenate([box, np.asarray(plan.drift["q_deg"], dtype=float)[None]])
    m = cs.envelope_margin_deg
    d_lo = np.maximum(box.min(axis=0) - m, np.degrees(model.lower_rad))
    d_hi = np.minimum(box.max(axis=0) + m, np.degrees(model.upper_rad))
    wide = (lo < d_lo - ENVELOPE_TOL_DEG) | (hi > d_hi + ENVELOPE_TOL_DEG)
    for j in np.flatnonzero(wide):
        out.append(f"the envelope of joint {j + 1} [{lo[j]:.3f}, {hi[j]:.3f}]° is wider than the poses' "
                   f"box + {m:g}° [{d_lo[j]:.3f}, {d_hi[j]:.3f}]°")
    return out


def _cheap_pass(model: RobotModel, targets_rad: np.ndarray, offs: np.ndarray, cs: CheckSetup) -> np.ndarray:
    """(K,) targets whose poses pass the cheap checks (visibility, planes): the rest need no path checks."""
    q, _, _ = cplan.joint_plan(targets_rad, offs)
    res = [plan_checks.check_planes(model, q, cs.planes, cs.link_radius_mm, cs.holders_mm)]
    if cs.view is not None and cs.holders_mm is not None:
        res += plan_checks.check_visibility(cs.view, model, q, cs.holders_mm, cs.facing)
    return np.asarray(~plan_checks.failed(res).reshape(len(targets_rad), -1).any(axis=1), dtype=bool)


def _bad_moves_between(model: RobotModel, targets_rad: np.ndarray, offs: np.ndarray, o: Options,
                       cs: CheckSetup) -> np.ndarray:
    """(K,) targets that a move between groups (or from the start) in the plan's order fails to reach."""
    p = cplan.build_plan(model, targets_rad, np.arange(len(targets_rad)), offs, o.order,
                         start_rad=cs.start_rad, optimize=o.optimize)
    paths = plan_checks.plan_paths(p.target_q_rad, p.q_rad, p.target, p.fiducial, p.visit_pose, cs.start_rad,
                                   transits="between", fiducial_paths=False)
    r = plan_checks.check_paths(model, paths, p.n_poses, cs.planes, cs.link_radius_mm, cs.holders_mm,
                                cs.path_step_deg)
    bad = np.zeros(len(targets_rad), dtype=bool)
    bad[p.target[r.bad]] = True
    return bad


# ---- the session folder ---------------------------------------------------------------------------
def write_plan(plan: Plan, session: Path) -> tuple[Path, list[str]]:
    """SESSION/plan.json (the folder is created). A folder with recordings keeps its plan: one-line error.
    Returns the path and notes (an overwritten plan)."""
    session = Path(session)
    if session.exists() and not session.is_dir():
        raise UserError(f"{session}: is a file; -o names a session folder")
    path = session / PLAN_FILE
    recordings = sorted(session.glob("*.mcap")) if session.is_dir() else []
    if recordings:
        more = ", ..." if len(recordings) > 1 else ""
        raise UserError(f"{session}: has recordings ({recordings[0].name}{more}); its plan is kept: "
                        "plan into a new session folder")
    notes = [f"{path}: replaced the previous plan (no recordings yet)"] if path.exists() else []
    session.mkdir(parents=True, exist_ok=True)
    cplan.save_plan(plan, path)
    return path, notes


# ---- reports ---------------------------------------------------------------------------------------
def summary(plan: Plan) -> dict:
    """What a dry run prints: counts, the duration estimate, travel saved, operator actions, checks."""
    est = plan.estimate
    other = "holder" if plan.order == "target" else "target"
    F1 = len(plan.offsets_rad) + 1
    groups = [np.arange(k * F1, (k + 1) * F1) for k in range(len(plan.target_id))]
    _, other_vh = cplan.visits_for(other, groups)
    moves = est.get("smr_moves", cplan.smr_moves(plan.visit_holders))
    if plan.sixdof:
        moves = 0
    actions = ["no SMR moves: a 6DoF probe on the flange, one measurement per pose"] if plan.sixdof else [
        f"{moves} SMR placements with one hand-moved SMR (order {plan.order}; "
               f"order {other}: {cplan.smr_moves(other_vh)})"
               if est.get("smrs", 1) == 1 else "no SMR moves: three SMRs stay in their holders (--smr auto)"]
    if plan.drift:
        d = plan.drift
        what = f"nest at {d['nest_mm']} mm, " if "nest_mm" in d else ""
        timed = plan.drift_minutes is not None
        every = f"{plan.drift_minutes} min of run time" if timed else d["every"]
        actions.append(f"{'about ' if timed else ''}{len(d['before_visits'])} reference visits ({what}drift "
                       f"check every {every}, tolerance {d['tol_rms_mm']:g} mm RMS, {d['tol_max_mm']:g} mm "
                       "max)")
    return {
        "robot": plan.robot["name"], "pattern": plan.pattern, "order": plan.order,
        "probe": TrackerMode.POSE_6DOF if plan.sixdof else TrackerMode.POINT_3D,
        **({"tool_mm": plan.probe["tool_mm"]} if "tool_mm" in plan.probe else {}),
        "drift": plan.drift or None,
        "motion": {"speed_deg_s": float(np.degrees(plan.speed_rad_s)),
                   "accel_deg_s2": float(np.degrees(plan.accel_rad_s2)), "settle_s": plan.settle_s},
        "samples": plan.samples,
        "targets": len(plan.target_id), "poses": plan.n_poses, "visits": len(plan.visit_pose),
        "measurements": est.get("measurements"), "duration_s": est.get("duration_s"),
        "duration_h": None if est.get("duration_s") is None else est["duration_s"] / 3600.0,
        "estimate": est, "travel_deg": est.get("travel_deg"),
        "travel_unordered_deg": est.get("travel_unordered_deg"),
        "travel_saved_deg": est.get("travel_saved_deg"),
        "operator_actions": actions, "smr_moves": moves, "smr_moves_other_order": cplan.smr_moves(other_vh),
        "checks": {n: {"ok": c["ok"], "poses": c["poses"], "detail": c["detail"],
                       **({"skipped": True} if c.get("skipped") else {})} for n, c in plan.checks.items()},
        "ok": not failures(plan),
        "envelope": {"q_min_deg": np.degrees(plan.envelope_lo_rad).round(3).tolist(),
                     "q_max_deg": np.degrees(plan.envelope_hi_rad).round(3).tolist()},
    }


def summary_lines(s: dict) -> list[str]:
    """The dry-run report as plain lines."""
    est = s["estimate"]
    pct = 100.0 * s["travel_saved_deg"] / s["travel_unordered_deg"] if s["travel_unordered_deg"] else 0.0
    out = [
        f"{s['robot']}: {s['targets']} targets x {s['poses'] // max(s['targets'], 1)} poses "
        f"({s['pattern']}) = {s['poses']} poses, {s['visits']} visits, {s['measurements']} "
        f"{'6DoF probe' if s['probe'] == TrackerMode.POSE_6DOF else 'SMR'} measurements (order {s['order']})",
        f"estimated duration {_hms(est['duration_s'])}: motion {_hms(est['motion_s'])}, settle "
        f"{_hms(est['settle_s'])}, measuring {_hms(est['measure_s'])} ({est['sample_rate_hz']:g} Hz), "
        f"operator {_hms(est['operator_s'])} ({est['smr_move_s']:g} s per SMR move)",
        f"joint travel {s['travel_deg']:.0f}° (sum of the largest joint change per move), unordered "
        f"{s['travel_unordered_deg']:.0f}°: ordering saves {s['travel_saved_deg']:.0f}° ({pct:.0f} %)",
        *[f"operator: {a}" for a in s["operator_actions"]],
    ]
    for name, c in s["checks"].items():
        mark = "skip" if c.get("skipped") else ("ok" if c["ok"] else "FAIL")
        out.append(f"check {name:14s} {mark:4s} {c['detail']}")
    return out


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


# ---- teach -----------------------------------------------------------------------------------------
DUPLICATE_TOL_DEG = 0.01  # joints this close to a recorded target's are that target again (encoder noise)


def teach(robot: Robot, targets: Path, prompt: Callable[[str], str],
          echo: Callable[[str], None]) -> list[dict]:
    """Append the robot's joints to TARGETS.csv at each Enter (q or end of input ends); every row is
    fsync'ed before the next prompt, so nothing taught is lost. Joints within DUPLICATE_TOL_DEG of a
    target already in the file (the last one: Enter pressed twice) are refused, saying which. Returns
    the rows added ({"target", "q_deg"})."""
    targets = Path(targets)
    n = len(np.asarray(robot.read_joints()))
    next_id = 0
    known_ids: list[int] = []
    known_q = np.zeros((0, n))  # degrees, in file order: the last row is the last target taught
    if targets.exists() and targets.stat().st_size > 0:
        ids, q_old = read_targets(targets, n)
        next_id = int(ids.max()) + 1
        known_ids, known_q = [int(i) for i in ids], np.degrees(q_old)
        with open(targets, "rb") as f:
            f.seek(-1, os.SEEK_END)
            needs_newline = f.read(1) != b"\n"
    else:
        needs_newline = False
        _append(targets, ",".join(["target", *joint_header(n)]) + "\n")
        echo(f"created {targets}")
    if needs_newline:
        _append(targets, "\n")
    added: list[dict] = []
    while True:
        try:
            answer = prompt(f"jog the robot with the pendant, Enter to record target {next_id}, q to finish")
        except EOFError:
            break
        if answer.strip().lower() in ("q", "quit", "exit"):
            break
        q = np.degrees(np.asarray(robot.read_joints(), dtype=float))
        if q.shape != (n,) or not np.all(np.isfinite(q)):
            raise UserError(f"the robot reported joints {q!r}: not {n} finite numbers")
        same = np.flatnonzero(np.abs(known_q - q).max(axis=-1, initial=0.0) < DUPLICATE_TOL_DEG)
        if len(same):
            last = same[-1] == len(known_q) - 1
            what = (f"the same joints as the last target recorded (target {known_ids[same[-1]]})" if last
                    else f"a duplicate of target {known_ids[same[0]]}")
            echo(f"not recorded: {what}, within {DUPLICATE_TOL_DEG:g}° on every joint; jog the robot to "
                 "a new target first")
            continue
        _append(targets, ",".join([str(next_id), *(f"{v:.6f}" for v in q)]) + "\n")
        echo(f"target {next_id}: " + ", ".join(f"{v:.3f}" for v in q) + " deg")
        added.append({"target": next_id, "q_deg": [float(v) for v in q]})
        known_ids.append(next_id)
        known_q = np.concatenate([known_q, q[None]])
        next_id += 1
    return added


def _append(path: Path, text: str) -> None:
    """Append and fsync (a new file's folder entry too)."""
    new = not path.exists()
    with open(path, "a", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    if new:
        fd = os.open(path.parent if str(path.parent) else ".", os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
