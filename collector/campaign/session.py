"""Session folders: the plan, the session metadata and the MCAP recordings of a campaign.

    SESSION/plan.json           the plan (calib.plan, schema localcal.plan)
    SESSION/session.json        metadata (schema localcal.session v1): robot (name, URDF sha256), plate,
                                cell file if simulated, software version, operator, and per segment: file,
                                robot and tracker URL and identity, start / stop times and stop reason
    SESSION/segment-NNNN.mcap   one MCAP file per run segment; a resume starts the next one, so no
                                recording is ever reopened for writing

The recordings are the truth: the campaign is the set of (pose, holder) SMR measurements across the
segments in order, first one wins; a pose is complete when its three holders are. A segment cut by a
crash keeps every complete record (collector.campaign.mcap_io). The exported row of a pose takes the
joints read back at the visit where holder 1 was measured (in target order: the pose's only visit).
"""

from __future__ import annotations

import getpass
import hashlib
import json
import re
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from calib import triplet
from calib.dataset import PoseSet
from calib.fileio import read_json, write_atomic
from calib.plan import HOLDERS, PLAN_FILE, Plan, load_plan, save_plan
from calib.table import software_version
from collector.campaign.engine import CampaignState
from collector.campaign.mcap_io import Segment, read_segment
from collector.errors import UserError

SESSION_SCHEMA = "localcal.session"
SESSION_SCHEMA_VERSION = 1
META_FILE = "session.json"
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


class Session:
    """A session folder: plan, metadata, segments."""

    def __init__(self, folder: Path, plan: Plan, meta: dict) -> None:
        self.folder, self.plan, self.meta = Path(folder), plan, meta

    # ---- opening -------------------------------------------------------------------------------------
    @classmethod
    def open(cls, folder: str | Path) -> Session:
        """An existing session; a missing, corrupt or foreign plan / session file is one UserError line."""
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
        if recorded and recorded != digest and any(SEGMENT_RE.match(p.name) for p in folder.iterdir()):
            raise UserError(f"{plan_path}: changed since its recordings began (sha256 {digest[:12]}, the "
                            f"session has {recorded[:12]}); put the new plan in a new session folder")
        meta.setdefault("plan_sha256", digest)
        return cls(folder, plan, meta)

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
        write_atomic(self.folder / META_FILE, json.dumps(self.meta, indent=1, allow_nan=False) + "\n")

    # ---- segments ------------------------------------------------------------------------------------
    def segment_paths(self) -> list[Path]:
        found = [(int(m.group(1)), p) for p in self.folder.iterdir() if (m := SEGMENT_RE.match(p.name))]
        return [p for _, p in sorted(found)]

    def next_segment_path(self) -> Path:
        paths = self.segment_paths()
        n = int(SEGMENT_RE.match(paths[-1].name).group(1)) + 1 if paths else 1  # type: ignore[union-attr]
        return self.folder / f"segment-{n:04d}.mcap"

    def read(self) -> Recording:
        """All segments merged, in segment order."""
        return merge([read_segment(p) for p in self.segment_paths()], self.plan.n_poses, plate_of(self.meta))

    def complete_poses(self, rec: Recording) -> list[int]:
        return [p for p in range(self.plan.n_poses) if rec.state.complete(p)]

    # ---- products ------------------------------------------------------------------------------------
    def pose_set(self, rec: Recording | None = None) -> PoseSet:
        """Every complete pose, in plan order, as read_campaign_csv would give it (Procrustes plate)."""
        rec = rec or self.read()
        poses = self.complete_poses(rec)
        if not poses:
            raise UserError(f"{self.folder}: no complete pose recorded yet (run `localcal run` on it)")
        smr = rec.state.smr
        q = np.radians([smr[(p, 1)]["q_act_deg"] for p in poses])
        P = np.array([[smr[(p, h)]["point_mm"] for h in HOLDERS] for p in poses], dtype=float)
        plate = triplet.PlateGeometry.from_measurements(P)
        S, rms = triplet.register(plate, P)
        idx = np.array(poses)
        name = self.plan.robot.get("name")  # the model of the plan: build/eval need no --robot
        meta = {"format": "campaign", "register_rms_mm": np.asarray(rms), "plate": plate, "robot": name,
                "model": name}
        return PoseSet(q, S, self.plan.target[idx], self.plan.fiducial[idx], P, source=str(self.folder),
                       meta=meta)

    def status(self, rec: Recording) -> str:
        """empty | partial | complete (every planned pose measured; skipped visits are still to do)."""
        if not rec.state.smr and not rec.state.skipped:
            return "empty"
        return "complete" if not rec.state.todo(self.plan, with_skipped=True) else "partial"


