"""`localcal plan | teach`: campaign planning, thin typer wrappers over collector.services.planning and
collector.campaign.planning; the options `validate plan` shares are declared here once.

Services are imported inside each command: `localcal --help` must not pay for numpy and pinocchio.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from collector.errors import UserError

# Options `plan` shares with `validate plan` (one declaration each)
OutOpt = Annotated[Path | None, typer.Option(
    "-o", "--out", help="session folder to write plan.json into (created; kept if it has recordings)")]
RobotOpt = Annotated[str | None, typer.Option(help="built-in robot model (ur10, ur10e, ur5e, kuka-lwr4p)")]
SpeedOpt = Annotated[float, typer.Option(help="joint speed (capped by the robot guard)")]
AccelOpt = Annotated[float, typer.Option(help="joint acceleration (capped by the robot guard)")]
SettleOpt = Annotated[float, typer.Option(min=0.0, help="wait after each move")]
SamplesOpt = Annotated[int, typer.Option(min=1, max=100000, help="tracker samples per SMR measurement")]
TrackerPoseOpt = Annotated[str | None, typer.Option(
    help="tracker frame in the robot base 'x,y,z,rx,ry,rz' (mm, rotation vector deg): the visibility checks "
    "and where an aiming tracker points")]
CellOpt = Annotated[Path | None, typer.Option(
    help="simulated cell TOML: tracker pose, acceptance limits, plate (plan --sample-targets: default cell)")]
JsonOpt = Annotated[bool, typer.Option("--json", help="print the summary as JSON, nothing else")]
ForceOpt = Annotated[bool, typer.Option(
    "--force", help="write the plan although checks fail (the failures are recorded in it)")]


def cmd_plan(
    targets: Annotated[Path | None, typer.Argument(
        metavar="[TARGETS]", help="targets CSV: target,q1_deg,...,qN_deg (joint space)")] = None,
    out: OutOpt = None,
    sample_targets: Annotated[int | None, typer.Option(
        "--sample-targets", min=1, help="instead of TARGETS: N random reachable, tracker-visible targets")]
    = None,
    seed: Annotated[int, typer.Option(help="random seed of --sample-targets")] = 0,
    robot: RobotOpt = None,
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
    speed_deg_s: SpeedOpt = 20.0,
    accel_deg_s2: AccelOpt = 40.0,
    settle_s: SettleOpt = 0.3,
    samples: SamplesOpt = 50,
    sample_rate_hz: Annotated[float, typer.Option(help="tracker samples per second")] = 200.0,
    smr_move_s: Annotated[float, typer.Option(min=0.0, help="operator time per SMR move (--smr manual)")] \
        = 20.0,
    envelope_margin_deg: Annotated[float, typer.Option(
        min=0.0, help="margin of the joint envelope around all poses (clipped to the limits)")] = 2.0,
    start_deg: Annotated[str | None, typer.Option(
        help="the robot's current joints 'q1,...,qN' (deg): the path starts there")] = None,
    no_optimize: Annotated[bool, typer.Option(
        "--no-optimize", help="keep the targets' and fiducials' given order")] = False,
    tracker_pose: TrackerPoseOpt = None,
    cell: CellOpt = None,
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
        help="every:N-targets | every:M-min (by the run's clock): reference visits (the reference pose or "
        "nest measured again, compared with its first measurement), first at the start, last at the end")]
    = None,
    reference_pose: Annotated[str | None, typer.Option(
        help="the drift checks' reference pose 'q1,...,qN' (deg) [default: the plan's first pose]")] = None,
    drift_nest: Annotated[str | None, typer.Option(
        help="instead of a reference pose: a fixed nest SMR at 'x,y,z' (mm, tracker frame) measured by the "
        "drift checks; the robot does not move for it (an aiming tracker: tpi://)")] = None,
    drift_tol_mm: Annotated[str, typer.Option(
        help="drift tolerance 'RMS,MAX' (mm) over the reference points")] = "0.050,0.1",
    separator: Annotated[str, typer.Option(help="field separator of TARGETS and a pattern CSV")] = ",",
    decimal: Annotated[str, typer.Option(help="decimal mark of TARGETS and a pattern CSV: '.' or ','")] \
        = ".",
    dry_run: Annotated[bool, typer.Option("--dry-run", help="print the plan's summary; write nothing")] \
        = False,
    json_out: JsonOpt = False,
    force: ForceOpt = False,
) -> None:
    """Plan a campaign in joint space: fiducials around each target, checks before any motion (poses and
    every joint path between them), an order that shortens joint travel, and the duration estimate;
    writes SESSION/plan.json."""
    given = dict(locals())  # the parameters, named as PlanRequest's fields (first: nothing else bound yet)
    given["optimize"] = not given.pop("no_optimize")
    given.pop("json_out")
    from collector.services import offline
    from collector.services.planning import PlanRequest, plan_campaign

    result = plan_campaign(PlanRequest(**given))
    for w in result.warnings:
        typer.echo(f"localcal: warning: {w}", err=True)
    for n in result.notes:
        typer.echo(f"localcal: note: {n}", err=True)
    if json_out:
        typer.echo(offline.to_json(result.summary))
    else:
        from collector.campaign import planning

        for line in planning.summary_lines(result.summary):
            typer.echo(line)
        if result.written is not None:
            forced = " (checks failed, recorded in the plan: --force)" if result.failures else ""
            typer.echo(f"wrote {result.written}{forced}")
    if result.failures and not force:
        raise UserError("plan checks failed, nothing written (--force writes it anyway): "
                        + " | ".join(result.failures))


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
