"""`localcal run` as a plain function: open the session and the devices, run the engine, close cleanly.

The CLI passes the prompt and the progress subscriber; tests and the demo call run_session directly.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from calib.kinematics import RobotModel
from calib.plan import Plan
from collector.campaign.engine import Engine, Prompt, RunOptions, RunResult, Subscriber
from collector.campaign.mcap_io import SegmentWriter
from collector.campaign.planning import verify_plan
from collector.campaign.session import Session, utc_now
from collector.errors import UserError
from drivers.base import DriverError, Robot, Tracker, one_line
from drivers.guard import JointEnvelope
from drivers.registry import open_robot, open_tracker

if TYPE_CHECKING:
    from drivers.sim.cell import Cell


@dataclass
class RunOutcome:
    result: RunResult | None  # None: nothing was run (the campaign was already complete)
    session: Session
    segment: Path | None
    message: str


def run_session(
    folder: Path,
    robot_url: str,
    tracker_url: str,
    *,
    plan: Plan | Path | None = None,
    options: RunOptions | None = None,
    resume: bool = False,
    prompt: Prompt | None = None,
    subscribers: tuple[Subscriber, ...] = (),
    cell: Cell | None = None,
    meta: dict | None = None,
    confirm: Callable[[str], bool] | None = None,
    force: bool = False,
    clock: Callable[[], float] | None = None,
) -> RunOutcome:
    """Run (or resume) the campaign of a session folder; every completed visit is on disk before the next.

    plan: a Plan or a plan file for a new folder (written to SESSION/plan.json; the same file again is
    fine, another one an error); cell: the in-process Cell behind fake URLs; confirm(host): asked before a
    real (non-loopback) robot is opened for motion. Before any connection the session is locked for this
    process (a second run is refused, naming the pid) and the plan is checked again: a plan edited after
    planning is refused, one whose checks fail (written with `plan --force`) runs only with force=True.
    Running on a session that already holds measurements needs resume=True; a complete one is not rerun.
    clock: the engine's wall clock (every:M-min drift checks), time.time unless a test drives it.
    """
    folder = Path(folder)
    session = Session.create(folder, plan, **(meta or {})) if plan is not None else Session.open(folder)
    with session.hold():
        return _run_held(session, folder, robot_url, tracker_url, options or RunOptions(), resume, prompt,
                         subscribers, cell, confirm, force, clock or time.time)


def _run_held(session: Session, folder: Path, robot_url: str, tracker_url: str, options: RunOptions,
              resume: bool, prompt: Prompt | None, subscribers: tuple[Subscriber, ...], cell: Cell | None,
              confirm: Callable[[str], bool] | None, force: bool, clock: Callable[[], float]) -> RunOutcome:
    rec = session.read()
    n_done = len(session.complete_poses(rec))
    if rec.state.measured and not resume:
        raise UserError(
            f"{folder}: already holds {n_done} of {session.plan.n_poses} poses complete "
            f"({len(rec.state.smr)} SMR measurements in {len(rec.segments)} segment(s)); continue with "
            f"`localcal run {folder} --robot ... --tracker ... --resume`, or give a new session folder")
    if resume and session.status(rec) == "complete":
        return RunOutcome(None, session, None, f"campaign complete: {n_done} of {session.plan.n_poses} "
                                               "poses measured; nothing to resume")
    p = session.plan
    forced = _check_plan(folder, p, force)
    tracker = open_tracker(tracker_url, cell=cell)
    if p.drift.get("nest_mm") is not None and not tracker.aims:
        raise UserError(f"{folder}: the plan's drift checks measure a nest SMR (plan --drift-nest), which "
                        f"{tracker_url} cannot aim at (it measures labelled holders): run it with an aiming "
                        "tracker (tpi://HOST), or plan with --reference-pose")
    if resume:
        session.repair_torn_segments()  # every earlier segment a complete MCAP file before a new one
    model = _model(p)
    envelope = JointEnvelope(p.envelope_lo_rad, p.envelope_hi_rad)
    robot = open_robot(robot_url, envelope=envelope, cell=cell, confirm=confirm,
                       model=p.robot.get("name") if robot_url.startswith("ur://") and model is not None
                       else None)
    n = len(robot.limits.lower_rad)
    if n != p.n_joints:
        raise UserError(f"{folder}: the plan is for {p.robot.get('name')} ({p.n_joints} joints), "
                        f"{robot_url} is a {n}-joint robot")
    with contextlib.ExitStack() as stack:
        stack.enter_context(robot)
        _check_model(folder, p, robot, robot_url)
        stack.enter_context(tracker)
        identity = _identity(tracker)
        path = session.next_segment_path()
        entry: dict[str, object] = {
                 "file": path.name, "started_utc": utc_now(), "stopped_utc": None, "stop_reason": None,
                 "robot_url": robot_url, **_controller(robot), "tracker_url": tracker_url,
                 "tracker_identity": identity,
                 "smr": options.smr, "resume": bool(resume), "forced_checks": "; ".join(forced) or None}
        writer = SegmentWriter(path, {k: str(v) for k, v in entry.items() if v is not None}, plan=p,
                               calibration_mm=session.calibration_mm())
        session.meta.setdefault("segments", []).append(entry)
        session.save_meta()
        engine = Engine(p, robot, tracker, (writer, *subscribers), options, rec.state, prompt, model,
                        clock=clock)
        result: RunResult | None = None
        try:
            if resume and rec.segments:
                engine.event("resume", f"resuming after {len(rec.segments)} segment(s): "
                             f"{n_done} poses complete", poses_complete=n_done)
            for failure in forced:
                engine.event("forced", f"run with a failed plan check (--force): {failure}")
            result = engine.run()
        finally:
            writer.close()
            entry["stopped_utc"] = utc_now()
            entry["stop_reason"] = result.reason if result is not None else "error"
            with contextlib.suppress(OSError):
                session.save_meta()
    return RunOutcome(result, session, path, _outcome_message(result, folder, robot_url, tracker_url))


def _outcome_message(result: RunResult, folder: Path, robot_url: str, tracker_url: str) -> str:
    again = f"`localcal run {folder} --robot {robot_url} --tracker {tracker_url} --resume`"
    if result.complete:
        return f"campaign complete: {result.poses_complete} of {result.poses_planned} poses measured"
    if result.finished and not result.skipped and not result.checks_done:
        return (f"campaign finished with drift check(s) not done (see `localcal session info`): "
                f"{result.poses_complete} of {result.poses_planned} poses measured; {again} does them")
    if result.finished:
        return (f"campaign finished with {len(result.skipped)} visit(s) skipped (see `localcal session "
                f"info`): {result.poses_complete} of {result.poses_planned} poses measured; {again} tries "
                "them again")
    return (f"campaign stopped ({result.reason}: {result.detail}); {result.poses_complete} of "
            f"{result.poses_planned} poses are on disk in {folder}; continue with {again}")


def _check_plan(folder: Path, plan: Plan, force: bool) -> list[str]:
    """Re-run the plan's checks before any motion; the failures a forced run goes on with."""
    verdict = verify_plan(plan)
    if verdict.problems:
        more = f" (and {len(verdict.problems) - 1} more)" if len(verdict.problems) > 1 else ""
        raise UserError(f"{folder}/plan.json was changed after planning: {verdict.problems[0]}{more}; "
                        "restore it, or plan again into a new session (`localcal plan ... -o NEW`)")
    failed = list(verdict.failed_checks)
    if failed and not force:
        more = f" (and {len(failed) - 1} more)" if len(failed) > 1 else ""
        raise UserError(f"{folder}: the plan fails its checks: {failed[0]}{more}; it was written with "
                        "`plan --force`: run it with `localcal run ... --force` only if you accept that")
    return failed


