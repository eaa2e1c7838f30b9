"""`localcal report | simulate | study`: figures, the Sect. 4.3 simulation, domain studies.

Thin typer wrappers; the services (collector.reporting.report_html, collector.services.studies,
calib.simulate) are imported inside each command so `localcal --help` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, overload

import typer

from collector.cli.output import emit_json, warn

study_app = typer.Typer(no_args_is_help=True, help="Planning studies on the simulated cell and real data.")

RobotOpt = Annotated[str | None, typer.Option(help="built-in robot model (ur10, ur10e, ur5e, kuka-lwr4p)")]
JsonOpt = Annotated[bool, typer.Option("--json", help="print every number as JSON, nothing else")]
OutOpt = Annotated[Path | None, typer.Option("-o", "--out", help="folder for the PNG figures (created)")]


@overload
def _ints(text: str, name: str, minimum: int = 0) -> list[int]: ...
@overload
def _ints(text: str | None, name: str, minimum: int = 0) -> list[int] | None: ...


def _ints(text: str | None, name: str, minimum: int = 0) -> list[int] | None:
    from collector.formats import vectors

    return None if text is None else vectors.parse_ints(text, name, minimum=minimum)


def _floats(text: str, name: str) -> list[float]:
    from collector.formats import numbers, vectors

    return vectors.parse_vector(text, None, name, "deg", numbers.ANGLE_LIMIT, positive=True).tolist()


def cmd_report(
    data: Annotated[Path, typer.Argument(help="campaign SESSION folder, campaign CSV or 6-DOF file")],
    out: Annotated[Path, typer.Option("-o", "--out", help="folder for report.html and the PNGs (created)")],
    robot: RobotOpt = None,
    urdf: Annotated[Path | None, typer.Option(help="URDF file of the robot (with --flange)")] = None,
    flange: Annotated[str | None, typer.Option(help="flange frame name in the URDF")] = None,
    solver: Annotated[str, typer.Option(help="shah | shah+refine")] = "shah",
    holdout: Annotated[int | None, typer.Option(min=1, help="held-out poses (dense data: default 200)")]
    = None,
    seed: Annotated[int, typer.Option(help="random seed of the holdout split")] = 0,
    neighbours: Annotated[int | None, typer.Option(
        min=3, help="poses per local calibration (dense data / --holdout; default 16)")] = None,
    corrector: Annotated[str | None, typer.Option(
        help="corrector(s) to evaluate, as `localcal eval --corrector` (all: every one side by side)")]
    = None,
    sigma_threshold_deg: Annotated[float, typer.Option(min=0.0, help="sigma_k flag threshold (deg)")] = 0.04,
    beta_targets: Annotated[str | None, typer.Option(
        help="targets of Fig. 12, e.g. '3,48' (default: median and largest sigma)")] = None,
    fmt: Annotated[str | None, typer.Option("--format", help="campaign | 6dof")] = None,
    preset: Annotated[str | None, typer.Option(help="6-DOF column preset, e.g. ipa-ur10")] = None,
    mapping: Annotated[Path | None, typer.Option(help="6-DOF column mapping TOML file")] = None,
    plate: Annotated[Path | None, typer.Option(help="nominal plate geometry (JSON/TOML)")] = None,
    tool: Annotated[str | None, typer.Option("--tool-mm", help="tool point 'x,y,z', mm")] = None,
    operator: Annotated[str | None, typer.Option(help="who measured (default: the session's record)")] = None,
    validation: Annotated[list[Path] | None, typer.Option(
        help="ISO 9283 validation session(s) (localcal validate plan/run) for the summary box")] = None,
    pdf: Annotated[bool, typer.Option("--pdf", help="also report.pdf, printed by headless Chromium")] = False,
    drift_correct: Annotated[bool, typer.Option(
        "--drift-correct", help="a session with drift checks: report it with its drift removed (as build)")]
    = False,
    json_out: JsonOpt = False,
) -> None:
    """The paper's figures for this data: report.html (self-contained) and PNGs in OUT; a session adds its
    weather and drift checks against run time (printed too)."""
    from collector.reporting import browser, environment, report, report_html
    from collector.services import offline

    exe = browser.require() if pdf else None  # before the work: say at once how to get Chromium

    poses = offline.load_data(data, fmt, preset, mapping, plate, tool, drift_correct=drift_correct)
    model = offline.resolve_model(robot, urdf, flange, poses.meta.get("model"))
    d = report_html.report_data(poses, model, solver=solver, holdout=holdout, seed=seed,
                                neighbours=neighbours, sigma_threshold_deg=sigma_threshold_deg,
                                beta_targets=_ints(beta_targets, "--beta-targets"), session=str(data),
                                corrector=corrector, operator=operator, validation=validation)
    warn(d["evaluation"]["warnings"])
    written = report_html.write_report(d, out)
    if exe is not None:
        browser.print_pdf(written[-1], out / "report.pdf", exe)
    if json_out:
        emit_json(d)
    else:
        report.print_renderable(environment.render(d.get("environment")))
        also = f" and {out / 'report.pdf'}" if exe is not None else ""
        typer.echo(f"wrote {written[-1]} and {len(written) - 1} figures{also}")


def cmd_simulate(
    plan: Annotated[Path | None, typer.Argument(help="plan.json or a SESSION folder (default: synthetic)")]
    = None,
    robot: Annotated[str, typer.Option(help="robot of the synthetic campaign")] = "kuka-lwr4p",
    targets: Annotated[str | None, typer.Option(help="targets to simulate, e.g. '0,5,48' (default 8)")]
    = None,
    offset_deg: Annotated[str | None, typer.Option(
        help="joint offsets o (deg), one per joint (default: the paper's)")] = None,
    gravity: Annotated[bool, typer.Option(help="add the gravity compliance of the true arm")] = False,
    rule: Annotated[str, typer.Option(help="scenario (1): flip (every 2nd fiducial in the nearest other "
                                           "configuration) | home (the solution nearest the home posture)")]
    = "flip",
    seed: Annotated[int, typer.Option(help="seed of the synthetic campaign")] = 0,
    out: OutOpt = None, json_out: JsonOpt = False,
) -> None:
    """Sect. 4.3: all IK solutions, perturbed joints, two scenarios, Fig. 14."""
    from collector.services import studies

    o = None if offset_deg is None else _signed_floats(offset_deg, "--offset-deg")
    res = studies.simulate_section43(plan, robot=robot, targets=_ints(targets, "--targets"), offset_deg=o,
                                     gravity=gravity, seed=seed, rule=rule)
    if out is not None:
        studies.write_pngs(out, {"fig14_simulation": studies.fig14(res)})
    if json_out:
        emit_json(res)
        return
    studies.print_simulation(res)


def _signed_floats(text: str, name: str) -> list[float]:
    from collector.formats import numbers, vectors

    return vectors.parse_vector(text, None, name, "deg, one per joint", numbers.ANGLE_LIMIT).tolist()


def cmd_study_domain(
    robot: Annotated[str, typer.Option(help="robot of the simulated cell")] = "ur10",
    spreads_deg: Annotated[str, typer.Option(help="fiducial spreads (deg, max joint offset)")] = "1,2,4,8,15",
    fiducials: Annotated[str, typer.Option(help="fiducial counts per target")] = "8,16",
    threshold_mm: Annotated[float, typer.Option(min=0.0, help="error to keep (median p, mm)")] = 0.1,
    targets: Annotated[int, typer.Option(min=2, help="targets per campaign")] = 6,
    tests: Annotated[int, typer.Option(min=1, help="test poses per target and distance")] = 6,
    error_scale: Annotated[float, typer.Option(min=0.0, help="scale of the hidden kinematic errors")] = 1.0,
    compliance: Annotated[float, typer.Option(min=0.0, help="gravity compliance (rad/N m)")] = 5e-6,
    noise_mm: Annotated[float, typer.Option(min=0.0, help="tracker noise per SMR (mm)")] = 0.025,
    real: Annotated[Path | None, typer.Option(help="dense real data (ipa-ur10 series B) for the same curve")]
    = None,
    seed: Annotated[int, typer.Option(min=0, help="first seed of the simulated cells")] = 0,
    seeds: Annotated[int, typer.Option(min=1, help="simulated cells (seeds SEED..SEED+N-1) the answer is "
                                               "pooled over, with a bootstrap interval")] = 20,
    out: OutOpt = None, json_out: JsonOpt = False,
) -> None:
    """How large may a local domain be? Error vs joint distance per fiducial pattern (F fiducials at
    ±spread) on simulated cells whose truth is known, pooled over seeds, and the answer with its interval.
    The patterns are a set: their order or repeats change nothing, nor which other patterns are listed."""
    from collector.services import studies

    res = studies.domain_study(robot=robot, spreads_deg=_floats(spreads_deg, "--spreads-deg"),
                               fiducials=_ints(fiducials, "--fiducials", minimum=1),
                               threshold_mm=threshold_mm,
                               n_targets=targets, n_tests=tests, error_scale=error_scale,
                               compliance_rad_per_nm=compliance, noise_mm=noise_mm, seed=seed, seeds=seeds,
                               real=real)
    if out is not None:
        studies.write_pngs(out, studies.domain_figures(res))
    if json_out:
        emit_json(res)
        return
    studies.print_domain(res)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the root app."""
    app.command("report")(cmd_report)
    app.command("simulate")(cmd_simulate)
    study_app.command("domain")(cmd_study_domain)
    app.add_typer(study_app, name="study")
