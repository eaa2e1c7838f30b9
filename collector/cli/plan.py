"""`localcal plan | teach`: campaign planning, thin typer wrappers over collector.campaign.planning.

Services are imported inside each command: `localcal --help` must not pay for numpy and pinocchio.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from collector.errors import UserError


def cmd_plan(
    targets: Annotated[Path | None, typer.Argument(
        metavar="[TARGETS]", help="targets CSV: target,q1_deg,...,qN_deg (joint space)")] = None,
    out: Annotated[Path | None, typer.Option(
        "-o", "--out", help="session folder to write plan.json into (created; kept if it has recordings)")]
    = None,
    sample_targets: Annotated[int | None, typer.Option(
        "--sample-targets", min=1, help="instead of TARGETS: N random reachable, tracker-visible targets")]
    = None,
    seed: Annotated[int, typer.Option(help="random seed of --sample-targets")] = 0,
    robot: Annotated[str | None, typer.Option(help="built-in robot model (ur10, ur10e, ur5e, kuka-lwr4p)")]
    = None,
    urdf: Annotated[Path | None, typer.Option(help="URDF file of the robot (with --flange)")] = None,
    flange: Annotated[str | None, typer.Option(help="flange frame name in the URDF")] = None,
    pattern: Annotated[str | None, typer.Option(
        help="fiducial pattern: paper (7 joints, joint 3 held) | ur6 | a CSV file q1_deg..qN_deg of offsets "
        "[default: paper for 7 joints, else ur6]")] = None,
    order: Annotated[str, typer.Option(
        help="target: each pose measured with holders 1, 2, 3 | holder: one hand-moved SMR, holder 1 at "
        "every pose of a target, then 2, then 3")] = "target",
    smr: Annotated[str, typer.Option(
        help="auto: three SMRs, one in each holder; manual: one SMR, moved between holders by the operator "
        "(--smr-move-s each); as `localcal run --smr`, whose default is also auto")] = "auto",
    speed_deg_s: Annotated[float, typer.Option(help="joint speed (capped by the robot guard)")] = 20.0,
    accel_deg_s2: Annotated[float, typer.Option(help="joint acceleration (capped by the robot guard)")] \
        = 40.0,
    settle_s: Annotated[float, typer.Option(min=0.0, help="wait after each move")] = 0.3,
    samples: Annotated[int, typer.Option(min=1, max=100000, help="tracker samples per SMR measurement")] = 50,
    sample_rate_hz: Annotated[float, typer.Option(help="tracker samples per second")] = 200.0,
    smr_move_s: Annotated[float, typer.Option(min=0.0, help="operator time per SMR move (--smr manual)")] \
        = 20.0,
    envelope_margin_deg: Annotated[float, typer.Option(
        min=0.0, help="margin of the joint envelope around all poses (clipped to the limits)")] = 2.0,
    start_deg: Annotated[str | None, typer.Option(
        help="the robot's current joints 'q1,...,qN' (deg): the path starts there")] = None,
    no_optimize: Annotated[bool, typer.Option(
        "--no-optimize", help="keep the targets' and fiducials' given order")] = False,
    tracker_pose: Annotated[str | None, typer.Option(
        help="tracker frame in the robot base 'x,y,z,rx,ry,rz' (mm, rotation vector deg)")] = None,
    cell: Annotated[Path | None, typer.Option(
        help="simulated cell TOML: tracker pose, acceptance limits, plate (--sample-targets: default cell)")]
    = None,
    plate: Annotated[Path | None, typer.Option(
        help="plate file (JSON/TOML holders_mm, flange frame; optional smr_facing) for the visibility check")]
    = None,
    acceptance_deg: Annotated[float | None, typer.Option(
        help="SMR acceptance half angle [default: the cell's, else 30]")] = None,
    link_radius_mm: Annotated[float | None, typer.Option(
        min=0.0, help="link capsule radius [default: the cell's, else 60]")] = None,
    mount_clearance_mm: Annotated[float, typer.Option(
        min=0.0, max=1e5, help="clearance of the link capsules and the plate over the robot's mounting "
        "plane (z = 0 of the base), at every pose and along every joint path")] = 50.0,
    probe: Annotated[str, typer.Option(
        help="3d: SMRs in the plate's holders | 6dof: a 6DoF probe (T-Mac style) on the flange, one "
        "measurement per pose, its frame the end-effector frame")] = "3d",
    tool_mm: Annotated[str | None, typer.Option(
        help="--probe 6dof: declared tool offset probe frame -> end-effector frame 'x,y,z,rx,ry,rz' (mm, "
        "rotation vector deg)")] = None,
    drift_check: Annotated[str | None, typer.Option(
        help="every:N-targets | every:M-min: reference visits (the reference pose measured again, compared "
        "with its first measurement), first at the start, last at the end")] = None,
    reference_pose: Annotated[str | None, typer.Option(
        help="the drift checks' reference pose 'q1,...,qN' (deg) [default: the plan's first pose]")] = None,
    drift_tol_mm: Annotated[str, typer.Option(
        help="drift tolerance 'RMS,MAX' (mm) over the reference points")] = "0.050,0.1",
    separator: Annotated[str, typer.Option(help="field separator of TARGETS and a pattern CSV")] = ",",
    decimal: Annotated[str, typer.Option(help="decimal mark of TARGETS and a pattern CSV: '.' or ','")] \
        = ".",
    dry_run: Annotated[bool, typer.Option("--dry-run", help="print the plan's summary; write nothing")] \
        = False,
    json_out: Annotated[bool, typer.Option("--json", help="print the summary as JSON, nothing else")] = False,
    force: Annotated[bool, typer.Option(
        "--force", help="write the plan although checks fail (the failures are recorded in it)")] = False,
) -> None:
    """Plan a campaign in joint space: fiducials around each target, checks before any motion (poses and
    every joint path between them), an order that shortens joint travel, and the duration estimate;
    writes SESSION/plan.json."""
    from calib.kinematics import RobotModel
    from collector.campaign import planning
    from collector.services import offline

    if (targets is None) == (sample_targets is None):
        raise UserError("give either TARGETS (a targets CSV) or --sample-targets N")
    if out is None and not dry_run:
        raise UserError("give -o SESSION (the session folder), or --dry-run")
    if cell is not None and tracker_pose is not None:
        raise UserError("give either --cell or --tracker-pose, not both")
    setup = planning.resolve_setup(cell, tracker_pose, plate, acceptance_deg, link_radius_mm,
                                   default_cell=sample_targets is not None)
    opts = planning.Options(
        order=order, speed_deg_s=speed_deg_s, accel_deg_s2=accel_deg_s2, settle_s=settle_s, samples=samples,
        sample_rate_hz=sample_rate_hz, smr_move_s=smr_move_s, smrs=planning.smr_count(smr),
        envelope_margin_deg=envelope_margin_deg, optimize=not no_optimize,
        mount_clearance_mm=mount_clearance_mm, probe=probe, drift_check=drift_check,
        link_radius_mm=link_radius_mm if link_radius_mm is not None
        else (setup.view.link_radius_mm if setup.view is not None else 60.0))
    tol = planning.parse_numbers(drift_tol_mm, 2, "--drift-tol-mm", "mm")
    opts.drift_tol_rms_mm, opts.drift_tol_max_mm = float(tol[0]), float(tol[1])
    if tool_mm is not None:
        opts.tool_mm = planning.parse_numbers(tool_mm, 6, "--tool-mm", "mm, deg").tolist()
    opts.capped()
    from drivers.sim.cell import CellConfig

    cfg = CellConfig.load(cell) if (cell is not None or sample_targets is not None) else None
    model = offline.resolve_model(robot, urdf, flange, cfg.model if cfg else None)
    if start_deg is not None:
        opts.start_deg = planning.parse_numbers(start_deg, model.n_joints, "--start-deg", "deg").tolist()
    if reference_pose is not None:
        if drift_check is None:
            raise UserError("--reference-pose is the drift checks' pose: give --drift-check too")
        opts.reference_deg = planning.parse_numbers(reference_pose, model.n_joints, "--reference-pose",
                                                    "deg").tolist()
    if targets is not None:
        plan = planning.plan_from_targets(targets, model, pattern, setup, opts, separator, decimal)
    else:
        if model.urdf_sha256 != RobotModel.load(cfg.model).urdf_sha256:
            raise UserError(f"--robot {model.name} is not the cell's robot ({cfg.model})")
        fields = {k: getattr(opts, k) for k in (
            "speed_deg_s", "accel_deg_s2", "settle_s", "samples", "sample_rate_hz", "smr_move_s", "smrs",
            "envelope_margin_deg", "link_radius_mm", "optimize", "start_deg", "mount_clearance_mm", "probe",
            "tool_mm", "drift_check", "reference_deg", "drift_tol_rms_mm", "drift_tol_max_mm")}
        plan = planning.sample_plan(cfg, sample_targets, seed, pattern=pattern, order=order, setup=setup,
                                    **fields)
    for w in opts.warnings:
        typer.echo(f"localcal: warning: {w}", err=True)
    bad = planning.failures(plan)
    summary = planning.summary(plan)
    written = None
    if not dry_run and (not bad or force):
        written, notes = planning.write_plan(plan, out)
        summary["plan_file"] = str(written)
        for n in notes:
            typer.echo(f"localcal: note: {n}", err=True)
    if json_out:
        typer.echo(offline.to_json(summary))
    else:
        for line in planning.summary_lines(summary):
            typer.echo(line)
        if written is not None:
            forced = " (checks failed, recorded in the plan: --force)" if bad else ""
            typer.echo(f"wrote {written}{forced}")
    if bad and not force:
        raise UserError("plan checks failed, nothing written (--force writes it anyway): " + " | ".join(bad))


def cmd_teach(
    targets: Annotated[Path, typer.Argument(metavar="TARGETS", help="targets CSV to create or append to")],
    robot: Annotated[str, typer.Option(help="robot URL: ur://HOST (read-only) or fake")],
    json_out: Annotated[bool, typer.Option(
        "--json", help="prompts on stderr; print the targets added as JSON at the end, nothing else")] \
        = False,
) -> None:
    """Record targets by hand: jog the robot with the pendant, Enter appends its joints to TARGETS.csv."""
    import json

    from collector.campaign import planning
    from drivers import registry

    def prompt(text: str) -> str:
        try:
            return typer.prompt(text, default="", show_default=False, prompt_suffix=": ", err=json_out)
        except typer.Abort:
            raise EOFError from None

    with registry.open_robot(robot, read_only=True) as r:
        rows = planning.teach(r, targets, prompt, lambda line: typer.echo(line, err=json_out))
    if json_out:
        typer.echo(json.dumps({"file": str(targets), "added": rows}))
    else:
        typer.echo(f"{len(rows)} target(s) added to {targets}")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the root app."""
    app.command("plan")(cmd_plan)
    app.command("teach")(cmd_teach)