def _family(name: str) -> str:
    """A UR model name as its controller family: ur10e, UR10e and UR10 are all UR10 (the dashboard's
    `get robot model` names the family, not the series)."""
    name = name.strip().upper()
    return name[:-1] if len(name) > 1 and name.endswith("E") and name[-2].isdigit() else name


def _check_model(folder: Path, plan: Plan, robot: Robot, robot_url: str) -> None:
    """Refuse a plan made for another robot model than the controller reports (before the first move)."""
    reported = robot.controller_model()
    wanted = str(plan.robot.get("name", ""))
    if reported and wanted and _family(reported) != _family(wanted):
        raise UserError(f"{folder}: the plan is for {wanted}, but the controller at {robot_url} reports a "
                        f"{reported}; plan for this robot (`localcal plan ... --robot MODEL`)")


def _model(plan: Plan) -> RobotModel | None:
    """The plan's robot model when it is a built-in one whose URDF hash matches (for flange transforms)."""
    try:
        m = RobotModel.load(plan.robot.get("name", ""))
    except Exception:  # noqa: BLE001 - a custom URDF: no flange transforms, nothing else lost
        return None
    return m if m.urdf_sha256 == plan.robot.get("urdf_sha256") else None


def _controller(robot: Robot) -> dict[str, str | None]:
    """The robot controller's model and software version where the robot reports them (None where not),
    for the segment record and the report's header."""
    try:
        info = robot.info()
    except DriverError:  # informative only; the plan's model was checked by _check_model already
        return {"robot_controller_model": None, "robot_controller_version": None}
    return {"robot_controller_model": info.model, "robot_controller_version": info.software_version}


def _identity(tracker: Tracker) -> str:
    try:
        return tracker.status().identity
    except Exception as exc:  # noqa: BLE001 - identity is informative; a dead link shows at measure()
        return f"unknown ({one_line(exc)})"