def merge(segments: list[Segment], n_poses: int, plate: triplet.PlateGeometry | None = None) -> Recording:
    """The campaign held by segments in order: first (pose, holder) SMR record wins; skips, plate."""
    state = CampaignState(plate=plate)
    rec = Recording(state, list(segments))
    for seg in segments:
        for r in seg.records:
            if r.topic == "/smr":
                key = (int(r.data["pose"]), int(r.data["holder"]))
                if not (0 <= key[0] < n_poses and key[1] in HOLDERS):
                    continue
                if key in state.smr:
                    rec.duplicates += 1
                else:
                    state.smr[key] = r.data
            elif r.topic == "/event":
                rec.events.append({**r.data, "segment": seg.path.name})
                if r.data.get("kind") == "skip" and isinstance(r.data.get("visit"), int):
                    state.skipped.setdefault(int(r.data["visit"]), str(r.data.get("detail", "")))
                if r.data.get("kind") == "plate" and state.plate is None:
                    state.plate = triplet.PlateGeometry(np.asarray(r.data["holders_mm"], dtype=float))
    return rec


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
    """holders_mm of a plate file (JSON or TOML, as `import --plate` reads), checked: three [x, y, z]."""
    import tomllib

    try:
        text = Path(path).read_text()
        doc = tomllib.loads(text) if Path(path).suffix == ".toml" else json.loads(text)
        holders = np.asarray(doc["holders_mm"], dtype=float)
    except FileNotFoundError:
        raise UserError(f"plate file not found: {path}") from None
    except (ValueError, KeyError, TypeError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        why = " ".join(str(exc).split())
        raise UserError(f"{path}: needs holders_mm = [[x, y, z] x 3] ({why})") from None
    if holders.shape != (3, 3) or not np.all(np.isfinite(holders)):
        raise UserError(f"{path}: holders_mm must be three [x, y, z] points")
    return holders.tolist()


def read_poses(folder: Path) -> PoseSet:
    """Every complete pose recorded in a session folder, as the engine's PoseSet."""
    return Session.open(folder).pose_set()


def info(folder: Path) -> dict:
    """What `session info` prints: plan summary, segments, poses complete / planned, stops, faults."""
    s = Session.open(folder)
    rec = s.read()
    plan = s.plan
    metas = {m.get("file"): m for m in s.meta.get("segments", []) if isinstance(m, dict)}
    segs = []
    for seg in rec.segments:
        ev = [e for e in rec.events if e["segment"] == seg.path.name]
        stop = next((e for e in reversed(ev) if e.get("kind") == "stop"), None)
        m = metas.get(seg.path.name, {})
        segs.append({
            "file": seg.path.name, "bytes": seg.size, "records": len(seg.records), "finished": seg.finished,
            "started_utc": m.get("started_utc"), "stopped_utc": m.get("stopped_utc"),
            "stop_reason": stop["reason"] if stop else "killed (no stop record)",
            "stop_detail": stop.get("detail", "") if stop else seg.cut,
            "robot": m.get("robot_url"), "tracker": m.get("tracker_url"),
            "tracker_identity": m.get("tracker_identity"),
            "faults": sum(e.get("kind") in ("fault", "remeasure") for e in ev),
            "skips": sum(e.get("kind") == "skip" for e in ev)})
    complete = s.complete_poses(rec)
    return {
        "session": str(folder), "status": s.status(rec),
        "plan": {"robot": plan.robot.get("name"), "targets": len(plan.target_id), "poses": plan.n_poses,
                 "visits": len(plan.visit_pose), "order": plan.order, "samples": plan.samples,
                 "pattern": plan.pattern},
        "poses_complete": len(complete), "poses_planned": plan.n_poses,
        "visits_todo": len(rec.state.todo(plan)),
        "skipped": [{"visit": v, "pose": int(plan.visit_pose[v]), "reason": r}
                    for v, r in sorted(rec.state.skipped.items())],
        "segments": segs,
        "faults": [{k: e.get(k) for k in ("segment", "kind", "detail", "pose")} for e in rec.events
                   if e.get("kind") in ("fault", "remeasure", "skip")],
        "operator": s.meta.get("operator"), "cell": s.meta.get("cell"),
        "software_version": s.meta.get("software_version"),
    }


def verify(folder: Path) -> dict:
    """What `session verify` prints: per segment, complete records kept and what was cut where."""
    s = Session.open(folder)
    rec = s.read()
    segs = [{"file": seg.path.name, "bytes": seg.size, "complete_bytes": seg.complete_bytes,
             "records": len(seg.records), "finished": seg.finished, "cut": seg.cut,
             "smr_records": sum(r.topic == "/smr" for r in seg.records)} for seg in rec.segments]
    partial = [p for p in range(s.plan.n_poses) if rec.state.recorded(p) and not rec.state.complete(p)]
    return {"session": str(folder), "ok": all(x["finished"] for x in segs) and not rec.duplicates,
            "segments": segs, "poses_complete": len(s.complete_poses(rec)), "poses_planned": s.plan.n_poses,
            "poses_partial": partial, "duplicates_ignored": rec.duplicates}
