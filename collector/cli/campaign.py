"""`localcal run | session`: the measurement campaign and its session folders."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from collector.cli.output import emit_json
from collector.errors import UserError

session_app = typer.Typer(no_args_is_help=True,
                          help="Inspect a campaign session folder: info, verify, export-csv.")

SESSION_ARG = typer.Argument(help="session folder (plan.json, session.json, segment-*.mcap)")
JSON_OPT = typer.Option("--json", help="print the result as JSON, nothing else")


def run(
    session: Annotated[Path, SESSION_ARG],
    robot: Annotated[str, typer.Option(help="robot URL: fake, ur://HOST")],
    tracker: Annotated[str, typer.Option(help="tracker URL: fake, serial:PORT, tpi://HOST[:PORT] (a Leica "
                                         "emScon server; a 6DoF probe plan opens it with mode=6dof)")],
    smr: Annotated[str, typer.Option(
        help="auto: three SMRs on the plate; manual: the operator moves one")] = "auto",
    samples: Annotated[int | None, typer.Option(min=1, max=100_000, help="tracker samples averaged per SMR "
                                                "(default: the plan's)")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="continue a stopped campaign at its first "
                                         "unmeasured pose")] = False,
    plan: Annotated[Path | None, typer.Option(
        help="plan file for a new session folder (else SESSION/plan.json; the same file is fine)")] = None,
    plate: Annotated[Path | None, typer.Option(help="nominal plate (holders_mm) for the per-pose checks; "
                                               "default: the first complete pose")] = None,
    cell: Annotated[Path | None, typer.Option(
        help="cell TOML of a simulated cell (recorded; fake URLs use it)")] = None,
    retries: Annotated[int, typer.Option(min=0, max=20, help="extra tries of a failed measurement")] = 2,
    yes: Annotated[bool, typer.Option("--yes", help="confirm driving a real (non-loopback) robot without "
                                      "the question")] = False,
    force: Annotated[bool, typer.Option("--force", help="run a plan whose checks failed (written with "
                                        "`plan --force`); its failures are printed and recorded")] = False,
    on_drift: Annotated[str, typer.Option(
        help="a drift check (plan --drift-check) out of tolerance: record (an event, go on) | pause (ask "
        "the operator: re-home, re-register) | stop (resume goes on)")] = "record",
    aim_radius_mm: Annotated[float, typer.Option(
        min=0.1, max=1000.0, help="an aiming tracker (tpi://) points its beam at each SMR where the plan's "
        "tracker pose and the robot model put it, and searches this far about it")] = 25.0,
    json_out: Annotated[bool, JSON_OPT] = False,
) -> None:
    """Run the campaign of SESSION: move, settle, measure every pose; every completed pose is on disk.

    One run per session (a second one is refused while the first holds it). The plan is checked again
    before the first move; a real robot is driven only after --yes or 'y' typed at the terminal."""
    from rich.console import Console

    from collector.campaign.engine import ON_DRIFT, SMR_MODES, RunOptions
    from collector.campaign.progress import ProgressDisplay, render_summary
    from collector.campaign.runner import run_session
    from collector.reporting import report

    if smr not in SMR_MODES:
        raise UserError(f"--smr must be one of {', '.join(SMR_MODES)}, got {smr!r}")
    if on_drift not in ON_DRIFT:
        raise UserError(f"--on-drift must be one of {', '.join(ON_DRIFT)}, got {on_drift!r}")
    tracker = tracker_for_plan(tracker, session, plan)
    meta: dict = {}
    if plate is not None:
        from collector.campaign.session import plate_file_holders

        meta["plate"] = {"holders_mm": plate_file_holders(plate), "file": str(plate)}
    if cell is not None:
        meta["cell"] = str(cell)
    in_process = None
    if cell is not None and (robot.startswith("fake") or tracker.startswith("fake")):
        from drivers.registry import shared_cell

        in_process = shared_cell(cell)

    from collector.cli.hardware import confirm_real_robot

    console = Console(stderr=True, soft_wrap=True)
    confirm = confirm_real_robot(yes, "run the campaign of " + str(session).replace("{", "{{")
                                 + " on the REAL robot at {host}? The arm moves on its own")
    options = RunOptions(smr=smr, samples=samples, retries=retries, on_drift=on_drift,
                         aim_radius_mm=aim_radius_mm)
    with ProgressDisplay(console) as display:
        out = run_session(session, robot, tracker, plan=plan, options=options, resume=resume,
                          prompt=display.ask, subscribers=(display,), cell=in_process, meta=meta,
                          confirm=confirm, force=force)
    res = out.result
    if json_out:
        emit_json({"session": str(session), "message": out.message, "segment": str(out.segment or ""),
                    "result": None if res is None else {
                        "reason": res.reason, "detail": res.detail, "visits_done": res.visits_done,
                        "poses_complete": res.poses_complete, "poses_planned": res.poses_planned,
                        "skipped": [{"visit": v, "reason": r} for v, r in sorted(res.skipped.items())],
                        "faults": res.faults, "timing_s": res.timing}})
    elif res is not None:
        report.print_renderable(render_summary(res, str(out.segment)), err=True)
    if res is None or res.complete:
        if not json_out:
            typer.echo(out.message)
        return
    typer.echo(f"localcal: {out.message}", err=True)
    if res.interrupted:
        sys.exit(130)
    sys.exit(1)


def tracker_for_plan(tracker: str, session: Path, plan: Path | None) -> str:
    """A tpi:// URL without mode= opens in 3d: for a 6DoF probe plan, mode=6dof is added."""
    if not tracker.startswith("tpi://") or "mode=" in tracker:
        return tracker
    from calib.plan import PLAN_FILE, load_plan

    try:
        sixdof = load_plan(plan or session / PLAN_FILE).sixdof
    except (OSError, ValueError):
        return tracker  # the run reports the plan's problem itself
    if not sixdof:
        return tracker
    return tracker + ("&" if "?" in tracker else "?") + "mode=6dof"


