"""`localcal plan` as a plain function: the request (what the command line gave) in, the plan and its
summary out. No typer here: collector/cli/plan.py parses and prints, tests and the demo may call it.

The steps: the inputs are checked against each other (TARGETS or --sample-targets, a session folder or a
dry run, --cell or --tracker-pose), the tracker setup and the options are resolved and capped, the robot
model chosen, the plan built from a targets file or sampled in the cell, checked, and written unless a
check failed (--force writes it anyway, recording the failures).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from calib.kinematics import RobotModel
from calib.plan import Plan
from collector.campaign import planning
from collector.errors import UserError
from drivers.sim.cell import CellConfig


@dataclass
class PlanRequest:
    """What `localcal plan` was asked for (strings as typed: vectors are parsed here)."""

    targets: Path | None = None
    out: Path | None = None
    sample_targets: int | None = None
    seed: int = 0
    robot: str | None = None
    urdf: Path | None = None
    flange: str | None = None
    pattern: str | None = None
    order: str = "target"
    smr: str = "auto"
    speed_deg_s: float = 20.0
    accel_deg_s2: float = 40.0
    settle_s: float = 0.3
    samples: int = 50
    sample_rate_hz: float = 200.0
    smr_move_s: float = 20.0
    envelope_margin_deg: float = 2.0
    start_deg: str | None = None
    optimize: bool = True
    tracker_pose: str | None = None
    cell: Path | None = None
    plate: Path | None = None
    acceptance_deg: float | None = None
    link_radius_mm: float | None = None
    mount_clearance_mm: float = 50.0
    probe: str = "3d"
    tool_mm: str | None = None
    drift_check: str | None = None
    reference_pose: str | None = None
    drift_nest: str | None = None
    drift_tol_mm: str = "0.050,0.1"
    separator: str = ","
    decimal: str = "."
    dry_run: bool = False
    force: bool = False


@dataclass
class PlanOutcome:
    """The plan, its summary (plan_file set when written), the checks that failed, warnings and notes."""

    plan: Plan
    summary: dict
    failures: list[str]
    written: Path | None = None
    warnings: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


# Options fields sample_plan passes on (the others it sets itself)
_SAMPLED = ("speed_deg_s", "accel_deg_s2", "settle_s", "samples", "sample_rate_hz", "smr_move_s", "smrs",
            "envelope_margin_deg", "link_radius_mm", "optimize", "start_deg", "mount_clearance_mm", "probe",
            "tool_mm", "drift_check", "reference_deg", "drift_nest_mm", "drift_tol_rms_mm",
            "drift_tol_max_mm")


def _check_request(r: PlanRequest) -> None:
    if (r.targets is None) == (r.sample_targets is None):
        raise UserError("give either TARGETS (a targets CSV) or --sample-targets N")
    if r.out is None and not r.dry_run:
        raise UserError("give -o SESSION (the session folder), or --dry-run")
    if r.cell is not None and r.tracker_pose is not None:
        raise UserError("give either --cell or --tracker-pose, not both")
    if r.reference_pose is not None and r.drift_check is None:
        raise UserError("--reference-pose is the drift checks' pose: give --drift-check too")
    if r.drift_nest is not None and r.drift_check is None:
        raise UserError("--drift-nest is the drift checks' nest SMR: give --drift-check too")
    if r.drift_nest is not None and r.reference_pose is not None:
        raise UserError("give either --reference-pose or --drift-nest (the drift checks' reference), "
                        "not both")


def _options(r: PlanRequest, setup: planning.Setup) -> planning.Options:
    """The plan's Options from the request, parsed and capped (the joint vectors come later: they need
    the model)."""
    default_radius = setup.view.link_radius_mm if setup.view is not None else 60.0
    opts = planning.Options(
        order=r.order, speed_deg_s=r.speed_deg_s, accel_deg_s2=r.accel_deg_s2, settle_s=r.settle_s,
        samples=r.samples, sample_rate_hz=r.sample_rate_hz, smr_move_s=r.smr_move_s,
        smrs=planning.smr_count(r.smr), envelope_margin_deg=r.envelope_margin_deg, optimize=r.optimize,
        mount_clearance_mm=r.mount_clearance_mm, probe=r.probe, drift_check=r.drift_check,
        link_radius_mm=r.link_radius_mm if r.link_radius_mm is not None else default_radius)
    tol = planning.parse_numbers(r.drift_tol_mm, 2, "--drift-tol-mm", "mm")
    opts.drift_tol_rms_mm, opts.drift_tol_max_mm = float(tol[0]), float(tol[1])
    if r.tool_mm is not None:
        opts.tool_mm = planning.parse_numbers(r.tool_mm, 6, "--tool-mm", "mm, deg").tolist()
    if r.drift_nest is not None:
        opts.drift_nest_mm = planning.parse_numbers(r.drift_nest, 3, "--drift-nest", "mm").tolist()
    return opts.capped()


def plan_campaign(r: PlanRequest) -> PlanOutcome:
    """Build, check and (unless a dry run, or a check failed without force) write the plan."""
    from collector.services import offline

    _check_request(r)
    setup = planning.resolve_setup(r.cell, r.tracker_pose, r.plate, r.acceptance_deg, r.link_radius_mm,
                                   default_cell=r.sample_targets is not None)
    opts = _options(r, setup)
    cfg = CellConfig.load(r.cell) if (r.cell is not None or r.sample_targets is not None) else None
    model = offline.resolve_model(r.robot, r.urdf, r.flange, cfg.model if cfg else None)
    if r.start_deg is not None:
        opts.start_deg = planning.parse_numbers(r.start_deg, model.n_joints, "--start-deg", "deg").tolist()
    if r.reference_pose is not None:
        opts.reference_deg = planning.parse_numbers(r.reference_pose, model.n_joints, "--reference-pose",
                                                    "deg").tolist()
    if r.targets is not None:
        plan = planning.plan_from_targets(r.targets, model, r.pattern, setup, opts, r.separator, r.decimal)
    else:
        assert cfg is not None and r.sample_targets is not None  # _check_request: one of the two
        if model.urdf_sha256 != RobotModel.load(cfg.model).urdf_sha256:
            raise UserError(f"--robot {model.name} is not the cell's robot ({cfg.model})")
        fields = {k: getattr(opts, k) for k in _SAMPLED}
        plan = planning.sample_plan(cfg, r.sample_targets, r.seed, pattern=r.pattern, order=r.order,
                                    setup=setup, **fields)
    out = PlanOutcome(plan, planning.summary(plan), planning.failures(plan), warnings=list(opts.warnings))
    if not r.dry_run and (not out.failures or r.force):
        assert r.out is not None  # _check_request: a folder unless a dry run
        out.written, out.notes = planning.write_plan(plan, r.out)
        out.summary["plan_file"] = str(out.written)
    return out
