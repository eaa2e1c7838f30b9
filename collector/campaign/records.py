"""What the campaign engine emits: records on named topics, each a JSON-able dict (mm, degrees, seconds).

Every record is one MCAP message on its topic (collector.campaign.mcap_io); subscribers (the session
writer, the progress display, a test's list) receive them in order. Topics and their fields:

  /joints  visit, pose, q_cmd_deg, q_act_deg           joints commanded and read back at a visit
  /samples visit, pose, holder, samples_mm [[x,y,z]]   raw tracker samples of one SMR measurement
  /smr     visit, pose, holder, point_mm, std_mm, n_samples, faults, q_cmd_deg, q_act_deg, measured_ns
           one averaged SMR centre: the unit of the campaign (pose, holder); first one recorded wins;
           measured_ns: when the tracker backend had the samples (the message's log time comes later)
  /pose    pose, target, fiducial, q_deg, q_cmd_deg, smr_mm, std_mm, rigid_rms_mm, checks
           once per pose, when its third holder is recorded (informative: /smr is what is read back)
           a 6DoF probe plan: once per visit, the unit of the campaign (first one recorded wins):
           visit, pose, target, fiducial, q_deg, q_cmd_deg, position_mm, quaternion (w, x, y, z),
           rotvec_deg, std_mm, std_deg (the tracker's, per axis), n_samples, faults, measured_ns
  /env     visit, pose, temperature_c, pressure_mbar, humidity_pct, source, (reference)
           the air at each visit as the tracker reported it: source "measurement" (with the result,
           a weather station) or "status" (the tracker's status temperature; pressure, humidity null)
  /drift   k, before_visit, points_mm, q_deg, time_ns, measured_ns, baseline, d_mm, rms_mm, max_mm, ok,
           (dt_s, baseline_k, std_mm | the probe fields)   a reference visit (drift check): the reference
           pose's points (three SMRs, or the probe origin) and their displacement from the first reference
           visit; time_ns is the run clock's (drift-check schedule), measured_ns the points' mean stamp
  /event   kind, detail, (visit, pose, reason ...)     start, stop, fault, skip, operator, remeasure, plate,
           resume, and:
             tracker_fault  count, (pose, holder)      recoverable tracker-line faults (garbage, timeout)
                                                       that were retried and recovered: `count` of them
             reconnect      (device, attempts)         the robot link was lost and re-established
             drift          reference, rms_mm, max_mm, action   a drift check out of tolerance
  /tf      foxglove.FrameTransform (metres) for Foxglove, one tree rooted at "base" (each frame has one
           parent): base -> flange (the engine, per visit), tracker -> plate (the engine, per pose), and
           at the start of each segment (the writer, from the plan and the session's calibration):
           base -> tracker (the tracker frame in the robot base, when the plan knows it) and
           flange -> plate_calibrated (the calibrated X, when a calibration exists for the session)

`checkpoint` records are not written: they tell the writer to flush + fsync (after every visit) and the
progress display where the campaign is.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # for the annotation only: the records stay importable without the drivers
    from drivers.base import PoseMeasurement

BASE, FLANGE, TRACKER, PLATE, PLATE_CALIBRATED = "base", "flange", "tracker", "plate", "plate_calibrated"
PROBE = "probe"
TOPICS = ("/joints", "/samples", "/smr", "/pose", "/env", "/drift", "/event", "/tf")
CHECKPOINT = "checkpoint"
SCHEMAS = {
    "/joints": "localcal.Joints", "/samples": "localcal.Samples", "/smr": "localcal.SmrPoint",
    "/pose": "localcal.Pose", "/env": "localcal.Environment", "/drift": "localcal.DriftCheck",
    "/event": "localcal.Event", "/tf": "foxglove.FrameTransform",
}
_VEC3 = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
_NUMS = {"type": "array", "items": {"type": "number"}}
JSON_SCHEMAS: dict[str, dict] = {
    "/joints": {"type": "object", "properties": {
        "visit": {"type": "integer"}, "pose": {"type": "integer"}, "q_cmd_deg": _NUMS, "q_act_deg": _NUMS}},
    "/samples": {"type": "object", "properties": {
        "visit": {"type": "integer"}, "pose": {"type": "integer"}, "holder": {"type": "integer"},
        "samples_mm": {"type": "array", "items": _VEC3}}},
    "/smr": {"type": "object", "properties": {
        "visit": {"type": "integer"}, "pose": {"type": "integer"}, "holder": {"type": "integer"},
        "point_mm": _VEC3, "std_mm": _VEC3, "n_samples": {"type": "integer"},
        "faults": {"type": "array", "items": {"type": "string"}}, "q_cmd_deg": _NUMS, "q_act_deg": _NUMS,
        "measured_ns": {"type": "integer"}}},
    "/pose": {"type": "object", "properties": {
        "pose": {"type": "integer"}, "target": {"type": "integer"}, "fiducial": {"type": "integer"},
        "q_deg": _NUMS, "q_cmd_deg": _NUMS, "smr_mm": {"type": "array", "items": _VEC3},
        "std_mm": {"oneOf": [{"type": "array", "items": _VEC3}, _VEC3]},
        "rigid_rms_mm": {"type": ["number", "null"]}, "checks": {"type": "object"},
        "visit": {"type": "integer"}, "position_mm": _VEC3,
        "quaternion": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4},
        "rotvec_deg": _VEC3, "std_deg": _VEC3, "n_samples": {"type": "integer"},
        "faults": {"type": "array", "items": {"type": "string"}}, "measured_ns": {"type": "integer"}}},
    "/env": {"type": "object", "properties": {
        "visit": {"type": ["integer", "null"]}, "pose": {"type": "integer"},
        "temperature_c": {"type": ["number", "null"]}, "pressure_mbar": {"type": ["number", "null"]},
        "humidity_pct": {"type": ["number", "null"]}, "source": {"enum": ["measurement", "status"]},
        "reference": {"type": "integer"}}},
    "/drift": {"type": "object", "properties": {
        "k": {"type": "integer"}, "before_visit": {"type": "integer"},
        "points_mm": {"type": "array", "items": _VEC3}, "q_deg": _NUMS, "time_ns": {"type": "integer"},
        "measured_ns": {"type": "integer"}, "baseline": {"type": "boolean"},
        "d_mm": {"type": "array", "items": _VEC3},
        "rms_mm": {"type": "number"}, "max_mm": {"type": "number"}, "ok": {"type": "boolean"},
        "dt_s": {"type": "number"}, "baseline_k": {"type": "integer"}}},
    "/event": {"type": "object", "properties": {"kind": {"type": "string"}, "detail": {"type": "string"}}},
    "/tf": {
        "title": "foxglove.FrameTransform", "type": "object",
        "properties": {
            "timestamp": {"type": "object", "properties": {
                "sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
            "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
            "translation": {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}},
            "rotation": {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}},
        }},
}


@dataclass
class Record:
    """One message: topic, JSON-able data, wall time of creation (ns since the epoch)."""

    topic: str
    data: dict
    time_ns: int = field(default_factory=time.time_ns)


def frame_transform(T: np.ndarray, parent: str, child: str, time_ns: int) -> dict:
    """A foxglove.FrameTransform message of a pose T (4, 4) in mm (Foxglove wants metres)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    t = np.asarray(T)[:3, 3] / 1000.0
    return {
        "timestamp": {"sec": time_ns // 1_000_000_000, "nsec": time_ns % 1_000_000_000},
        "parent_frame_id": parent, "child_frame_id": child,
        "translation": {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
        "rotation": {"x": float(x), "y": float(y), "z": float(z), "w": float(w)},
    }


def probe_fields(m: PoseMeasurement) -> dict:
    """The /pose fields of a 6DoF PoseMeasurement (drivers.base): position, quaternion (w, x, y, z),
    rotation vector (deg), std (mm, deg), samples, faults."""
    from scipy.spatial.transform import Rotation

    T = np.asarray(m.pose_mm, dtype=float)
    rot = Rotation.from_matrix(T[:3, :3])
    x, y, z, w = rot.as_quat()
    return {"position_mm": floats(T[:3, 3]), "quaternion": [float(w), float(x), float(y), float(z)],
            "rotvec_deg": floats(np.degrees(rot.as_rotvec())), "std_mm": floats(m.std_mm),
            "std_deg": floats(m.std_deg), "n_samples": int(m.n_samples), "faults": list(m.faults),
            "measured_ns": int(m.measured_ns)}


def probe_pose(rec: dict) -> np.ndarray:
    """The probe's pose (4, 4) mm in the tracker frame from a 6DoF /pose record."""
    from scipy.spatial.transform import Rotation

    w, x, y, z = rec["quaternion"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    T[:3, 3] = rec["position_mm"]
    return T


def floats(a: object) -> list:
    """A float array as nested lists (JSON keeps every float64 exactly)."""
    return np.asarray(a, dtype=float).tolist()


def tracker_in_base(extra: dict) -> np.ndarray | None:
    """The tracker frame in the robot base (4, 4) mm, from a plan's `extra`, or None when it is not known.

    Accepted, first found wins: "tracker_in_base" {"t_mm", "rotvec_deg"} (the table's transform form);
    "tracker_pose" [x, y, z mm, rx, ry, rz rotation vector deg] (`localcal plan --tracker-pose`);
    "tracker_position_mm" with "tracker_rpy_deg" (a cell file's, Rz(yaw) Ry(pitch) Rx(roll)). A
    position alone is not a pose: None. Malformed values (extra is free-form) are None, never an error.
    """
    from scipy.spatial.transform import Rotation

    def vec(x: object, n: int) -> np.ndarray | None:
        try:
            v = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            return None
        return v if v.shape == (n,) and np.all(np.isfinite(v)) else None

    T = np.eye(4)
    tib = extra.get("tracker_in_base")
    if isinstance(tib, dict) and (t := vec(tib.get("t_mm"), 3)) is not None \
            and (r := vec(tib.get("rotvec_deg"), 3)) is not None:
        T[:3, :3], T[:3, 3] = Rotation.from_rotvec(np.radians(r)).as_matrix(), t
        return T
    if (v := vec(extra.get("tracker_pose"), 6)) is not None:
        T[:3, :3], T[:3, 3] = Rotation.from_rotvec(np.radians(v[3:])).as_matrix(), v[:3]
        return T
    t, rpy = vec(extra.get("tracker_position_mm"), 3), vec(extra.get("tracker_rpy_deg"), 3)
    if t is not None and rpy is not None:
        T[:3, :3], T[:3, 3] = Rotation.from_euler("ZYX", np.radians(rpy[::-1])).as_matrix(), t
        return T
    return None


def static_frames(tracker_mm: np.ndarray | None, X_mm: np.ndarray | None, time_ns: int) -> list[dict]:
    """The /tf messages that join the engine's two trees: base -> tracker and flange -> plate_calibrated."""
    out = []
    if tracker_mm is not None:
        out.append(frame_transform(tracker_mm, BASE, TRACKER, time_ns))
    if X_mm is not None:
        out.append(frame_transform(X_mm, FLANGE, PLATE_CALIBRATED, time_ns))
    return out
