"""Session folders: the plan, the session metadata and the MCAP recordings of a campaign.

    SESSION/plan.json           the plan (calib.plan, schema localcal.plan)
    SESSION/session.json        metadata (schema localcal.session v1): robot (name, URDF sha256), plate,
                                cell file if simulated, software version, operator, and per segment: file,
                                robot and tracker URL and identity, start / stop times and stop reason
    SESSION/segment-NNNN.mcap   one MCAP file per run segment; a resume starts the next one, so no
                                recording is ever reopened for writing
    SESSION/run.lock            the pid of the run holding the session (Session.hold: an flock, so the
                                kernel releases it when that process dies, kill -9 included)
    SESSION/table.json          optional: the session's calibration table (`localcal build SESSION -o
                                SESSION/table.json`); its global X is published in the segments' /tf

The recordings are the truth: the campaign is the set of (pose, holder) SMR measurements across the
segments in order, first one wins; a pose is complete when its three holders are. A segment cut by a
crash keeps every complete record (collector.campaign.mcap_io), and repair_torn_segments makes it a
complete MCAP file again (before a resume, or `session verify --repair`). The exported row of a pose takes the
joints read back at the visit where holder 1 was measured (in target order: the pose's only visit).
A 6DoF probe session's unit is the pose's /pose record (first one wins) and it exports as the canonical
6-DOF CSV (the plan's tool offset applied). Reference visits (/drift) are kept apart: they never enter
the pose set, but give `session info` its drift line and `--drift-correct` its drift (calib.drift).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import getpass
import hashlib
import json
import os
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from calib import drift as cdrift
from calib import se3, triplet
from calib.dataset import PoseSet
from calib.fileio import read_json, write_atomic
from calib.plan import HOLDERS, PLAN_FILE, Plan, load_plan, save_plan
from calib.table import software_version
from collector.campaign.engine import CampaignState
from collector.campaign.mcap_io import RepairFailed, Segment, incomplete, read_segment, repair_segment
from collector.campaign.records import Record, probe_pose
from collector.errors import UserError
from drivers.base import TrackerMode

SESSION_SCHEMA = "localcal.session"
SESSION_SCHEMA_VERSION = 1
META_FILE = "session.json"
LOCK_FILE = "run.lock"
TABLE_FILE = "table.json"
HOLD_WAIT_S = 0.5  # a refused hold tries again this long: `session info` probes the lock for microseconds
SEGMENT_RE = re.compile(r"^segment-(\d{4,})\.mcap$")


def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


@dataclass
class Recording:
    """Everything the segments of a session hold, merged (first (pose, holder) record wins)."""

    state: CampaignState
    segments: list[Segment]
    events: list[dict] = field(default_factory=list)  # with "segment": file name
    duplicates: int = 0  # (pose, holder) records seen again after the first (ignored)
    env: list[dict] = field(default_factory=list)  # every /env record (the weather at each visit)


class Session:
    """A session folder: plan, metadata, segments."""

    def __init__(self, folder: Path, plan: Plan, meta: dict) -> None:
        self.folder, self.plan, self.meta = Path(folder), plan, meta
        self.plan_changed = ""  # read_only open of a session whose plan.json changed: what to do
        self._lock_fd: int | None = None

    # ---- opening -------------------------------------------------------------------------------------
    @classmethod
    def open(cls, folder: str | Path, *, read_only: bool = False) -> Session:
        """An existing session; a missing, corrupt or foreign plan / session file is one UserError line.
        A plan.json changed since the recordings began is refused, unless read_only (for reports): then
        plan_changed says so and how to recover."""
        folder = Path(folder)
        if not folder.is_dir():
            raise UserError(f"{folder}: no such session folder")
        plan_path = folder / PLAN_FILE
        if not plan_path.is_file():
            raise UserError(f"{folder}: is a folder, not a data file nor a session folder (no {PLAN_FILE})")
        try:
            plan = load_plan(plan_path)
        except (ValueError, OSError) as exc:
            raise UserError(" ".join(str(exc).split())) from None
        meta = read_meta(folder / META_FILE, plan)
        digest = hashlib.sha256(plan_path.read_bytes()).hexdigest()
        recorded = meta.get("plan_sha256")
        changed = ""
        if recorded and recorded != digest and any(SEGMENT_RE.match(p.name) for p in folder.iterdir()):
            changed = (f"{plan_path}: changed since its recordings began (sha256 {digest[:12]}, the session "
                       f"has {recorded[:12]}); to go on, restore the original plan file (sha256 "
                       f"{recorded[:12]}...), or write the new plan into a new session folder (`localcal "
                       "plan ... -o NEW_SESSION`, with --force if its checks fail) and run that")
            if not read_only:
                raise UserError(changed)
        meta.setdefault("plan_sha256", digest)
        s = cls(folder, plan, meta)
        s.plan_changed = changed
        return s

    @classmethod
    def create(cls, folder: str | Path, plan: Plan | Path, **meta: object) -> Session:
        """A session folder holding `plan` (a Plan, or a plan file copied byte for byte). An existing
        folder with the same plan file is opened; with another plan it is an error."""
        folder = Path(folder)
        if folder.exists() and not folder.is_dir():
            raise UserError(f"{folder}: is a file, not a session folder")
        folder.mkdir(parents=True, exist_ok=True)
        target = folder / PLAN_FILE
        if isinstance(plan, Path):
            try:
                load_plan(plan)
                text = plan.read_text()
            except (ValueError, OSError) as exc:
                raise UserError(" ".join(str(exc).split())) from None
            if not target.exists():
                write_atomic(target, text)
            elif target.read_text() != text:
                raise UserError(f"{folder}: already has another plan.json; leave out --plan, or use a new "
                                "session folder")
        elif not target.exists():
            save_plan(plan, target)
        s = cls.open(folder)
        if not (folder / META_FILE).exists():
            s.meta.update({k: v for k, v in meta.items() if v is not None})
            s.save_meta()
        return s

    def save_meta(self) -> None:
        if self.plan_changed:
            raise UserError(self.plan_changed)  # a read_only session is never written back
        write_atomic(self.folder / META_FILE, json.dumps(self.meta, indent=1, allow_nan=False) + "\n")

    # ---- one run per session -------------------------------------------------------------------------
    @contextlib.contextmanager
    def hold(self) -> Iterator[Session]:
        """Hold the session for this process (an flock on SESSION/run.lock, holding our pid) for the
        duration; the kernel drops it when the process dies, so kill -9 leaves no stale lock. Held
        already (by this Session): a no-op. Held by another process: UserError naming its pid."""
        if self._lock_fd is not None:
            yield self
            return
        try:
            fd = os.open(self.folder / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)  # not inherited (PEP 446)
        except OSError as exc:
            raise UserError(f"{self.folder}: cannot open {LOCK_FILE} to hold the session for this run "
                            f"({exc.strerror})") from None
        try:
            deadline = time.monotonic() + HOLD_WAIT_S
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except OSError as exc:
                    if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                        raise UserError(f"{self.folder}: cannot lock {LOCK_FILE}: {exc.strerror}") from None
                    if time.monotonic() > deadline:
                        pid = _read_lock(fd)[0]
                        who = f"pid {pid}" if pid else "another process"
                        raise UserError(f"{self.folder} is being run by {who}; wait for it or stop it") \
                            from None
                    time.sleep(0.02)
            last = self.last_segment_number()
            os.ftruncate(fd, 0)  # "PID LAST": LAST, the last segment before this run (info: which is live)
            os.pwrite(fd, f"{os.getpid()} {last}\n".encode(), 0)
            self._lock_fd = fd
            try:
                yield self
            finally:
                self._lock_fd = None
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, 0)  # no pid left behind once released
        finally:
            os.close(fd)  # releases the lock

    def running_pid(self) -> int | None:
        """The pid of the process holding the session (0 if it has not written it yet), else None."""
        held = holder(self.folder)
        return held[0] if held else None

    # ---- segments ------------------------------------------------------------------------------------
    def segment_paths(self) -> list[Path]:
        found = [(int(m.group(1)), p) for p in self.folder.iterdir() if (m := SEGMENT_RE.match(p.name))]
        return [p for _, p in sorted(found)]

    def last_segment_number(self) -> int:
        """The highest segment number in the folder (0 when there is none yet)."""
        return max((int(m.group(1)) for p in self.folder.iterdir() if (m := SEGMENT_RE.match(p.name))),
                   default=0)

    def next_segment_path(self) -> Path:
        return self.folder / f"segment-{self.last_segment_number() + 1:04d}.mcap"

    def read(self) -> Recording:
        """All segments merged, in segment order."""
        return merge([read_segment(p) for p in self.segment_paths()], self.plan.n_poses, plate_of(self.meta),
                     n_visits=len(self.plan.visit_pose))

    def repair_torn_segments(self) -> list[dict]:
        """Rewrite every torn segment (a kill -9, a power cut) as a complete MCAP file with all it held,
        holding the session (another run's live segment is never touched); each repair is noted in
        session.json. Returns one dict per repaired segment: file, messages_kept, bytes_cut ..."""
        done = []
        with self.hold():
            for path in self.segment_paths():
                try:
                    r = repair_segment(path)
                except (RepairFailed, OSError) as exc:
                    raise UserError(f"{path}: repair failed, the original is untouched: {exc}") from None
                if r is not None:
                    done.append(r)
            if done:
                entries = {m.get("file"): m for m in self.meta.get("segments", []) if isinstance(m, dict)}
                for r in done:
                    e = entries.get(r["file"])
                    if e is None:
                        e = {"file": r["file"]}
                        self.meta.setdefault("segments", []).append(e)
                    e["repaired"] = {"utc": utc_now(), "messages_kept": r["messages_kept"],
                                     "bytes_cut": r["bytes_cut"]}
                self.save_meta()
        return done

    def calibration_mm(self) -> np.ndarray | None:
        """The session's calibrated X as flange -> plate frame (4, 4) mm, from SESSION/table.json (the
        global X, the table's tool offset taken off), if there is one for this plan's robot; else None."""
        path = self.folder / TABLE_FILE
        if not path.is_file():
            return None
        from calib import se3, table

        try:
            t = table.load(path)
        except (ValueError, OSError):
            return None  # a bad table is for `localcal eval` to report; the recording goes on
        if t.robot.get("urdf_sha256") != self.plan.robot.get("urdf_sha256"):
            return None
        tool = np.asarray(t.end_effector.get("tool_mm", [0.0, 0.0, 0.0]), dtype=float)
        return t.X0 @ se3.make(np.eye(3), -tool)

    def complete_poses(self, rec: Recording) -> list[int]:
        return [p for p in range(self.plan.n_poses) if rec.state.complete(p)]

    # ---- products ------------------------------------------------------------------------------------
    def pose_set(self, rec: Recording | None = None, *, drift_correct: bool = False) -> PoseSet:
        """Every complete pose, in plan order, as read_campaign_csv (SMRs: Procrustes plate) or
        read_6dof_csv (a 6DoF probe: its pose, the plan's tool offset applied) would give it.
        drift_correct: remove the drift measured by the reference visits, linear in time between them
        (calib.drift); meta["drift"] says what was removed. Without reference visits it is an error."""
        rec = rec or self.read()
        poses = self.complete_poses(rec)
        if not poses:
            raise UserError(f"{self.folder}: no complete pose recorded yet (run `localcal run` on it)")
        idx = np.array(poses)
        name = self.plan.robot.get("name")  # the model of the plan: build/eval need no --robot
        drift = drift_info(rec.state, self.plan)
        correction = drift if drift_correct else None  # the drift to remove
        if drift_correct and correction is None:
            raise UserError(f"{self.folder}: --drift-correct needs reference visits (plan --drift-check), "
                            "at least two of them recorded")
        if self.plan.sixdof:
            recs = [rec.state.probe[p] for p in poses]
            q = np.radians([r["q_deg"] for r in recs])
            S = np.array([probe_pose(r) for r in recs])
            if correction is not None:
                t = np.array([unit_time_s(r, correction["clock"]) for r in recs])
                S[:, :3, 3] = cdrift.remove(S[:, :3, 3], t, correction["t_s"], correction["offset_mm"])
            tool = self.plan.probe.get("tool_mm")
            if tool is not None:
                S = S @ se3.from_rotvec(np.radians(tool[3:]), tool[:3])
            meta = {"format": "6dof", "robot": name, "model": name, "probe": dict(self.plan.probe)}
            if drift is not None:
                meta["drift"] = drift | {"corrected": bool(drift_correct)}
            return PoseSet(q, S, self.plan.target[idx], self.plan.fiducial[idx], source=str(self.folder),
                           meta=meta)
        smr = rec.state.smr
        q = np.radians([smr[(p, 1)]["q_act_deg"] for p in poses])
        P = np.array([[smr[(p, h)]["point_mm"] for h in HOLDERS] for p in poses], dtype=float)
        if correction is not None:
            t = np.array([[unit_time_s(smr[(p, h)], correction["clock"]) for h in HOLDERS] for p in poses])
            P = cdrift.remove(P, t, correction["t_s"], correction["offset_mm"])
        plate = triplet.PlateGeometry.from_measurements(P)
        S, rms = triplet.register(plate, P)
        meta = {"format": "campaign", "register_rms_mm": np.asarray(rms), "plate": plate, "robot": name,
                "model": name}
        if drift is not None:
            meta["drift"] = drift | {"corrected": bool(drift_correct)}
        return PoseSet(q, S, self.plan.target[idx], self.plan.fiducial[idx], P, source=str(self.folder),
                       meta=meta)

    def status(self, rec: Recording) -> str:
        """empty | partial | complete (every planned pose measured; skipped visits are still to do)."""
        if not rec.state.measured and not rec.state.skipped:
            return "empty"
        return "complete" if rec.state.done(self.plan) else "partial"


def _read_lock(fd: int) -> tuple[int, int]:
    """(pid, last segment number before its run) of a lock file; (0, 0) while not written yet."""
    try:
        words = os.pread(fd, 64, 0).decode().split()
        return int(words[0]), int(words[1]) if len(words) > 1 else 0
    except (OSError, ValueError, UnicodeDecodeError, IndexError):
        return 0, 0


def holder(folder: Path) -> tuple[int, int] | None:
    """(pid, last segment before its run) of the run holding a session folder (pid 0: held, not written
    yet), or None: nobody runs it. Probes the lock with a shared flock for an instant (Session.hold waits
    that out); never creates the lock file."""
    try:
        fd = os.open(Path(folder) / LOCK_FILE, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                return None
            deadline = time.monotonic() + HOLD_WAIT_S  # the holder writes its pid right after locking
            while not (got := _read_lock(fd))[0] and time.monotonic() < deadline:
                time.sleep(0.01)
            return got
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def merge(segments: list[Segment], n_poses: int, plate: triplet.PlateGeometry | None = None,
          n_visits: int | None = None) -> Recording:
    """The campaign held by segments in order: first (pose, holder) SMR record wins; skips, plate; whether
    a closing reference visit (before visit n_visits) came after the last visit record (state.closed)."""
    state = CampaignState(plate=plate)
    rec = Recording(state, list(segments))
    for seg in segments:
        for r in seg.records:
            if r.topic == "/smr":
                key = (int(r.data["pose"]), int(r.data["holder"]))
                if 0 <= key[0] < n_poses and key[1] in HOLDERS:
                    _first_wins(rec, state.smr, key, r)
            elif r.topic == "/pose" and "position_mm" in r.data:  # a 6DoF probe pose: the unit record
                p = r.data.get("pose")
                if isinstance(p, int) and 0 <= p < n_poses:
                    _first_wins(rec, state.probe, p, r)
            elif r.topic == "/drift" and isinstance(r.data.get("k"), int):
                state.drift.setdefault(int(r.data["k"]), r.data)
                before = r.data.get("before_visit")
                state.closed = n_visits is not None and isinstance(before, int) and before >= n_visits
            elif r.topic == "/env":
                rec.env.append(r.data)
            elif r.topic == "/event":
                rec.events.append({**r.data, "segment": seg.path.name})
                if r.data.get("kind") == "skip" and isinstance(r.data.get("visit"), int):
                    state.skipped.setdefault(int(r.data["visit"]), str(r.data.get("detail", "")))
                if r.data.get("kind") == "plate" and state.plate is None:
                    state.plate = triplet.PlateGeometry(np.asarray(r.data["holders_mm"], dtype=float))
    return rec


def _first_wins(rec: Recording, store: dict, key: object, r: Record) -> None:
    """A measured unit record (an SMR or a probe pose): the first of its key wins, later ones are counted
    as duplicates; any visit record after a closing reference visit reopens the campaign."""
    if key in store:
        rec.duplicates += 1
    else:
        store[key] = {**r.data, "time_ns": r.time_ns}
    rec.state.closed = False


def read_meta(path: Path, plan: Plan) -> dict:
    """The session metadata (a missing file is a fresh one; a corrupt one is one UserError line)."""
    if not path.exists():
        return new_meta(plan)
    try:
        d = read_json(path, "session file")
    except ValueError as exc:
        why = str(exc).removeprefix(f"{path}: ")
        raise UserError(f"{path}: not a valid session file ({why})") from None
    if not isinstance(d, dict) or d.get("schema") != SESSION_SCHEMA:
        schema = d.get("schema") if isinstance(d, dict) else None
        raise UserError(f"{path}: not a localcal session file (schema {schema!r})")
    if d.get("schema_version") != SESSION_SCHEMA_VERSION:
        raise UserError(f"{path}: unsupported schema_version {d.get('schema_version')!r}")
    if not isinstance(d.get("segments", []), list):
        raise UserError(f"{path}: segments must be a list")
    if d.get("plate") is not None:
        try:
            plate_of(d)
        except (ValueError, TypeError) as exc:
            raise UserError(f"{path}: plate: {exc}") from None
    return d


def new_meta(plan: Plan) -> dict:
    try:
        operator = getpass.getuser()
    except (KeyError, OSError):
        operator = ""
    return {"schema": SESSION_SCHEMA, "schema_version": SESSION_SCHEMA_VERSION, "created_utc": utc_now(),
            "robot": {k: plan.robot.get(k) for k in ("name", "urdf_sha256", "flange")},
            "plate": None, "cell": None, "software_version": software_version(), "operator": operator,
            "segments": []}


def plate_of(meta: dict) -> triplet.PlateGeometry | None:
    """The nominal plate geometry of the session metadata ({"holders_mm": [[x,y,z] x 3]}), if any."""
    d = meta.get("plate")
    if not d:
        return None
    return triplet.PlateGeometry.from_nominal(np.asarray(d["holders_mm"], dtype=float))


def plate_file_holders(path: Path) -> list[list[float]]:
    """holders_mm of a plate file, read and refused as `import --plate` does (collector.formats.plate)."""
    from collector.formats.plate import read_holders

    return read_holders(path, "for a campaign needs").holders_mm.tolist()


def read_poses(folder: Path, drift_correct: bool = False) -> PoseSet:
    """Every complete pose recorded in a session folder, as the engine's PoseSet (drift removed on ask)."""
    return Session.open(folder).pose_set(drift_correct=drift_correct)


def drift_info(state: CampaignState, plan: Plan) -> dict | None:
    """The drift the reference visits measured, for correction and reports: per reference visit its time
    (s since the first), mean offset of its points from the first (mm), RMS and max; None with fewer
    than two recorded."""
    if len(state.drift) < 2:
        return None
    recs = [state.drift[k] for k in sorted(state.drift)]
    clock = drift_clock(state)
    t0 = int(recs[0][clock])
    t = np.array([(int(r[clock]) - t0) / 1e9 for r in recs])
    base = np.asarray(recs[0]["points_mm"], dtype=float)
    offsets = np.array([np.asarray(r["points_mm"], dtype=float) - base for r in recs])  # (R, m, 3)
    mean = offsets.mean(axis=1)
    dist = np.linalg.norm(offsets, axis=-1)
    return {"t0_ns": t0, "t_s": t + t0 / 1e9, "offset_mm": mean, "clock": clock,
            "reference_visits": [{"k": int(r["k"]), "t_s": float(ti), "offset_mm": floats_of(m),
                                  "rms_mm": float(np.sqrt(np.mean(d ** 2))), "max_mm": float(d.max()),
                                  "ok": bool(r.get("ok", True))}
                                 for r, ti, m, d in zip(recs, t, mean, dist, strict=True)],
            "max_offset_mm": float(np.linalg.norm(mean, axis=-1).max()),
            "tolerance_mm": {"rms": plan.drift.get("tol_rms_mm"), "max": plan.drift.get("tol_max_mm")}}


def drift_clock(state: CampaignState) -> str:
    """The time stamp drift is placed by: "measured_ns" (when the tracker backend had the samples) where every
    reference visit has it, else "time_ns" (the log time, a few ms to a fault's retries later: sessions
    recorded before measured_ns). A measured unit without the chosen stamp falls back on its log time."""
    return "measured_ns" if all("measured_ns" in r for r in state.drift.values()) else "time_ns"


def unit_time_s(rec: dict, clock: str) -> float:
    """A measured unit's (an SMR's, a probe pose's) time on the drift clock, s since the epoch."""
    return int(rec.get(clock, rec.get("time_ns", 0))) / 1e9


def floats_of(a: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=float).reshape(-1)]


def env_range(env: list[dict]) -> dict:
    """The range of the weather over the campaign's /env records: {quantity: {min, max, n}} (null when
    never reported)."""
    out: dict = {}
    for key in ("temperature_c", "pressure_mbar", "humidity_pct"):
        vals = [float(e[key]) for e in env if isinstance(e.get(key), int | float)]
        out[key] = {"min": min(vals), "max": max(vals), "n": len(vals)} if vals else None
    return out


def _count(e: dict) -> int:
    c = e.get("count", 1)
    return c if type(c) is int and c >= 0 else 1


def event_counts(events: list[dict]) -> dict[str, int]:
    """What the operator is told about faults: plate/joint/measurement faults (and re-measure asks),
    skipped visits, tracker-line faults retried and recovered (their `count`), robot reconnects."""
    kinds = [e.get("kind") for e in events]
    return {"faults": sum(k in ("fault", "remeasure") for k in kinds),
            "skips": sum(k == "skip" for k in kinds),
            "tracker_faults_retried": sum(_count(e) for e in events if e.get("kind") == "tracker_fault"),
            "reconnects": sum(k == "reconnect" for k in kinds)}


REPORTED_KINDS = ("fault", "remeasure", "skip", "tracker_fault", "reconnect")


def info(folder: Path) -> dict:
    """What `session info` prints: plan summary, segments, poses complete / planned, stops, faults.
    Read-only, so it reports a session whose plan.json was changed too (plan_changed says how to go on)."""
    s = Session.open(folder, read_only=True)
    rec = s.read()
    plan = s.plan
    held = holder(folder)
    metas = {m.get("file"): m for m in s.meta.get("segments", []) if isinstance(m, dict)}
    segs = []
    for seg in rec.segments:
        ev = [e for e in rec.events if e["segment"] == seg.path.name]
        stop = next((e for e in reversed(ev) if e.get("kind") == "stop"), None)
        m = metas.get(seg.path.name, {})
        live = stop is None and _is_live(seg.path, held)
        running = f"running (pid {held[0]})" if live and held is not None else "killed (no stop record)"
        reason = stop["reason"] if stop else running
        segs.append({
            "file": seg.path.name, "bytes": seg.size, "records": len(seg.records), "finished": seg.finished,
            "started_utc": m.get("started_utc"), "stopped_utc": m.get("stopped_utc"),
            "stop_reason": reason, "stop_detail": stop.get("detail", "") if stop else "" if live else seg.cut,
            "repaired": m.get("repaired"),
            "robot": m.get("robot_url"), "tracker": m.get("tracker_url"),
            "tracker_identity": m.get("tracker_identity"), **event_counts(ev)})
    complete = s.complete_poses(rec)
    todo = rec.state.todo(plan, with_skipped=True)  # skipped visits are visits to do (--resume tries them)
    to_do = set(todo)
    return {
        "session": str(folder), "status": s.status(rec), "running_pid": held[0] if held else None,
        "plan_changed": s.plan_changed,
        "plan": {"robot": plan.robot.get("name"), "targets": len(plan.target_id), "poses": plan.n_poses,
                 "visits": len(plan.visit_pose), "order": plan.order, "samples": plan.samples,
                 "pattern": plan.pattern},
        "poses_complete": len(complete), "poses_planned": plan.n_poses,
        "visits_todo": len(todo),
        "skipped": [{"visit": v, "pose": int(plan.visit_pose[v]), "reason": r}
                    for v, r in sorted(rec.state.skipped.items()) if v in to_do],
        "counts": event_counts(rec.events),
        "probe": TrackerMode.POSE_6DOF if plan.sixdof else TrackerMode.POINT_3D,
        "env": env_range(rec.env),
        "drift": _drift_summary(rec.state, plan),
        "segments": segs,
        "faults": [{k: e.get(k) for k in ("segment", "kind", "detail", "pose", "count") if k in e}
                   for e in rec.events if e.get("kind") in REPORTED_KINDS],
        "operator": s.meta.get("operator"), "cell": s.meta.get("cell"),
        "software_version": s.meta.get("software_version"),
    }


def _drift_summary(state: CampaignState, plan: Plan) -> dict | None:
    """session info's drift: reference visits planned / recorded, out of tolerance, the largest offset."""
    if not plan.drift:
        return None
    d = drift_info(state, plan)
    return {"every": plan.drift.get("every"), "planned": len(plan.drift.get("before_visits", [])),
            "recorded": len(state.drift), "closing_check_done": state.closed,
            "out_of_tolerance": sum(not r.get("ok", True) for r in state.drift.values()),
            "max_rms_mm": max((float(r.get("rms_mm", 0.0)) for r in state.drift.values()), default=None),
            "max_offset_mm": d["max_offset_mm"] if d else None,
            "drift_rate_mm_per_h": _rate_norm(d)}


def drift_rate(t_s: np.ndarray, offset_mm: np.ndarray) -> tuple[np.ndarray, float | None] | None:
    """The least-squares line through reference offsets (R, 3) mm at times t_s (R,): its slope (3,) mm per
    hour and the RMS of its residuals (mm; None with two points, the line is exact); None with fewer than
    two distinct times."""
    t = np.asarray(t_s, dtype=float)
    if len(t) < 2 or np.ptp(t) <= 0:
        return None
    A = np.stack([(t - t.mean()) / 3600.0, np.ones_like(t)], axis=1)  # centred: epoch times stay exact
    off = np.asarray(offset_mm, dtype=float)
    coef, *_ = np.linalg.lstsq(A, off, rcond=None)
    res = off - A @ coef
    return coef[0], float(np.sqrt(np.mean(np.sum(res ** 2, axis=1)))) if len(t) > 2 else None


def _rate_norm(d: dict | None) -> float | None:
    rate = drift_rate(d["t_s"], d["offset_mm"]) if d else None
    return None if rate is None else float(np.linalg.norm(rate[0]))


def _is_live(path: Path, held: tuple[int, int] | None) -> bool:
    """A segment the holding run started (numbered after the last one there when it took the lock)."""
    m = SEGMENT_RE.match(path.name)
    return held is not None and m is not None and int(m.group(1)) > held[1]


def verify(folder: Path) -> dict:
    """What `session verify` prints: per segment, complete records kept, what was cut where, whether
    standard MCAP readers read it; `problems` says what is wrong (ok: none). The segment a run is
    writing right now is not finished by nature: reported as such, not a problem."""
    s = Session.open(folder, read_only=True)
    rec = s.read()
    held = holder(folder)
    segs, problems, torn = [], [], 0
    for seg in rec.segments:
        live = _is_live(seg.path, held)
        why = incomplete(seg.path) if not live else ""
        segs.append({"file": seg.path.name, "bytes": seg.size, "complete_bytes": seg.complete_bytes,
                     "records": len(seg.records), "finished": seg.finished, "cut": seg.cut,
                     "standard_readable": not why and not live, "incomplete": why,
                     "being_written_by": held[0] if live and held is not None else None,
                     "smr_records": sum(r.topic == "/smr" for r in seg.records)})
        if why:
            problems.append(seg.cut or f"{seg.path.name}: not a complete MCAP file ({why})")
            torn += not seg.cut.endswith("(bad magic)")
    if torn:
        problems.append(f"{torn} torn segment(s): `localcal session verify {folder} --repair` (or `localcal "
                        "run ... --resume`) rewrites them as complete MCAP files, every record kept")
    if rec.duplicates:
        problems.append(f"{rec.duplicates} duplicate (pose, holder) records ignored (the first one counts)")
    if s.plan_changed:
        problems.append(s.plan_changed)
    partial = [p for p in range(s.plan.n_poses) if rec.state.recorded(p) and not rec.state.complete(p)]
    return {"session": str(folder), "ok": not problems, "problems": problems,
            "running_pid": held[0] if held else None,
            "segments": segs, "poses_complete": len(s.complete_poses(rec)), "poses_planned": s.plan.n_poses,
            "poses_partial": partial, "duplicates_ignored": rec.duplicates}