@session_app.command("info")
def session_info(session: Annotated[Path, SESSION_ARG], json_out: Annotated[bool, JSON_OPT] = False) -> None:
    """Plan summary, segments, poses complete / planned, stop reasons, faults (read-only)."""
    from collector.campaign.session import info

    d = info(session)
    if d["plan_changed"]:
        typer.echo(f"localcal: warning: {d['plan_changed']}", err=True)
    if json_out:
        emit_json(d)
        return
    p, c = d["plan"], d["counts"]
    running = f"running (pid {d['running_pid']}), " if d["running_pid"] is not None else ""
    n_skipped = len(d["skipped"])
    typer.echo(f"{d['session']}: {running}{d['status']}, {d['poses_complete']} of {d['poses_planned']} poses "
               f"complete, {d['visits_todo']} visits to do"
               + (f" ({n_skipped} of them skipped: --resume tries them again)" if n_skipped else ""))
    typer.echo(f"plan: {p['robot']}, {p['targets']} targets, {p['poses']} poses, {p['visits']} visits "
               f"(order {p['order']}), {p['samples']} samples per SMR")
    typer.echo(f"faults {c['faults']}, skipped visits {c['skips']}, tracker faults retried "
               f"{c['tracker_faults_retried']}, robot reconnects {c['reconnects']}")
    for s in d["segments"]:
        repaired = s["repaired"]
        typer.echo(f"  {s['file']}: {s['records']} records, {s['started_utc'] or '?'} .. "
                   f"{s['stopped_utc'] or '?'}, stop: {s['stop_reason']}"
                   + (f" ({s['stop_detail']})" if s["stop_detail"] else "")
                   + (f", repaired {repaired.get('utc', '')} ({repaired.get('bytes_cut')} bytes cut)"
                      if isinstance(repaired, dict) else "")
                   + f", faults {s['faults']}, skips {s['skips']}, tracker faults retried "
                   f"{s['tracker_faults_retried']}, reconnects {s['reconnects']}")
    for s in d["skipped"]:
        typer.echo(f"  skipped visit {s['visit']} (pose {s['pose']}): {s['reason']}")
    for line in env_lines(d["env"]) + drift_lines(d["drift"]):
        typer.echo(line)


