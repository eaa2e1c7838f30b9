"""The calibration table: one versioned JSON file holding the global and every local calibration.

Schema "localcal.table", schema_version 1. Lengths in mm, angles in degrees. A transform is encoded as
``{"t_mm": [x, y, z], "rotvec_deg": [rx, ry, rz]}``: the translation and the rotation vector (axis times
angle, degrees) of the rotation part, so every number is directly readable and exact to round-trip.

Top level (all keys required unless marked optional)::

    schema          "localcal.table"
    schema_version  1
    robot           {"name", "urdf_sha256", "flange" (strings), "joint_names": [n names]}
    plate           plate geometry (calib.triplet.PlateGeometry.to_dict(), mm) or null
    end_effector    {"definition": text, "tool_mm": [3]}: where the end-effector frame sits on the plate
    solver          {"name": "shah" | "shah+refine", ...options: "loss", "f_scale_mm", "neighbours" (dense
                    tables), "sigma_threshold_deg"}
    provenance      {"source": file or session, "software_version": localcal's version, "created_utc":
                    ISO 8601} (strings; extra keys kept)
    global          {"X": transform, "Y": transform, "quality": quality}
    entries         list of K entries, each:
        target          int target id
        q_deg           [n] joint centre (the target's joints)
        target_pose     transform: the target pose in the sensor frame (S_k)
        X, Y            transforms: local flange -> end effector, sensor -> robot base
        domain          {"q_min_deg": [n], "q_max_deg": [n], "radius_mm": r}: per-joint min/max over the
                        group's fiducials including fiducial 0, the target itself (dense tables: the
                        centre's neighbours, itself included); radius of their positions around the
                        target (sensor frame)
        quality         {"sigma_deg": sigma_k or null, "rot_rms_deg", "pos_rms_mm", "n_poses",
                        "flags": [str]}; flags: "degenerate" (never used by the correction),
                        "no_target_pose", "sigma_above_<t>_deg"

Hand-eye convention: R X = Y S with R the flange pose in the robot base (FK), X flange -> end effector,
Y sensor -> robot base, S end effector in the sensor frame. A world/sensor pose T_S maps to the robot as
T_R = Y T_S X^-1. In memory the entries are stacked arrays (radians, mm) so correction is vectorized.
"""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass, field
from datetime import UTC, datetime
from functools import cached_property
from importlib import metadata
from pathlib import Path

import numpy as np

from calib import se3
from calib.fileio import write_atomic
from calib.kinematics import RobotModel
from calib.se3 import Array

SCHEMA = "localcal.table"
SCHEMA_VERSION = 1


def software_version() -> str:
    """The installed localcal version, recorded in every table's provenance."""
    try:
        return metadata.version("localcal")
    except metadata.PackageNotFoundError:
        return "unknown"


def robot_info(model: RobotModel) -> dict:
    """The table's robot block: the model's name, URDF hash, flange frame and joint names."""
    return {"name": model.name, "urdf_sha256": model.urdf_sha256, "flange": model.flange,
            "joint_names": list(model.joint_names)}


def end_effector_info(plate: object | None, definition: str = "") -> dict:
    """Where the end-effector frame sits: a text definition and the tool point (mm) on the plate."""
    tool = getattr(plate, "tool_mm", np.zeros(3))
    if definition:
        text = definition
    elif plate is not None:
        text = "plate frame of the three SMR holders (calib.triplet.plate_frame), offset by tool_mm"
    else:
        text = "end-effector frame of the 6-DOF sensor"
    return {"definition": text, "tool_mm": [float(v) for v in np.asarray(tool, dtype=float)]}


