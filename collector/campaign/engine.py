"""The campaign engine: one small interpreter of a plan's visits against the Robot / Tracker protocols.

For every visit not yet recorded (resume = skip what the recordings already hold): check the move
(drivers.guard, the plan's envelope), move in joint space, settle, measure the visit's holders (N samples
averaged, std kept; manual mode prompts the operator and waits for beam lock), read the joints back, run
the per-pose checks, and emit records (collector.campaign.records) to the subscribers, then a checkpoint.
No typer or rich here: the caller passes a prompt function and subscribers, so tests drive it directly.

A 6DoF probe plan (plan.sixdof) measures the probe's pose once per visit (tracker.measure_pose, retried
like a holder) and records it on /pose. Every visit records the weather (/env) as the tracker reported it
with the measurement, else its status temperature. Reference visits (plan.drift) go before their visit:
the reference pose measured again (three SMRs or the probe), or a fixed nest SMR (plan.drift.nest_mm,
tracker frame: the robot does not move; an aiming tracker only), compared with the first reference visit
(/drift); out of tolerance is a "drift" event and, per RunOptions.on_drift, the run goes on (record), asks
the operator (pause) or stops (reason "drift"; --resume goes on with the next reference visit). Checks
every:N-targets go where the plan put them; every:M-min ones come by the run clock (Engine's `clock`,
wall time): before a visit when M minutes have passed since the last recorded one (at once after a resume
if overdue), and one at the end: a campaign is done (CampaignState.done, session status "complete") only
with that closing check after its last visit, so a run stopped before it leaves it to the resume.

Aiming: an aiming tracker (tracker.aims) gets an Aim for every SMR, where it should be in the tracker frame
by the plan's tracker pose (plan.extra.tracker_pose), its plate (check_setup.holders_mm, flange frame) and
the robot model's forward kinematics, searched within RunOptions.aim_radius_mm; "reflector not found" is a
MeasurementFailed like any other (retried, then the visit skipped). A plan without a tracker pose sends no
aims. The tracker pose is learnt as the SMRs come (Aimer.refit): once three non-collinear SMRs are
measured (one plate), every aim uses the rigid fit of all measured centres (this run's and the earlier
segments') to their FK-predicted positions, so a roughly registered tracker (off by more than the search
radius) costs only the visits before the first plate; a fit whose worst residual exceeds the radius is
refused (the planned pose again). Both are "aim" events with the fitted pose.

Faults, as documented for `localcal run`:
  MotionRejected (outside envelope / limits)         the visit is skipped, with its reason (an event)
  MeasurementFailed (beam broken, not locked ...)    retried `retries` times, then the visit is skipped
  MeasurementOverdue (deadline passed)               not retried (a talking tracker stays so); the visit is
                                                     skipped, and two in a row stop the campaign
A skip lasts for one run: --resume tries the skipped visits again (a person in the beam, a controller
that refused a move while reconnecting), so a transient fault never costs a pose.
  ProtectiveStop, ConnectionLost, other DriverError  the campaign stops (robot stopped, reason recorded)
  ProgramStopped (pendant or dashboard Stop)         the same, recorded as "stopped at the controller"
  Ctrl-C, SIGTERM, SIGHUP, end of input at a prompt  the same: stop, record why, exit; --resume goes on
Recoverable faults are events too: every tracker line the client retried or discarded ("tracker_fault",
with its count) and every re-established robot link ("reconnect"), so the summary counts them all.
A visit's records are emitted together once all its holders are measured, so a stop in the middle of a
visit loses only that visit (done again on resume), never a recorded one.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol, overload, runtime_checkable

import numpy as np
from scipy.spatial.transform import Rotation

from calib import se3, triplet
from calib.errors import InputError
from calib.kinematics import RobotModel
from calib.plan import HOLDERS, Plan
from collector.campaign.records import (
    BASE,
    CHECKPOINT,
    FLANGE,
    PROBE,
    TRACKER,
    Record,
    floats,
    frame_transform,
    probe_fields,
)
from drivers import guard
from drivers.base import (
    AIM_RADIUS_MM,
    NEST_HOLDER,
    Aim,
    ConnectionLost,
    DriverError,
    Measurement,
    MeasurementFailed,
    MeasurementOverdue,
    MotionRejected,
    PoseMeasurement,
    ProgramStopped,
    ProtectiveStop,
    Robot,
    Tracker,
    TrackerMode,
    TrackerState,
    Weather,
    one_line,
    stop_on_signals,
)

Subscriber = Callable[[Record], None]
Prompt = Callable[[str], None]  # show the message, return when the operator has acted (Enter)


@runtime_checkable
class PoseTracker(Protocol):
    """A tracker that also measures a 6DoF probe's pose (drivers.tpi.client with mode=6dof)."""

    def measure_pose(self, n_samples: int = 50) -> PoseMeasurement: ...


class SmrMode(StrEnum):
    """auto: three SMRs on the plate; manual: one SMR moved by the operator at a prompt."""

    AUTO = "auto"
    MANUAL = "manual"


SMR_MODES = tuple(SmrMode)