def env_lines(env: dict) -> list[str]:
    """The weather's range over the campaign, one line (nothing when the tracker reported none)."""
    parts = [f"{name} {v['min']:.{dec}f}..{v['max']:.{dec}f} {unit}"
             for key, name, unit, dec in (("temperature_c", "air", "°C", 2), ("pressure_mbar", "pressure",
                                                                              "mbar", 1),
                                          ("humidity_pct", "humidity", "%RH", 0))
             if (v := env.get(key))]
    n = max((v["n"] for v in env.values() if v), default=0)
    return [f"weather over {n} visits: " + ", ".join(parts)] if parts else []


def drift_lines(drift: dict | None) -> list[str]:
    if not drift:
        return []
    worst = drift["max_rms_mm"]
    return [f"drift checks every {drift['every']}: {drift['recorded']} of {drift['planned']} reference "
            f"visits, {drift['out_of_tolerance']} out of tolerance"
            + (f", largest {worst:.3f} mm RMS" if worst is not None else "")
            + (f", rate {rate:.3f} mm/h" if (rate := drift.get("drift_rate_mm_per_h")) is not None else "")]


@session_app.command("verify")
def session_verify(
    session: Annotated[Path, SESSION_ARG], json_out: Annotated[bool, JSON_OPT] = False,
    repair: Annotated[bool, typer.Option("--repair", help="first rewrite torn segments (kill -9, power cut) "
                                         "as complete MCAP files, every record kept")] = False,
) -> None:
    """Read every recording (truncated ones too): complete poses kept, what was cut and where; exit 1 if
    anything is wrong (said on stderr)."""
    from collector.campaign.session import Session, verify

    repaired = Session.open(session).repair_torn_segments() if repair else []
    d = verify(session)
    if repair:
        d["repaired"] = repaired
    if json_out:
        emit_json(d)
    else:
        for r in repaired:
            typer.echo(f"{r['file']}: repaired, {r['messages_kept']} messages kept, {r['bytes_cut']} bytes "
                       "of a partial record cut")
        for s in d["segments"]:
            state = (f"being written by pid {s['being_written_by']}" if s["being_written_by"] is not None
                     else "finished" if s["standard_readable"] else s["cut"] or s["incomplete"])
            typer.echo(f"{s['file']}: {s['records']} complete records ({s['smr_records']} SMR), {state}")
        typer.echo(f"{d['poses_complete']} of {d['poses_planned']} poses complete"
                   + (f"; partial poses (some holders only): {d['poses_partial']}" if d["poses_partial"]
                      else "")
                   + (f"; {d['duplicates_ignored']} duplicate records ignored" if d["duplicates_ignored"]
                      else ""))
    if not d["ok"]:
        for p in d["problems"]:
            typer.echo(f"localcal: verify: {p}", err=True)
        sys.exit(1)


@session_app.command("export-csv")
def session_export_csv(
    session: Annotated[Path, SESSION_ARG],
    out: Annotated[Path, typer.Option("--out", "-o", help="campaign CSV to write (overwritten)")],
    json_out: Annotated[bool, JSON_OPT] = False,
) -> None:
    """The campaign CSV of every complete pose (what import / build / eval read), in plan order; a 6DoF
    probe session: the canonical 6-DOF CSV (the plan's tool offset applied)."""
    from collector.campaign.session import read_poses
    from collector.formats.campaign_csv import write_campaign_csv
    from collector.formats.sixdof import write_6dof_csv

    poses = read_poses(session)
    (write_campaign_csv if poses.smr_mm is not None else write_6dof_csv)(poses, out)
    if json_out:
        emit_json({"session": str(session), "out": str(out), "poses": len(poses)})
    else:
        typer.echo(f"{len(poses)} poses written to {out}")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the root app."""
    app.command("run")(run)
    app.add_typer(session_app, name="session")