def provenance_info(source: dict | str) -> dict:
    """Provenance of a table: source file or session, software version and creation time (UTC)."""
    if isinstance(source, dict):
        out = dict(source)
    else:
        out = {"source": str(source)}
    out.setdefault("source", "")
    out.setdefault("software_version", software_version())
    out.setdefault("created_utc", datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"))
    return out


@dataclass
class CalibrationTable:
    """Global calibration plus K local entries, stacked: arrays (K, ...) in radians and mm."""

    robot: dict
    plate: dict | None
    end_effector: dict
    solver: dict
    provenance: dict
    X0: Array
    Y0: Array
    global_quality: dict
    target_id: np.ndarray  # (K,)
    q_centre_rad: Array  # (K, n)
    S_target: Array  # (K, 4, 4)
    X: Array  # (K, 4, 4)
    Y: Array  # (K, 4, 4)
    domain_lo_rad: Array  # (K, n)
    domain_hi_rad: Array  # (K, n)
    radius_mm: Array  # (K,)
    sigma_rad: Array  # (K,), NaN when unknown
    rot_rms_rad: Array  # (K,)
    pos_rms_mm: Array  # (K,)
    n_poses: np.ndarray  # (K,)
    flags: list[list[str]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.target_id)

    @property
    def n_joints(self) -> int:
        return self.q_centre_rad.shape[1]

    # precomputed for correction (built once per loaded table)
    @cached_property
    def X_inv(self) -> Array:
        return se3.inv(self.X)

    @cached_property
    def X0_inv(self) -> Array:
        return se3.inv(self.X0)

    @cached_property
    def usable(self) -> np.ndarray:
        """Entries the correction may choose: degenerate ones are never used."""
        return np.array(["degenerate" not in f for f in self.flags], dtype=bool)

    def check_model(self, model: RobotModel) -> None:
        """Raise if the table was built for another robot model or joint count."""
        if model.n_joints != self.n_joints:
            raise ValueError(f"table has {self.n_joints} joints, model {model.name} has {model.n_joints}")
        sha = self.robot.get("urdf_sha256")
        if sha and sha != model.urdf_sha256:
            raise ValueError(
                f"table was built for robot '{self.robot.get('name')}' (urdf sha256 {sha[:12]}...), "
                f"not for '{model.name}' ({model.urdf_sha256[:12]}...)"
            )

    # ---- JSON ------------------------------------------------------------------------------------
    def to_json(self) -> dict:
        deg = np.degrees
        entries = []
        for k in range(len(self)):
            s = self.sigma_rad[k]
            entries.append({
                "target": int(self.target_id[k]),
                "q_deg": _list(deg(self.q_centre_rad[k])),
                "target_pose": _tf(self.S_target[k]),
                "X": _tf(self.X[k]),
                "Y": _tf(self.Y[k]),
                "domain": {"q_min_deg": _list(deg(self.domain_lo_rad[k])),
                           "q_max_deg": _list(deg(self.domain_hi_rad[k])),
                           "radius_mm": float(self.radius_mm[k])},
                "quality": {"sigma_deg": None if np.isnan(s) else float(deg(s)),
                            "rot_rms_deg": float(deg(self.rot_rms_rad[k])),
                            "pos_rms_mm": float(self.pos_rms_mm[k]),
                            "n_poses": int(self.n_poses[k]), "flags": list(self.flags[k])},
            })
        # copies: editing the returned document must not change the table
        return copy.deepcopy({
            "schema": SCHEMA, "schema_version": SCHEMA_VERSION,
            "robot": self.robot, "plate": self.plate, "end_effector": self.end_effector,
            "solver": self.solver, "provenance": self.provenance,
            "global": {"X": _tf(self.X0), "Y": _tf(self.Y0), "quality": self.global_quality},
        }) | {"entries": entries}

    @classmethod
    def from_json(cls, d: object, where: str = "table") -> CalibrationTable:
        v = _Validator(where)
        d = v.obj(d, "")
        if d.get("schema") != SCHEMA:
            raise ValueError(
                f"{where}: not a localcal table (schema {d.get('schema')!r}, expected {SCHEMA!r})"
            )
        if d.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(
                f"{where}: unsupported schema_version {d.get('schema_version')!r} (this software reads "
                f"{SCHEMA_VERSION})"
            )
        robot = v.obj(v.key(d, "robot", ""), "robot")
        for k in ("name", "urdf_sha256", "flange"):
            v.str(v.key(robot, k, "robot"), f"robot.{k}")
        names = v.key(robot, "joint_names", "robot")
        if not isinstance(names, list) or not names or not all(isinstance(x, str) for x in names):
            raise ValueError(f"{where}: robot.joint_names must be a non-empty list of strings")
        n = len(names)
        solver = v.obj(v.key(d, "solver", ""), "solver")
        v.str(v.key(solver, "name", "solver"), "solver.name")
        provenance = v.obj(v.key(d, "provenance", ""), "provenance")
        for k in ("source", "software_version", "created_utc"):
            v.str(v.key(provenance, k, "provenance"), f"provenance.{k}")
        g = v.obj(v.key(d, "global", ""), "global")
        raw = v.key(d, "entries", "")
        if not isinstance(raw, list):
            raise ValueError(f"{where}: entries must be a list")
        K = len(raw)
        q, lo, hi = np.zeros((K, n)), np.zeros((K, n)), np.zeros((K, n))
        St, X, Y = np.zeros((K, 4, 4)), np.zeros((K, 4, 4)), np.zeros((K, 4, 4))
        tid, npos = np.zeros(K, dtype=int), np.zeros(K, dtype=int)
        rad, sig, rr, pr = np.zeros(K), np.zeros(K), np.zeros(K), np.zeros(K)
        flags: list[list[str]] = []
        for k, e in enumerate(raw):
            p = f"entries[{k}]"
            e = v.obj(e, p)
            tid[k] = v.int(v.key(e, "target", p), f"{p}.target")
            q[k] = np.radians(v.vec(v.key(e, "q_deg", p), n, f"{p}.q_deg"))
            St[k] = v.tf(v.key(e, "target_pose", p), f"{p}.target_pose")
            X[k] = v.tf(v.key(e, "X", p), f"{p}.X")
            Y[k] = v.tf(v.key(e, "Y", p), f"{p}.Y")
            dom = v.obj(v.key(e, "domain", p), f"{p}.domain")
            lo[k] = np.radians(v.vec(v.key(dom, "q_min_deg", f"{p}.domain"), n, f"{p}.domain.q_min_deg"))
            hi[k] = np.radians(v.vec(v.key(dom, "q_max_deg", f"{p}.domain"), n, f"{p}.domain.q_max_deg"))
            rad[k] = v.num(v.key(dom, "radius_mm", f"{p}.domain"), f"{p}.domain.radius_mm")
            if np.any(lo[k] > hi[k]):
                raise ValueError(f"{where}: {p}.domain has q_min_deg > q_max_deg")
            qa = v.obj(v.key(e, "quality", p), f"{p}.quality")
            s = v.key(qa, "sigma_deg", f"{p}.quality")
            sig[k] = np.nan if s is None else np.radians(v.num(s, f"{p}.quality.sigma_deg"))
            rr[k] = np.radians(v.num(v.key(qa, "rot_rms_deg", f"{p}.quality"), f"{p}.quality.rot_rms_deg"))
            pr[k] = v.num(v.key(qa, "pos_rms_mm", f"{p}.quality"), f"{p}.quality.pos_rms_mm")
            npos[k] = v.int(v.key(qa, "n_poses", f"{p}.quality"), f"{p}.quality.n_poses")
            fl = v.key(qa, "flags", f"{p}.quality")
            if not isinstance(fl, list) or not all(isinstance(x, str) for x in fl):
                raise ValueError(f"{where}: {p}.quality.flags must be a list of strings")
            flags.append(list(fl))
        ee = v.obj(v.key(d, "end_effector", ""), "end_effector")
        v.vec(v.key(ee, "tool_mm", "end_effector"), 3, "end_effector.tool_mm")
        plate = d.get("plate")
        if plate is not None:
            v.obj(plate, "plate")
        return cls(
            robot=robot, plate=plate, end_effector=ee,
            solver=solver, provenance=provenance,
            X0=v.tf(v.key(g, "X", "global"), "global.X"), Y0=v.tf(v.key(g, "Y", "global"), "global.Y"),
            global_quality=v.obj(v.key(g, "quality", "global"), "global.quality"),
            target_id=tid, q_centre_rad=q, S_target=St, X=X, Y=Y, domain_lo_rad=lo, domain_hi_rad=hi,
            radius_mm=rad, sigma_rad=sig, rot_rms_rad=rr, pos_rms_mm=pr, n_poses=npos, flags=flags,
        )


def _list(a: Array) -> list[float]:
    return [float(x) for x in np.asarray(a).ravel()]


def _tf(T: Array) -> dict:
    return {"t_mm": _list(T[:3, 3]), "rotvec_deg": _list(np.degrees(se3.to_rotvec(T)))}


class _Validator:
    """Type checks that name the file and the field in one line."""

    def __init__(self, where: str) -> None:
        self.where = where

    def fail(self, field_: str, msg: str) -> ValueError:
        return ValueError(f"{self.where}: {field_ or 'top level'} {msg}")

    def key(self, d: dict, k: str, parent: str) -> object:
        if k not in d:
            raise self.fail(f"{parent}.{k}" if parent else k, "is missing")
        return d[k]

    def obj(self, x: object, f: str) -> dict:
        if not isinstance(x, dict):
            raise self.fail(f, f"must be an object, got {type(x).__name__}")
        return x

    def num(self, x: object, f: str) -> float:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not np.isfinite(x):
            raise self.fail(f, f"must be a finite number, got {x!r}")
        return float(x)

    def str(self, x: object, f: str) -> str:
        if not isinstance(x, str):
            raise self.fail(f, f"must be a string, got {x!r}")
        return x

    def int(self, x: object, f: str) -> int:
        if isinstance(x, bool) or not isinstance(x, int):
            raise self.fail(f, f"must be an integer, got {x!r}")
        return x

    def vec(self, x: object, n: int, f: str) -> Array:
        if not isinstance(x, list) or len(x) != n:
            got = len(x) if isinstance(x, list) else type(x).__name__
            raise self.fail(f, f"must be a list of {n} numbers, got {got}")
        return np.array([self.num(v, f) for v in x])

    def tf(self, x: object, f: str) -> Array:
        d = self.obj(x, f)
        t = self.vec(self.key(d, "t_mm", f), 3, f"{f}.t_mm")
        rv = self.vec(self.key(d, "rotvec_deg", f), 3, f"{f}.rotvec_deg")
        return se3.from_rotvec(np.radians(rv), t)


def save(table: CalibrationTable, path: str | Path) -> Path:
    """Write the table atomically (see write_atomic)."""
    path = Path(path)
    write_atomic(path, json.dumps(table.to_json(), indent=1, allow_nan=False) + "\n")
    return path


def load(path: str | Path) -> CalibrationTable:
    """Read and validate a table file; every problem is a one-line ValueError naming file and field."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration table not found: {path}")
    try:
        d = json.loads(path.read_text())
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text file ({exc.reason})") from exc
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from exc
    return CalibrationTable.from_json(d, str(path))