class StopReason(StrEnum):
    """Why a run ended: the value is what the session files and `--json` record."""

    FINISHED = "finished"
    INTERRUPTED = "interrupted"  # Ctrl-C
    SIGNAL_SIGTERM = "signal SIGTERM"  # a supervisor's signal (drivers.base.STOP_SIGNALS)
    SIGNAL_SIGHUP = "signal SIGHUP"
    END_OF_INPUT = "end_of_input"
    PROTECTIVE_STOP = "protective_stop"
    STOPPED_AT_CONTROLLER = "stopped_at_controller"
    CONNECTION_LOST = "connection_lost"
    TRACKER_UNRESPONSIVE = "tracker_unresponsive"
    DRIFT = "drift"  # a drift check out of tolerance with --on-drift stop
    DRIVER_ERROR = "driver_error"
    ERROR = "error"  # a bug or an aborted prompt: recorded, then raised

    @classmethod
    def signal(cls, signum: int) -> StopReason:
        return cls(f"signal {signal.Signals(signum).name}")

    @property
    def interrupted(self) -> bool:
        """Stopped by the operator or a supervisor (Ctrl-C, a signal)."""
        return self is StopReason.INTERRUPTED or self.value.startswith("signal ")


ON_DRIFT = ("record", "pause", "stop")


OVERDUE_STOP = 2  # measurements in a row past their deadline: the tracker is not measuring, stop


class TrackerUnresponsive(DriverError):
    """Measurements keep missing their deadline: the campaign stops rather than skip every visit."""


class DriftStop(Exception):
    """A drift check was out of tolerance and --on-drift stop: the campaign stops (resume goes on)."""


class OperatorGone(Exception):
    """End of input at an operator prompt: nobody can answer, so the campaign stops as on Ctrl-C."""


@dataclass
class RunOptions:
    """How `run` measures: SMR handling, samples, retries, check tolerances."""

    smr: str = SmrMode.AUTO  # auto: three SMRs on the plate; manual: one SMR moved by the operator
    samples: int | None = None  # None: the plan's
    retries: int = 2  # extra tries of a failed measurement before the visit is skipped
    joint_tol_deg: float = 0.01  # actual vs commanded joints
    plate_tol_mm: float = 0.5  # inter-SMR distances vs the plate geometry
    remeasures: int = 3  # manual mode: re-measure prompts before a misfit visit is skipped
    lock_timeout_s: float = 60.0  # manual mode: wait this long for beam lock after the prompt
    move_timeout_s: float = 120.0
    on_drift: str = "record"  # a drift check out of tolerance: record (an event), pause (ask), stop
    aim_radius_mm: float = AIM_RADIUS_MM  # an aiming tracker searches this far about each predicted SMR


@dataclass
class CampaignState:
    """What is recorded so far (all segments): SMR measurements by (pose, holder), 6DoF probe poses by
    pose, drift reference visits by their number, skipped visits."""

    smr: dict[tuple[int, int], dict] = field(default_factory=dict)
    skipped: dict[int, str] = field(default_factory=dict)  # visit -> reason
    plate: triplet.PlateGeometry | None = None
    probe: dict[int, dict] = field(default_factory=dict)  # pose -> its /pose record (6DoF plans)
    drift: dict[int, dict] = field(default_factory=dict)  # reference visit k -> its /drift record
    closed: bool = False  # a closing reference visit (before visit V: the end) is after the last visit record

    @property
    def measured(self) -> bool:
        """Anything recorded at all (a new run on it must be a resume)."""
        return bool(self.smr or self.probe)

    def recorded(self, pose: int) -> list[int]:
        return [h for h in HOLDERS if (pose, h) in self.smr]

    def complete(self, pose: int) -> bool:
        return pose in self.probe or all((pose, h) in self.smr for h in HOLDERS)

    def todo(self, plan: Plan, *, with_skipped: bool = False) -> list[int]:
        """Visits still to do, in plan order: some holder not yet recorded, or a 6DoF pose not yet (and
        not skipped, unless with_skipped: a new run tries the visits an earlier one skipped)."""
        return [v for v, (p, hs) in enumerate(zip(plan.visit_pose, plan.visit_holders, strict=True))
                if (with_skipped or v not in self.skipped)
                and (int(p) not in self.probe if not hs else any((int(p), h) not in self.smr for h in hs))]

    def references_todo(self, plan: Plan) -> list[int]:
        """Reference visits (drift checks) not yet recorded."""
        return [k for k in range(len(plan.drift.get("before_visits", []))) if k not in self.drift]

    def done(self, plan: Plan) -> bool:
        """Nothing left for a resume: every visit recorded and every drift check done, an every:M-min
        plan's closing check (by the clock) after the last visit recorded."""
        if self.todo(plan, with_skipped=True):
            return False
        if plan.drift_minutes is not None:
            return self.closed
        return not self.references_todo(plan)

    def baseline(self) -> dict | None:
        """The first recorded reference visit: what the others are compared with."""
        return self.drift[min(self.drift)] if self.drift else None


@dataclass
class RunResult:
    reason: StopReason
    detail: str
    visits_done: int
    poses_complete: int
    poses_planned: int
    skipped: dict[int, str]
    faults: int
    timing: dict[str, float]
    tracker_faults: int = 0  # recoverable tracker-line faults retried by the client
    reconnects: int = 0  # robot links re-established during the run
    checks_done: bool = True  # every drift check done (an every:M-min plan's closing one included)

    @property
    def interrupted(self) -> bool:
        """Stopped by the operator or a supervisor (Ctrl-C, a signal): the shell's 130 exit code."""
        return self.reason.interrupted

    @property
    def finished(self) -> bool:
        """Every visit was tried (some may have been skipped)."""
        return self.reason is StopReason.FINISHED

    @property
    def complete(self) -> bool:
        """Every planned pose is measured and every drift check done: nothing left for --resume."""
        return self.finished and self.poses_complete == self.poses_planned and self.checks_done


class _Skip(Exception):
    """This visit cannot be measured: skip it with the reason."""


