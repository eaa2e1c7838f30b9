"""What the campaign engine emits: records on named topics, each a JSON-able dict (mm, degrees, seconds).

Every record is one MCAP message on its topic (collector.campaign.mcap_io); subscribers (the session
writer, the progress display, a test's list) receive them in order. Topics and their fields:

  /joints  visit, pose, q_cmd_deg, q_act_deg           joints commanded and read back at a visit
  /samples visit, pose, holder, samples_mm [[x,y,z]]   raw tracker samples of one SMR measurement
  /smr     visit, pose, holder, point_mm, std_mm, n_samples, faults, q_cmd_deg, q_act_deg
           one averaged SMR centre: the unit of the campaign (pose, holder); first one recorded wins
  /pose    pose, target, fiducial, q_deg, q_cmd_deg, smr_mm, std_mm, rigid_rms_mm, checks
           once per pose, when its third holder is recorded (informative: /smr is what is read back)
  /event   kind, detail, (visit, pose, reason ...)     start, stop, fault, skip, operator, remeasure, plate
  /tf      foxglove.FrameTransform: flange in robot base, plate in the tracker frame (metres), for Foxglove

`checkpoint` records are not written: they tell the writer to flush + fsync (after every visit) and the
progress display where the campaign is.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

TOPICS = ("/joints", "/samples", "/smr", "/pose", "/event", "/tf")
CHECKPOINT = "checkpoint"
SCHEMAS = {
    "/joints": "localcal.Joints", "/samples": "localcal.Samples", "/smr": "localcal.SmrPoint",
    "/pose": "localcal.Pose", "/event": "localcal.Event", "/tf": "foxglove.FrameTransform",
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
        "faults": {"type": "array", "items": {"type": "string"}}, "q_cmd_deg": _NUMS, "q_act_deg": _NUMS}},
    "/pose": {"type": "object", "properties": {
        "pose": {"type": "integer"}, "target": {"type": "integer"}, "fiducial": {"type": "integer"},
        "q_deg": _NUMS, "q_cmd_deg": _NUMS, "smr_mm": {"type": "array", "items": _VEC3},
        "std_mm": {"type": "array", "items": _VEC3}, "rigid_rms_mm": {"type": ["number", "null"]},
        "checks": {"type": "object"}}},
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


def floats(a: object) -> list:
    """A float array as nested lists (JSON keeps every float64 exactly)."""
    return np.asarray(a, dtype=float).tolist()
