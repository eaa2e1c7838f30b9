"""`localcal run` as a plain function: open the session and the devices, run the engine, close cleanly.

The CLI passes the prompt and the progress subscriber; tests and the demo call run_session directly.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

from calib.kinematics import RobotModel
from calib.plan import Plan
from collector.campaign.engine import Engine, Prompt, RunOptions, RunResult, Subscriber
from collector.campaign.mcap_io import SegmentWriter
from collector.campaign.session import Session, utc_now
from collector.errors import UserError
from drivers.base import one_line
from drivers.guard import JointEnvelope
from drivers.registry import open_robot, open_tracker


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
    cell: object | None = None,
    meta: dict | None = None,
) -> RunOutcome:
    """Run (or resume) the campaign of a session folder; every completed visit is on disk before the next.

    plan: a Plan or a plan file for a new folder (written to SESSION/plan.json; the same file again is
    fine, another one an error); cell: the in-process Cell behind fake URLs.
    Running on a session that already holds measurements needs resume=True; a complete one is not rerun.
    """
    folder = Path(folder)
    session = Session.create(folder, plan, **(meta or {})) if plan is not None else Session.open(folder)
    options = options or RunOptions()
    rec = session.read()
    n_done = len(session.complete_poses(rec))
    if rec.state.smr and not resume:
        raise UserError(
            f"{folder}: already holds {n_done} of {session.plan.n_poses} poses complete "
            f"({len(rec.state.smr)} SMR measurements in {len(rec.segments)} segment(s)); continue with "
            f"`localcal run {folder} --robot ... --tracker ... --resume`, or give a new session folder")
    if resume and session.status(rec) == "complete":
        return RunOutcome(None, session, None, f"campaign complete: {n_done} of {session.plan.n_poses} "
                                               "poses measured; nothing to resume")
    p = session.plan
    model = _model(p)
    envelope = JointEnvelope(p.envelope_lo_rad, p.envelope_hi_rad)
    robot = open_robot(robot_url, envelope=envelope, cell=cell, model=p.robot.get("name") if
                       robot_url.startswith("ur://") and model is not None else None)
    n = len(robot.limits.lower_rad)
    cell_model = getattr(getattr(robot, "cell", None), "model", None)
    if n != p.n_joints or (cell_model is not None and cell_model.name != p.robot.get("name")):
        what = cell_model.name if cell_model is not None else f"a {n}-joint robot"
        raise UserError(f"{folder}: the plan is for {p.robot.get('name')} ({p.n_joints} joints), "
                        f"{robot_url} is {what}")
    tracker = open_tracker(tracker_url, cell=cell)
    with contextlib.ExitStack() as stack:
        stack.enter_context(robot)
        stack.enter_context(tracker)
        identity = _identity(tracker)
        path = session.next_segment_path()
        entry = {"file": path.name, "started_utc": utc_now(), "stopped_utc": None, "stop_reason": None,
                 "robot_url": robot_url, "tracker_url": tracker_url, "tracker_identity": identity,
                 "smr": options.smr, "resume": bool(resume)}
        writer = SegmentWriter(path, {k: v for k, v in entry.items() if v is not None})
        session.meta.setdefault("segments", []).append(entry)
        session.save_meta()
        engine = Engine(p, robot, tracker, (writer, *subscribers), options, rec.state, prompt, model)
        result: RunResult | None = None
        try:
            if resume and rec.segments:
                engine.event("resume", f"resuming after {len(rec.segments)} segment(s): "
                             f"{n_done} poses complete", poses_complete=n_done)
            result = engine.run()
        finally:
            writer.close()
            entry["stopped_utc"] = utc_now()
            entry["stop_reason"] = result.reason if result is not None else "error"
            with contextlib.suppress(OSError):
                session.save_meta()
    again = f"`localcal run {folder} --robot {robot_url} --tracker {tracker_url} --resume`"
    if result.complete:
        msg = f"campaign complete: {result.poses_complete} of {result.poses_planned} poses measured"
    elif result.finished:
        msg = (f"campaign finished with {len(result.skipped)} visit(s) skipped (see `localcal session "
               f"info`): {result.poses_complete} of {result.poses_planned} poses measured; {again} tries "
               "them again")
    else:
        msg = (f"campaign stopped ({result.reason}: {result.detail}); {result.poses_complete} of "
               f"{result.poses_planned} poses are on disk in {folder}; continue with {again}")
    return RunOutcome(result, session, path, msg)


def _model(plan: Plan) -> RobotModel | None:
    """The plan's robot model when it is a built-in one whose URDF hash matches (for flange transforms)."""
    try:
        m = RobotModel.load(plan.robot.get("name", ""))
    except Exception:  # noqa: BLE001 - a custom URDF: no flange transforms, nothing else lost
        return None
    return m if m.urdf_sha256 == plan.robot.get("urdf_sha256") else None


def _identity(tracker: object) -> str:
    try:
        return tracker.status().identity  # type: ignore[attr-defined]
    except Exception as exc:  # noqa: BLE001 - identity is informative; a dead link shows at measure()
        return f"unknown ({one_line(exc)})"