MIN_SPREAD_MM = 5.0  # the points' second principal spread (RMS): below it they are (nearly) collinear


@dataclass(frozen=True)
class PoseFit:
    """A rigid fit of the tracker pose Y (tracker -> robot base) to measured SMR centres."""

    Y: np.ndarray  # (4, 4)
    residual_mm: np.ndarray  # (n,) |Y p_tracker - FK(q) holder| of every point
    n: int

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(np.mean(self.residual_mm ** 2)))

    @property
    def max_mm(self) -> float:
        return float(self.residual_mm.max())


def fit_tracker_pose(tracker_mm: np.ndarray, base_mm: np.ndarray) -> PoseFit | None:
    """The least-squares rigid Y with base ~ Y tracker (Kabsch, scipy's align_vectors on the centred
    points); None with fewer than 3 points or (nearly) collinear ones (the rotation about them is free)."""
    P, B = np.asarray(tracker_mm, dtype=float), np.asarray(base_mm, dtype=float)
    if len(P) < 3:
        return None
    cp, cb = P.mean(axis=0), B.mean(axis=0)
    spread = np.linalg.svd(P - cp, compute_uv=False)
    if spread[1] / np.sqrt(len(P)) < MIN_SPREAD_MM:
        return None
    R = Rotation.align_vectors(B - cb, P - cp)[0].as_matrix()
    Y = se3.make(R, cb - R @ cp)
    return PoseFit(Y, np.linalg.norm(P @ R.T + Y[:3, 3] - B, axis=1), len(P))


@dataclass
class Aimer:
    """Where each plate SMR should be in the tracker frame: Y^-1 FK(q) holder. Y starts as the plan's
    tracker pose and is refined from the SMRs measured so far (refit): a roughly registered tracker is
    learnt after the first plate (three non-collinear SMRs), so the search radius can stay small."""

    Y_planned: np.ndarray  # (4, 4) tracker -> robot base, as planned
    holders_mm: np.ndarray  # (3, 3) flange frame
    model: RobotModel
    radius_mm: float
    fit: PoseFit | None = field(default=None, init=False)  # the refined pose in use; None: the planned one
    _tracker: list[np.ndarray] = field(default_factory=list, init=False)  # measured centres (n, 3) per add
    _base: list[np.ndarray] = field(default_factory=list, init=False)  # their FK-predicted positions

    @classmethod
    def of(cls, plan: Plan, model: RobotModel | None, radius_mm: float) -> Aimer | None:
        """None when the plan has no tracker pose or plate, or the robot model is not known."""
        pose = plan.extra.get("tracker_pose")
        holders = plan.check_setup.get("holders_mm")
        if model is None or pose is None or holders is None:
            return None
        v = np.asarray(pose, dtype=float)
        Y = se3.from_rotvec(np.radians(v[3:]), v[:3])
        return cls(Y, np.asarray(holders, dtype=float), model, float(radius_mm))

    @property
    def Y(self) -> np.ndarray:
        """Tracker -> robot base, the pose aimed with: the adopted fit, else the planned pose."""
        return self.fit.Y if self.fit is not None else self.Y_planned

    @property
    def n_points(self) -> int:
        return sum(len(p) for p in self._tracker)

    def predict(self, q_rad: np.ndarray, holders: np.ndarray) -> np.ndarray:
        """(n, 3) base-frame SMR centres by the robot model: FK(q_i) holder_i, vectorized."""
        T = self.model.fk(np.asarray(q_rad, dtype=float))
        H = self.holders_mm[np.asarray(holders, dtype=int) - 1]
        return (T[..., :3, :3] @ H[..., None])[..., 0] + T[..., :3, 3]

    def add(self, points_mm: np.ndarray, q_rad: np.ndarray, holders: np.ndarray) -> None:
        """Measured SMR centres (n, 3, tracker frame) with the joints read back (n, J) and their holders."""
        if len(points_mm):
            self._tracker.append(np.asarray(points_mm, dtype=float).reshape(-1, 3))
            self._base.append(self.predict(q_rad, holders))

    def refit(self) -> PoseFit | None:
        """Fit Y to every point added so far; adopt it when its worst residual is within the search radius
        (else aim by the planned pose again: a mislabelled point or a wrong plate). The fit, or None."""
        if not self._tracker:
            return None
        f = fit_tracker_pose(np.concatenate(self._tracker), np.concatenate(self._base))
        if f is None:
            return None
        self.fit = f if f.max_mm <= self.radius_mm else None
        return f

    def smr(self, q_rad: np.ndarray, holder: int) -> Aim:
        point = se3.apply(se3.inv(self.Y), self.predict(np.asarray(q_rad)[None], np.array([holder]))[0])
        return Aim(np.asarray(point, dtype=float), self.radius_mm)


class Engine:
    """Interpret a plan's visits; emit records to subscribers (see the module docstring)."""

    def __init__(
        self,
        plan: Plan,
        robot: Robot,
        tracker: Tracker,
        subscribers: Sequence[Subscriber] = (),
        options: RunOptions | None = None,
        state: CampaignState | None = None,
        prompt: Prompt | None = None,
        model: RobotModel | None = None,
        sleep: Callable[[float], None] = time.sleep,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.plan, self.robot, self.tracker = plan, robot, tracker
        self.subscribers = list(subscribers)
        self.options = options or RunOptions()
        if self.options.smr not in SMR_MODES:
            raise InputError(f"--smr must be one of {', '.join(SMR_MODES)}, got {self.options.smr!r}")
        if self.options.smr == SmrMode.MANUAL and prompt is None:
            raise InputError("manual SMR mode needs an operator prompt")
        if self.options.on_drift not in ON_DRIFT:
            raise InputError(f"--on-drift must be one of {', '.join(ON_DRIFT)}, got "
                             f"{self.options.on_drift!r}")
        if self.options.on_drift == "pause" and prompt is None:
            raise InputError("--on-drift pause needs an operator prompt")
        if plan.sixdof and self.options.smr == SmrMode.MANUAL:
            raise InputError("a 6DoF probe plan has no SMRs to move: --smr manual does not apply")
        nest = plan.drift.get("nest_mm")
        if nest is not None and not tracker.aims:
            raise InputError("the plan's drift checks measure a nest SMR (plan --drift-nest): this tracker "
                             "cannot aim at it (serial trackers measure labelled holders); use tpi://HOST")
        self.state = state or CampaignState()
        self.prompt = prompt
        self.model = model
        self.sleep = sleep
        self.clock = clock  # wall seconds: every:M-min drift checks and the reference visits' time_ns
        minutes = plan.drift_minutes
        self._every_s = None if minutes is None else 60.0 * minutes
        self.aimer = Aimer.of(plan, model, self.options.aim_radius_mm) if tracker.aims else None
        self._aim_logged: tuple[bool, int] | None = None  # the last aim event: (adopted, points)
        self.samples = int(self.options.samples or plan.samples)
        self.envelope = guard.JointEnvelope(plan.envelope_lo_rad, plan.envelope_hi_rad)
        self.faults = 0
        self.tracker_faults = 0
        self.reconnects = 0
        self._overdue = 0
        self._robot_reconnects = self._robot_reconnect_count()
        self.n_complete = sum(self.state.complete(p) for p in range(plan.n_poses))
        self.last_rms_mm: float | None = None
        self._smr_in: int | None = None  # manual mode: the holder the one SMR sits in
        self.timing = {"move_s": 0.0, "settle_s": 0.0, "measure_s": 0.0, "wait_s": 0.0, "total_s": 0.0}

    # ---- records ---------------------------------------------------------------------------------
    def emit(self, topic: str, data: dict) -> None:
        rec = Record(topic, data)
        for sub in self.subscribers:
            sub(rec)

    def event(self, kind: str, detail: str = "", **fields: object) -> None:
        if kind in ("fault", "skip", "remeasure"):
            self.faults += 1
        elif kind == "tracker_fault":
            count = fields.get("count", 1)
            self.tracker_faults += count if isinstance(count, int) else 1
        elif kind == "reconnect":
            self.reconnects += 1
        self.emit("/event", {"kind": kind, "detail": detail, **fields})

    # ---- the run ---------------------------------------------------------------------------------
    def run(self) -> RunResult:
        """Do every visit still to do; stop cleanly on a stop condition. Never raises for device faults."""
        todo = self.state.todo(self.plan, with_skipped=True)
        retried = sorted(set(todo) & set(self.state.skipped))
        for v in retried:  # this run's own skips are recorded afresh
            del self.state.skipped[v]
        t0 = time.perf_counter()
        refs = self.state.references_todo(self.plan) if self._every_s is None else []
        self.event("start", f"{len(todo)} of {len(self.plan.visit_pose)} visits to do"
                   + (f" ({len(retried)} skipped before, tried again)" if retried else "")
                   + (f", {len(refs)} reference visits (drift checks)" if refs else ""),
                   visits_todo=len(todo), visits_retried=retried, smr=self.options.smr, samples=self.samples,
                   probe=TrackerMode.POSE_6DOF if self.plan.sixdof else TrackerMode.POINT_3D)
        reason, detail, done = StopReason.FINISHED, "", 0
        error: Exception | None = None
        steps = self._steps(todo, refs)
        try:
            self._learn_recorded()
            with stop_on_signals(self.robot):  # SIGTERM/SIGHUP raise; any exit by exception stops the arm
                for k, (kind, v) in enumerate(steps):
                    if kind == "reference":
                        self._reference(v, int(self.plan.drift["before_visits"][v]))
                        self.emit(CHECKPOINT, self._progress(k + 1, len(steps), None, t0))
                        continue
                    if self._reference_due():
                        self._reference(self._next_reference(), v)
                    self._visit(v)
                    done += 1
                    self.emit(CHECKPOINT, self._progress(k + 1, len(steps), v, t0))
                if self._every_s is not None and (steps or not self.state.closed):  # by the clock: the
                    self._reference(self._next_reference(), len(self.plan.visit_pose))  # last one at the end
        except KeyboardInterrupt as exc:
            signum = getattr(exc, "signum", None)
            reason = StopReason.signal(signum) if signum else StopReason.INTERRUPTED
            detail = "stopped by the operator (Ctrl-C)" if not signum else f"stopped by {reason}"
        except OperatorGone as exc:
            reason, detail = StopReason.END_OF_INPUT, one_line(exc)
        except DriftStop as exc:
            reason, detail = StopReason.DRIFT, one_line(exc)
        except ProtectiveStop as exc:
            reason, detail = StopReason.PROTECTIVE_STOP, one_line(exc)
        except ProgramStopped as exc:
            reason, detail = StopReason.STOPPED_AT_CONTROLLER, f"stopped at the controller: {one_line(exc)}"
        except ConnectionLost as exc:
            reason, detail = StopReason.CONNECTION_LOST, one_line(exc)
        except TrackerUnresponsive as exc:
            reason, detail = StopReason.TRACKER_UNRESPONSIVE, one_line(exc)
        except DriverError as exc:
            reason, detail = StopReason.DRIVER_ERROR, one_line(exc)
        except Exception as exc:  # a bug or an aborted prompt: record why, then let it go on up
            reason, detail, error = StopReason.ERROR, one_line(exc), exc
        self.timing["total_s"] = time.perf_counter() - t0
        complete = self.n_complete
        self.event("stop", detail or "every planned visit done", reason=reason, visits_done=done,
                   poses_complete=complete, poses_planned=self.plan.n_poses)
        self.emit(CHECKPOINT, self._progress(done, len(todo), None, t0))
        if error is not None:
            raise error
        checks = self.state.done(self.plan) or bool(self.state.todo(self.plan, with_skipped=True))
        return RunResult(reason, detail, done, complete, self.plan.n_poses, dict(self.state.skipped),
                         self.faults, dict(self.timing), self.tracker_faults, self.reconnects, checks)

    def _progress(self, k: int, n: int, visit: int | None, t0: float) -> dict:
        p = int(self.plan.visit_pose[visit]) if visit is not None else None
        return {"k": k, "n": n, "visit": visit, "pose": p,
                "target": int(self.plan.target[p]) if p is not None else None,
                "fiducial": int(self.plan.fiducial[p]) if p is not None else None,
                "elapsed_s": time.perf_counter() - t0, "faults": self.faults,
                "tracker_faults": self.tracker_faults, "reconnects": self.reconnects,
                "last_rms_mm": self.last_rms_mm, "poses_complete": self.n_complete}

    def _steps(self, todo: list[int], refs: list[int]) -> list[tuple[str, int]]:
        """The visits to do in order, with the reference visits still to do before their visit (one whose
        visit is done already goes where the run starts: it is a check of now)."""
        before = self.plan.drift.get("before_visits", [])
        out: list[tuple[str, int]] = []
        pending = sorted(refs)
        for v in todo:
            while pending and before[pending[0]] <= v:
                out.append(("reference", pending.pop(0)))
            out.append(("visit", v))
        out += [("reference", k) for k in pending]
        return out

    def _reference_due(self) -> bool:
        """every:M-min: M minutes of the run clock since the last recorded reference visit (or none yet)."""
        if self._every_s is None:
            return False
        if not self.state.drift:
            return True
        last_s = max(int(r["time_ns"]) for r in self.state.drift.values()) / 1e9
        return self.clock() - last_s >= self._every_s

    def _next_reference(self) -> int:
        return max(self.state.drift, default=-1) + 1

    def _visit(self, v: int) -> None:
        if self.plan.sixdof:
            return self._visit_probe(v)
        plan, p = self.plan, int(self.plan.visit_pose[v])
        holders = [h for h in plan.visit_holders[v] if (p, h) not in self.state.smr]
        q_cmd = plan.q_rad[p]
        try:
            self._move(q_cmd)
            got: dict[int, Measurement] = {}
            for h in holders:
                self._measure_holder(p, h, got)
        except (_Skip, MotionRejected, MeasurementFailed) as exc:
            self.state.skipped[v] = one_line(exc)
            self.event("skip", one_line(exc), visit=v, pose=p, target=int(plan.target[p]),
                       fiducial=int(plan.fiducial[p]))
            return
        self._record(v, p, q_cmd, got)

    def _move(self, q: np.ndarray) -> None:
        plan = self.plan
        guard.check_request(q, plan.speed_rad_s, plan.accel_rad_s2, self.robot.limits, self.envelope)
        t = time.perf_counter()
        try:
            self.robot.move_joints(q, plan.speed_rad_s, plan.accel_rad_s2,
                                   timeout_s=self.options.move_timeout_s)
        finally:
            self._note_reconnects()
        t1 = time.perf_counter()
        self.timing["move_s"] += t1 - t
        if plan.settle_s > 0:
            self.sleep(plan.settle_s)
            self.timing["settle_s"] += time.perf_counter() - t1

    def _measure_holder(self, p: int, h: int, got: dict) -> Measurement:
        """One holder, with retries; manual mode prompts, waits for lock, re-measures a misfit."""
        opts = self.options
        for attempt in range(opts.remeasures + 1):
            if opts.smr == SmrMode.MANUAL and (self._smr_in != h or attempt):
                where = f"pose {p} (target {int(self.plan.target[p])}, fiducial {int(self.plan.fiducial[p])})"
                self._ask(f"{where}: put the SMR in holder {h}, press Enter" if not attempt else
                          f"{where}: re-seat the SMR in holder {h}, press Enter")
                self._smr_in = h
                self._wait_lock()
            aim = self.aimer.smr(self.plan.q_rad[p], h) if self.aimer is not None else None
            m = self._measure_retrying(p, h, aim)
            misfit = self._misfit(p, h, m.point_mm, got)
            if misfit is None:
                got[h] = m
                return m
            if opts.smr == SmrMode.AUTO:  # three fixed SMRs: record it, flag the pose
                self.event("fault", f"pose {p} holder {h}: {misfit}", pose=p, holder=h, check="plate")
                got[h] = m
                return m
            self.event("remeasure", f"pose {p} holder {h}: {misfit}; asking for a re-measure", pose=p,
                       holder=h)
        raise _Skip(f"holder {h}: the measured point does not fit the plate after {opts.remeasures} "
                    "re-measures")

    @overload
    def _measure_retrying(self, p: int, h: int, aim: Aim | None = None) -> Measurement: ...
    @overload
    def _measure_retrying(self, p: int, h: None, aim: Aim | None = None) -> PoseMeasurement: ...

    def _measure_retrying(self, p: int, h: int | None, aim: Aim | None = None
                          ) -> Measurement | PoseMeasurement:
        """One measurement of holder h (None: the 6DoF probe's pose; NEST_HOLDER: the nest), aimed when an
        aim is given (an aiming tracker), retried after a MeasurementFailed."""
        last: MeasurementFailed | None = None
        where = {None: "probe", NEST_HOLDER: "nest"}.get(h, f"holder {h}")
        for attempt in range(self.options.retries + 1):
            t = time.perf_counter()
            try:
                m: Measurement | PoseMeasurement
                if h is None:
                    m = self._measure_pose()
                elif aim is not None:
                    m = self.tracker.measure(h, self.samples, aim)
                else:
                    m = self.tracker.measure(h, self.samples)
                self._overdue = 0
                if m.faults:
                    self.event("tracker_fault", f"pose {p} {where}: {len(m.faults)} tracker line(s) "
                               f"retried or discarded ({m.faults[0]})", pose=p, holder=h,
                               count=len(m.faults))
                return m
            except MeasurementOverdue as exc:
                self._overdue += 1
                self.event("fault", f"pose {p} {where}: {one_line(exc)} (not retried)", pose=p, holder=h)
                if self._overdue >= OVERDUE_STOP:
                    raise TrackerUnresponsive(f"{self._overdue} measurements in a row missed their deadline; "
                                              f"the tracker is not measuring: {one_line(exc)}") from None
                raise
            except MeasurementFailed as exc:
                last = exc
                self.event("fault", f"pose {p} {where}: {one_line(exc)} (try {attempt + 1} of "
                           f"{self.options.retries + 1})", pose=p, holder=h)
            finally:
                self.timing["measure_s"] += time.perf_counter() - t
        assert last is not None
        raise last

    def _measure_pose(self) -> PoseMeasurement:
        tracker = self.tracker
        if not isinstance(tracker, PoseTracker):
            raise DriverError("this tracker measures SMRs only: a 6DoF probe plan needs a 6DoF tracker "
                              "(tpi://HOST?mode=6dof)")
        return tracker.measure_pose(self.samples)

    # ---- 6DoF probe visits ---------------------------------------------------------------------------
    def _visit_probe(self, v: int) -> None:
        """Move, measure the probe's pose once (retried), record it: /joints, /pose, /tf, /env."""
        plan, p = self.plan, int(self.plan.visit_pose[v])
        q_cmd = plan.q_rad[p]
        try:
            self._move(q_cmd)
            m = self._measure_retrying(p, None)
        except (_Skip, MotionRejected, MeasurementFailed) as exc:
            self.state.skipped[v] = one_line(exc)
            self.event("skip", one_line(exc), visit=v, pose=p, target=int(plan.target[p]),
                       fiducial=int(plan.fiducial[p]))
            return
        q_act = self._joints_checked(p, q_cmd)
        cmd, act = floats(np.degrees(q_cmd)), floats(np.degrees(q_act))
        self.emit("/joints", {"visit": v, "pose": p, "q_cmd_deg": cmd, "q_act_deg": act})
        rec = {"visit": v, "pose": p, "target": int(plan.target[p]), "fiducial": int(plan.fiducial[p]),
               "q_deg": act, "q_cmd_deg": cmd, **probe_fields(m)}
        self.state.probe.setdefault(p, rec)
        self.state.closed = False
        now = time.time_ns()
        self.emit("/pose", rec)
        if self.model is not None:
            self.emit("/tf", frame_transform(self.model.fk(q_act), BASE, FLANGE, now))
        self.emit("/tf", frame_transform(m.pose_mm, TRACKER, PROBE, now))
        self._env(v, p, [m.weather])
        self.n_complete += 1

    # ---- weather -------------------------------------------------------------------------------------
    def _env(self, v: int | None, p: int, weathers: list[Weather | None], **fields: object) -> None:
        """One /env record per visit: the air as the tracker reported it with the measurements, else the
        temperature of its status (a tracker without a weather station); nothing when it reports none."""
        w = next((x for x in weathers if x is not None), None)
        if w is not None:
            rec = {"temperature_c": w.temperature_c, "pressure_mbar": w.pressure_mbar,
                   "humidity_pct": w.humidity_pct, "source": "measurement"}
        else:
            try:
                st = self.tracker.status()
            except DriverError:
                return  # the weather is informative: a status that fails now costs no visit
            w = st.weather
            if w is None and st.temperature_c is None:
                return
            rec = {"temperature_c": w.temperature_c if w else st.temperature_c,
                   "pressure_mbar": w.pressure_mbar if w else None,
                   "humidity_pct": w.humidity_pct if w else None, "source": "status"}
        self.emit("/env", {"visit": v, "pose": p, **fields, **rec})

    # ---- drift checks --------------------------------------------------------------------------------
    def _reference(self, k: int, before_visit: int) -> None:
        """Reference visit k (before visit `before_visit`): the reference pose measured again, or the nest
        SMR (the robot stays where it is), compared with the first reference visit (drift)."""
        drift = self.plan.drift
        where = f"reference visit {k}"
        nest = drift.get("nest_mm")
        try:
            if nest is not None:
                m0 = self._measure_retrying(-1, NEST_HOLDER, Aim(np.asarray(nest, dtype=float),
                                                                 self.options.aim_radius_mm))
                points, weathers = m0.point_mm[None], [m0.weather]
                extra: dict = {"std_mm": [floats(m0.std_mm)], "nest_mm": list(map(float, nest)),
                               "measured_ns": m0.measured_ns}
            else:
                q = np.radians(np.asarray(drift["q_deg"], dtype=float))
                self._move(q)
                if self.plan.sixdof:
                    m = self._measure_retrying(-1, None)
                    points, weathers, extra = m.pose_mm[None, :3, 3], [m.weather], probe_fields(m)
                else:
                    aims = [self.aimer.smr(q, h) if self.aimer is not None else None for h in HOLDERS]
                    got = [self._measure_retrying(-1, h, a) for h, a in zip(HOLDERS, aims, strict=True)]
                    points, weathers = np.array([g.point_mm for g in got]), [g.weather for g in got]
                    extra = {"std_mm": [floats(g.std_mm) for g in got],  # the points' mean at their mean time
                             "measured_ns": sum(g.measured_ns for g in got) // len(got)}
        except (MotionRejected, MeasurementFailed) as exc:
            self.event("skip", f"{where}: {one_line(exc)}", reference=k)
            return
        q_act = np.asarray(self.robot.read_joints(), dtype=float)
        base = self.state.baseline()
        now = int(self.clock() * 1e9)
        rec: dict = {"k": k, "before_visit": before_visit, "points_mm": floats(points),
                     "q_deg": floats(np.degrees(q_act)), "time_ns": now, **extra}
        if base is None:
            rec |= {"baseline": True, "d_mm": floats(np.zeros(points.shape)), "rms_mm": 0.0, "max_mm": 0.0,
                    "ok": True}
        else:
            d = points - np.asarray(base["points_mm"], dtype=float)
            dist = np.linalg.norm(d, axis=-1)
            rms, worst = float(np.sqrt(np.mean(dist ** 2))), float(dist.max())
            ok = rms <= drift["tol_rms_mm"] and worst <= drift["tol_max_mm"]
            rec |= {"baseline": False, "baseline_k": int(base["k"]), "d_mm": floats(d),
                    "dt_s": (now - int(base["time_ns"])) / 1e9, "rms_mm": rms, "max_mm": worst, "ok": ok}
        self.state.drift[k] = rec
        self.state.closed = before_visit >= len(self.plan.visit_pose)
        self.emit("/drift", rec)
        self._env(None, -1, weathers, reference=k)
        if not rec["ok"]:
            self._drifted(k, rec)

    def _drifted(self, k: int, rec: dict) -> None:
        """Out of tolerance: a drift event, then per --on-drift go on, ask the operator, or stop."""
        tol = self.plan.drift
        text = (f"reference visit {k}: drift {rec['rms_mm']:.3f} mm RMS, {rec['max_mm']:.3f} mm max since "
                f"reference visit {rec['baseline_k']} ({rec['dt_s']:.0f} s); tolerance "
                f"{tol['tol_rms_mm']:g} mm RMS, {tol['tol_max_mm']:g} mm max")
        self.event("drift", text, reference=k, rms_mm=rec["rms_mm"], max_mm=rec["max_mm"],
                   action=self.options.on_drift)
        if self.options.on_drift == "pause":
            self._ask(f"{text}: check the tracker (warm-up, re-home, re-register), press Enter to go on")
        elif self.options.on_drift == "stop":
            raise DriftStop(f"{text} (--on-drift stop)")

    def _robot_reconnect_count(self) -> int:
        return self.robot.reconnects

    def _note_reconnects(self) -> None:
        """One "reconnect" event for each link the robot driver re-established since the last look."""
        now = self._robot_reconnect_count()
        for _ in range(now - self._robot_reconnects):
            self.event("reconnect", "the robot link dropped and was re-established")
        self._robot_reconnects = now

    def _ask(self, message: str) -> None:
        t = time.perf_counter()
        assert self.prompt is not None
        self.prompt(message)
        self.event("operator", message)
        self.timing["wait_s"] += time.perf_counter() - t

    def _wait_lock(self) -> None:
        t = time.perf_counter()
        deadline = time.monotonic() + self.options.lock_timeout_s
        while self.tracker.status().state != TrackerState.OK:
            if time.monotonic() > deadline:
                raise MeasurementFailed(f"no beam lock within {self.options.lock_timeout_s:g} s")
            self.sleep(0.05)
        self.timing["wait_s"] += time.perf_counter() - t

    def _misfit(self, p: int, h: int, point: np.ndarray, got: dict) -> str | None:
        """Why a point does not fit the plate geometry with the pose's other holders, or None."""
        plate = self.state.plate
        if plate is None:
            return None
        others = {i: m.point_mm for i, m in got.items() if i != h and m is not None}
        others.update({i: np.asarray(self.state.smr[(p, i)]["point_mm"]) for i in HOLDERS
                       if i != h and i not in others and (p, i) in self.state.smr})
        worst, where = 0.0, ""
        for i, q in others.items():
            nominal = np.linalg.norm(plate.points_mm[h - 1] - plate.points_mm[i - 1])
            d = float(abs(np.linalg.norm(point - q) - nominal))
            if d > worst:
                worst, where = d, f"distance to holder {i} is {d:.3f} mm off the plate's"
        if worst > self.options.plate_tol_mm:
            return where + " (wrong holder, or SMR knocked?)"
        return None

    def _joints_checked(self, p: int, q_cmd: np.ndarray) -> np.ndarray:
        """The joints read back (after measuring: the arm is still), a fault event when off the command."""
        q_act = np.asarray(self.robot.read_joints(), dtype=float)
        err = np.abs(q_act - q_cmd)
        if np.degrees(err.max()) > self.options.joint_tol_deg:
            j = int(err.argmax())
            self.event("fault", f"pose {p}: joint {j + 1} is {np.degrees(err[j]):.4f} deg from its commanded "
                       f"value (tolerance {self.options.joint_tol_deg:g})", pose=p, check="joints")
        return q_act

    def _record(self, v: int, p: int, q_cmd: np.ndarray, got: dict[int, Measurement]) -> None:
        q_act = self._joints_checked(p, q_cmd)
        cmd, act = floats(np.degrees(q_cmd)), floats(np.degrees(q_act))
        self.emit("/joints", {"visit": v, "pose": p, "q_cmd_deg": cmd, "q_act_deg": act})
        for h, m in got.items():
            self.emit("/samples", {"visit": v, "pose": p, "holder": h, "samples_mm": floats(m.samples_mm)})
        for h, m in got.items():
            rec = {"visit": v, "pose": p, "holder": h, "point_mm": floats(m.point_mm),
                   "std_mm": floats(m.std_mm), "n_samples": int(m.n_samples), "faults": list(m.faults),
                   "q_cmd_deg": cmd, "q_act_deg": act, "measured_ns": m.measured_ns}
            self.state.smr.setdefault((p, h), rec)
            self.state.closed = False
            self.emit("/smr", rec)
        now = time.time_ns()
        if self.model is not None:
            self.emit("/tf", frame_transform(self.model.fk(q_act), "base", "flange", now))
        if got:
            self._env(v, p, [m.weather for m in got.values()])
            if self.aimer is not None:
                hs = np.array(list(got))
                points = np.array([m.point_mm for m in got.values()])
                self._learn_aim(points, np.tile(q_act, (len(hs), 1)), hs)
        if self.state.complete(p) and len(got) > 0:
            self.n_complete += 1
            self._pose_done(p, now)

    # ---- the aim, learnt --------------------------------------------------------------------------------
    def _learn_recorded(self) -> None:
        """A resumed run aims from every SMR the earlier segments measured."""
        if self.aimer is None or not self.state.smr:
            return
        recs = list(self.state.smr.values())
        self._learn_aim(np.array([r["point_mm"] for r in recs], dtype=float),
                        np.radians(np.array([r["q_act_deg"] for r in recs], dtype=float)),
                        np.array([r["holder"] for r in recs], dtype=int))

    def _learn_aim(self, points_mm: np.ndarray, q_rad: np.ndarray, holders: np.ndarray) -> None:
        """Refit the tracker pose with new SMRs; an "aim" event when the fit is first adopted or refused,
        and each time the points it rests on have doubled since the last event."""
        aimer = self.aimer
        assert aimer is not None
        aimer.add(points_mm, q_rad, holders)
        fit = aimer.refit()
        if fit is None:
            return
        adopted = aimer.fit is not None
        last = self._aim_logged
        if last is not None and last[0] == adopted and (not adopted or fit.n < 2 * last[1]):
            return
        self._aim_logged = (adopted, fit.n)
        t, rv = fit.Y[:3, 3], np.degrees(se3.rotvec_of(fit.Y[:3, :3]))
        dY = se3.inv(aimer.Y_planned) @ fit.Y
        shift = float(np.linalg.norm(t - aimer.Y_planned[:3, 3]))
        turn = float(np.degrees(np.linalg.norm(se3.rotvec_of(dY[:3, :3]))))
        pose = ", ".join(f"{x:.2f}" for x in t) + " mm, " + ", ".join(f"{x:.3f}" for x in rv) + " deg"
        fields = {"position_mm": floats(t), "rotvec_deg": floats(rv), "rms_mm": fit.rms_mm,
                  "max_mm": fit.max_mm, "points": fit.n, "shift_mm": shift, "turn_deg": turn,
                  "adopted": adopted}
        if adopted:
            self.event("aim", f"tracker pose refined from {fit.n} SMRs: {pose} (fit {fit.rms_mm:.3f} mm RMS, "
                       f"{fit.max_mm:.3f} mm worst; {shift:.1f} mm, {turn:.2f} deg from the planned pose)",
                       **fields)
        else:
            self.event("aim", f"tracker pose fit from {fit.n} SMRs refused: its worst residual "
                       f"{fit.max_mm:.1f} mm exceeds the search radius {aimer.radius_mm:g} mm (a wrong plate "
                       "or a mislabelled SMR?); aiming by the planned pose", **fields)

    def _pose_done(self, p: int, now: int) -> None:
        plan = self.plan
        recs = [self.state.smr[(p, h)] for h in HOLDERS]
        P = np.array([r["point_mm"] for r in recs])
        if self.state.plate is None:
            self.state.plate = triplet.PlateGeometry.from_measurements(P[None])
            self.event("plate", "plate geometry taken from the first complete pose", pose=p,
                       holders_mm=floats(self.state.plate.points_mm))
        S, rms = triplet.register(self.state.plate, P[None], tool=False)
        self.last_rms_mm = float(rms[0])
        self.emit("/tf", frame_transform(S[0], "tracker", "plate", now))
        self.emit("/pose", {
            "pose": p, "target": int(plan.target[p]), "fiducial": int(plan.fiducial[p]),
            "q_deg": recs[0]["q_act_deg"], "q_cmd_deg": recs[0]["q_cmd_deg"], "smr_mm": floats(P),
            "std_mm": [r["std_mm"] for r in recs], "rigid_rms_mm": self.last_rms_mm,
            "checks": {"plate_rms_mm": self.last_rms_mm, "joint_err_max_deg": float(np.abs(
                np.subtract(recs[0]["q_act_deg"], recs[0]["q_cmd_deg"])).max())}})
