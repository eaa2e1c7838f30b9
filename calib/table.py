"""The calibration table: one versioned JSON file holding the global and every local calibration.

Schema "localcal.table", schema_version 2 (version 1 files, without the optional blocks, still read).
Lengths in mm, angles in degrees. A transform is encoded as ``{"t_mm": [x, y, z], "rotvec_deg": [rx, ry,
rz]}``: the translation and the rotation vector (axis times angle, degrees) of the rotation part, so
every number is directly readable and exact to round-trip.

Top level (all keys required unless marked optional)::

    schema          "localcal.table"
    schema_version  2 (an integer)
    robot           {"name" (a model name, no path), "urdf_sha256" (64 hex digits), "flange" (strings),
                    "joint_names": [n names]}: all four must match the model the table is used with
    plate           plate geometry (calib.triplet.PlateGeometry.to_dict(), mm) or null
    end_effector    {"definition": text, "tool_mm": [3]}: where the end-effector frame sits on the plate
    solver          {"name": "shah" | "shah+refine", ...options: "loss", "f_scale_mm", "neighbours" (dense
                    tables), "sigma_threshold_deg"}
    provenance      {"source": file or session, "software_version": localcal's version, "created_utc":
                    ISO 8601} (strings; extra keys kept)
    global          {"X": transform, "Y": transform, "quality": {"rot_rms_deg", "pos_rms_mm" (numbers >= 0),
                    "n_poses" (int), "flags": [str]}}
    entries         list of K >= 1 entries (unique targets), each:
        target          int target id
        q_deg           [n] joint centre (the target's joints)
        target_pose     transform: the target pose in the sensor frame (S_k)
        X, Y            transforms: local flange -> end effector, sensor -> robot base (a degenerate
                        entry holds the global X, Y it falls back to)
        domain          {"q_min_deg": [n], "q_max_deg": [n], "radius_mm": r}: per-joint min/max over the
                        group's fiducials including fiducial 0, the target itself (dense tables: the
                        centre's neighbours, itself included); radius of their positions around the
                        target (sensor frame)
        quality         {"sigma_deg": sigma_k or null, "rot_rms_deg", "pos_rms_mm", "n_poses",
                        "flags": [str]}; flags that make an entry unusable (never chosen by the
                        correction): "degenerate", "deviates_from_global" (its X or Y far from the global
                        one), "residual_outlier" (its fit residuals far above the campaign's); others:
                        "no_target_pose", "sigma_above_<t>_deg"
                    or, in a binary table, {"stored_in": "<file>.npz", "count": K, "flags": {"<index>":
                    [str]}} with the entry arrays in the companion file (below).
    arrays          optional {"file": "<name>.npz", "sha256": hex digest of that file}: the binary
                    companion in the same folder (numpy .npz, no pickles), checked on load. Keys
                    (float64 unless noted): target (K, int64), q_deg, q_min_deg, q_max_deg (K, n),
                    target_pose, X, Y (K, 6: t_mm then rotvec_deg), radius_mm, sigma_deg (NaN = null),
                    rot_rms_deg, pos_rms_mm (K), n_poses (K, int64); field_q_deg (J, n), field_t_mm,
                    field_rotvec_deg (J, 3) when there is a correctors block; when the GP field has an
                    arm trend (correctors.field.gp.trend) also field_gp_t_mm, field_gp_rotvec_deg (J, 3:
                    the residuals the trend leaves, which the GP interpolates), field_trend_beta (P,)
                    and field_trend_cov (P, P, symmetric): the trend's coefficients in residual units
                    (mm, rad) per unit parameter and their covariance, P = trend.n_params.
    inline_arrays   optional, instead of "arrays" for small tables: {"field_q_deg": [[n]...],
                    "field_t_mm": [[3]...], "field_rotvec_deg": [[3]...]} and the trend's arrays
                    (field_trend_beta a flat list)
    correctors      optional (calib.correctors.state_to_json): {"default": corrector name, "auto": the
                    cross-validated choice, "region": {"nearest_max_deg"}, "error_models": {name: {...}},
                    "cross_validation": {name: figures}, "field": null or {"idw": params, "gp": params},
                    optional "parts": {name: the own state of a corrector that has one}}; names are
                    those of calib.correctors.registry, each corrector checks its own part;
                    the residual field's measured joints and residuals are the field_* arrays; gp
                    params may hold "trend": {"harmonics" (of the basis), "harmonics_used" and
                    "gravity_axes_used" (1 or 3, chosen by GCV), "n_params" (=
                    calib.arm_trend.n_params(n, harmonics)), "lambda_rel"}.

Plausible ranges are checked on load: rotation vectors <= 180 deg in norm, translations and radii
<= 1e5 mm, joints within +-3600 deg, integers within 64 bits, quality figures >= 0.

Hand-eye convention: R X = Y S with R the flange pose in the robot base (FK), X flange -> end effector,
Y sensor -> robot base, S end effector in the sensor frame. A world/sensor pose T_S maps to the robot as
T_R = Y T_S X^-1. In memory the entries are stacked arrays (radians, mm) so correction is vectorized.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import re
from dataclasses import dataclass, field
from datetime import UTC, datetime
from functools import cached_property
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, TypedDict, cast

import numpy as np

from calib import se3
from calib.correctors import registry
from calib.errors import InputError
from calib.fileio import JOINT_LIMIT_DEG, POSITION_LIMIT_MM, DocChecker, read_json, short, write_atomic
from calib.kinematics import RobotModel
from calib.se3 import Array

if TYPE_CHECKING:
    from calib.correctors.state import CorrectorsDoc

SCHEMA = "localcal.table"
SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)
UNUSABLE_FLAGS = ("degenerate", "deviates_from_global", "residual_outlier")
BINARY_MIN_ROWS = 1000  # entries (or field poses) from which save() writes the .npz companion
ROTVEC_LIMIT_DEG = 180.0 * (1.0 + 1e-9)
KeyShape = str | int  # "i" int64, "q" joints, "p"/"pp" trend params, k columns (0: a vector)
_ENTRY_KEYS: dict[str, KeyShape] = {
    "target": "i", "q_deg": "q", "q_min_deg": "q", "q_max_deg": "q", "target_pose": 6, "X": 6, "Y": 6,
    "radius_mm": 0, "sigma_deg": 0, "rot_rms_deg": 0, "pos_rms_mm": 0, "n_poses": "i"}
_RANGE = "is not finite or out of the plausible range"
_FIELD_KEYS: dict[str, KeyShape] = {"field_q_deg": "q", "field_t_mm": 3, "field_rotvec_deg": 3}
# present exactly when the GP field has an arm trend (correctors.field.gp.trend): P = its n_params
_TREND_KEYS: dict[str, KeyShape] = {"field_gp_t_mm": 3, "field_gp_rotvec_deg": 3, "field_trend_beta": "p",
                                    "field_trend_cov": "pp"}
TREND_VALUE_LIMIT = 1e12
JSONObj = dict[str, object]  # a JSON object as read (checked by _Validator before use)


class RobotDoc(TypedDict):
    """The table's robot block: all four must match the model the table is used with."""

    name: str
    urdf_sha256: str
    flange: str
    joint_names: list[str]


class QualityDoc(TypedDict):
    """A fit's quality (global.quality): rms errors over its poses and its flags."""

    rot_rms_deg: float
    pos_rms_mm: float
    n_poses: int
    flags: list[str]


def _trend_params(correctors: CorrectorsDoc) -> int:
    """The arm trend's parameter count (0: no trend), checked against the robot's joint count later by
    the corrector that evaluates it."""
    fd = correctors.get("field")
    gp = None if fd is None else fd.get("gp")
    t = None if gp is None else gp.get("trend")
    return 0 if not isinstance(t, dict) else int(t["n_params"])


def software_version() -> str:
    """The installed localcal version, recorded in every table's provenance."""
    try:
        return metadata.version("localcal")
    except metadata.PackageNotFoundError:
        return "unknown"


def robot_info(model: RobotModel) -> RobotDoc:
    """The table's robot block: the model's name, URDF hash, flange frame and joint names."""
    return {"name": model.name, "urdf_sha256": model.urdf_sha256, "flange": model.flange,
            "joint_names": list(model.joint_names)}


def end_effector_info(plate: object | None, definition: str = "") -> JSONObj:
    """Where the end-effector frame sits: a text definition and the tool point (mm) on the plate."""
    tool = getattr(plate, "tool_mm", np.zeros(3))
    if definition:
        text = definition
    elif plate is not None:
        text = "plate frame of the three SMR holders (calib.triplet.plate_frame), offset by tool_mm"
    else:
        text = "end-effector frame of the 6-DOF sensor"
    return {"definition": text, "tool_mm": [float(v) for v in np.asarray(tool, dtype=float)]}


def provenance_info(source: JSONObj | str) -> JSONObj:
    """Provenance of a table: source file or session, software version and creation time (UTC)."""
    out: JSONObj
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
    """Global calibration plus K local entries, stacked: arrays (K, ...) in radians and mm.

    correctors/arrays: the optional fitted state of the other correctors (calib.correctors) and its
    arrays (field_q_deg, field_t_mm, field_rotvec_deg), kept in file units."""

    robot: RobotDoc
    plate: JSONObj | None
    end_effector: JSONObj
    solver: JSONObj
    provenance: JSONObj
    X0: Array
    Y0: Array
    global_quality: QualityDoc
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
    correctors: CorrectorsDoc | None = None
    arrays: dict[str, Array] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.target_id)

    @property
    def n_joints(self) -> int:
        return int(self.q_centre_rad.shape[1])

    # precomputed for correction (built once per loaded table)
    @cached_property
    def X_inv(self) -> Array:
        return se3.inv(self.X)

    @cached_property
    def X0_inv(self) -> Array:
        return se3.inv(self.X0)

    @cached_property
    def usable(self) -> np.ndarray:
        """Entries the correction may choose: degenerate, deviating or outlier ones are never used."""
        return np.array([not any(u in f for u in UNUSABLE_FLAGS) for f in self.flags], dtype=bool)

    @property
    def default_corrector(self) -> str:
        return registry.DEFAULT if self.correctors is None else self.correctors["default"]

    def check_model(self, model: RobotModel) -> None:
        """Raise unless the table was built for this robot model: URDF hash, flange frame, joint names."""
        if model.n_joints != self.n_joints:
            raise InputError(f"table has {self.n_joints} joints, model {model.name} has {model.n_joints}")
        sha = self.robot.get("urdf_sha256") or ""
        if sha != model.urdf_sha256:
            raise InputError(
                f"table was built for robot '{self.robot.get('name')}' "
                f"(urdf sha256 {sha[:12] or '(none)'}...), "
                f"not for '{model.name}' ({model.urdf_sha256[:12]}...)"
            )
        if self.robot.get("flange") != model.flange:
            fl = self.robot.get("flange")
            raise InputError(f"table was built with flange frame '{fl}', the model uses "
                             f"'{model.flange}': give --flange {fl}")
        if list(self.robot.get("joint_names", [])) != list(model.joint_names):
            raise InputError(f"table's joint names {self.robot.get('joint_names')} are not the model's "
                             f"{list(model.joint_names)}")

    # ---- arrays in file units --------------------------------------------------------------------
    def entry_arrays(self) -> dict[str, Array]:
        """The entries as the binary companion stores them (degrees, mm)."""
        deg = np.degrees

        def six(T: Array) -> Array:
            return np.concatenate([T[:, :3, 3], deg(se3.to_rotvec(T))], axis=1)
        return {"target": np.asarray(self.target_id, dtype=np.int64), "q_deg": deg(self.q_centre_rad),
                "q_min_deg": deg(self.domain_lo_rad), "q_max_deg": deg(self.domain_hi_rad),
                "target_pose": six(self.S_target), "X": six(self.X), "Y": six(self.Y),
                "radius_mm": np.asarray(self.radius_mm, dtype=float), "sigma_deg": deg(self.sigma_rad),
                "rot_rms_deg": deg(self.rot_rms_rad), "pos_rms_mm": np.asarray(self.pos_rms_mm, dtype=float),
                "n_poses": np.asarray(self.n_poses, dtype=np.int64)}

    # ---- JSON ------------------------------------------------------------------------------------
    def _head(self) -> JSONObj:
        d: JSONObj = copy.deepcopy({
            "schema": SCHEMA, "schema_version": SCHEMA_VERSION,
            "robot": self.robot, "plate": self.plate, "end_effector": self.end_effector,
            "solver": self.solver, "provenance": self.provenance,
            "global": {"X": _tf(self.X0), "Y": _tf(self.Y0), "quality": self.global_quality},
        })
        if self.correctors is not None:
            d["correctors"] = copy.deepcopy(self.correctors)
        return d

    def to_json(self) -> JSONObj:
        """The whole table as one JSON document (arrays inline): what small tables are saved as."""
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
        d = self._head() | {"entries": entries}
        if self.arrays:
            d["inline_arrays"] = {k: np.asarray(v).tolist() for k, v in self.arrays.items()}
        return d

    def to_binary(self, npz_name: str) -> tuple[JSONObj, dict[str, Array]]:
        """The JSON document of a binary table (entries and field arrays in npz_name) and those arrays."""
        d = self._head()
        d["entries"] = {"stored_in": npz_name, "count": len(self),
                        "flags": {str(k): list(f) for k, f in enumerate(self.flags) if f}}
        return d, self.entry_arrays() | {k: np.asarray(v, dtype=float) for k, v in self.arrays.items()}

    @classmethod
    def from_json(cls, d: object, where: str = "table", arrays: dict[str, Array] | None = None
                  ) -> CalibrationTable:
        """A validated table from its JSON document (and, for a binary table, its companion's arrays)."""
        v = _Validator(where)
        d = v.obj(d, "")
        if d.get("schema") != SCHEMA:
            raise InputError(
                f"{where}: not a localcal table (schema {d.get('schema')!r}, expected {SCHEMA!r})"
            )
        ver = d.get("schema_version")
        if isinstance(ver, bool) or not isinstance(ver, int) or ver not in READABLE_VERSIONS:
            raise InputError(
                f"{where}: unsupported schema_version {ver!r} (this software reads "
                f"{', '.join(map(str, READABLE_VERSIONS))})"
            )
        robot = v.obj(v.key(d, "robot", ""), "robot")
        name, sha, _ = (v.str(v.key(robot, k, "robot"), f"robot.{k}")
                        for k in ("name", "urdf_sha256", "flange"))
        if not re.fullmatch(r"[0-9a-f]{64}", sha):
            raise v.fail("robot.urdf_sha256", f"must be 64 hex digits, got {sha!r}")
        if not name or "/" in name or "\\" in name or name.startswith(".") or name.lower().endswith(".urdf"):
            raise v.fail("robot.name", f"must be a model name, not a path: {name!r}")
        names = v.key(robot, "joint_names", "robot")
        if not isinstance(names, list) or not names or not all(isinstance(x, str) for x in names):
            raise InputError(f"{where}: robot.joint_names must be a non-empty list of strings")
        n = len(names)
        solver = v.obj(v.key(d, "solver", ""), "solver")
        v.str(v.key(solver, "name", "solver"), "solver.name")
        provenance = v.obj(v.key(d, "provenance", ""), "provenance")
        for k in ("source", "software_version", "created_utc"):
            v.str(v.key(provenance, k, "provenance"), f"provenance.{k}")
        g = v.obj(v.key(d, "global", ""), "global")
        quality = v.quality(v.key(g, "quality", "global"), "global.quality")
        raw = v.key(d, "entries", "")
        if isinstance(raw, list):
            a, flags = v.entries(raw, n)
        elif isinstance(raw, dict) and "stored_in" in raw:
            if arrays is None:
                raise v.fail("entries", f"are stored in {short(raw['stored_in'])} but the table has no "
                             "arrays block")
            K = v.int(v.key(raw, "count", "entries"), "entries.count")
            a = {k: arrays[k] for k in _ENTRY_KEYS}
            if len(a["target"]) != K:
                raise v.fail("entries.count", f"is {K} but the arrays hold {len(a['target'])} entries")
            flags = v.sparse_flags(v.key(raw, "flags", "entries"), K)
        else:
            raise InputError(f"{where}: entries must be a list")
        v.entry_ranges(a, n, "list" if isinstance(raw, list) else "arrays")
        ee = v.obj(v.key(d, "end_effector", ""), "end_effector")
        v.vec(v.key(ee, "tool_mm", "end_effector"), 3, "end_effector.tool_mm", POSITION_LIMIT_MM)
        plate = d.get("plate")
        if plate is not None:
            v.obj(plate, "plate")
        correctors = d.get("correctors")
        field_arrays: dict[str, Array] = {}
        if correctors is not None:
            correctors = v.correctors(correctors, n)
            P = _trend_params(correctors)
            if "inline_arrays" in d:
                field_arrays = v.inline_arrays(d["inline_arrays"], n, P)
            elif arrays is not None and all(k in arrays for k in _FIELD_KEYS):
                keys = list(_FIELD_KEYS) + (list(_TREND_KEYS) if P else [])
                missing = [k for k in keys if k not in arrays]
                if missing:
                    raise v.fail("arrays.file", f"lacks {', '.join(missing)} (the field's arm trend)")
                field_arrays = {k: arrays[k] for k in keys}
                v.field_ranges(field_arrays, n, P)
            else:
                raise v.fail("correctors", "needs the field arrays (inline_arrays or the arrays file)")
        rad = np.radians
        return cls(
            robot=cast(RobotDoc, robot), plate=None if plate is None else v.obj(plate, "plate"),
            end_effector=ee,
            solver=solver, provenance=provenance,
            X0=v.tf(v.key(g, "X", "global"), "global.X"), Y0=v.tf(v.key(g, "Y", "global"), "global.Y"),
            global_quality=quality,
            target_id=a["target"].astype(int), q_centre_rad=rad(a["q_deg"]),
            S_target=_from6(a["target_pose"]),
            X=_from6(a["X"]), Y=_from6(a["Y"]), domain_lo_rad=rad(a["q_min_deg"]),
            domain_hi_rad=rad(a["q_max_deg"]), radius_mm=a["radius_mm"], sigma_rad=rad(a["sigma_deg"]),
            rot_rms_rad=rad(a["rot_rms_deg"]), pos_rms_mm=a["pos_rms_mm"], n_poses=a["n_poses"].astype(int),
            flags=flags, correctors=correctors, arrays=field_arrays,
        )


def _list(a: Array) -> list[float]:
    return [float(x) for x in np.asarray(a).ravel()]


def _tf(T: Array) -> JSONObj:
    return {"t_mm": _list(T[:3, 3]), "rotvec_deg": _list(np.degrees(se3.to_rotvec(T)))}


def _from6(a: Array) -> Array:
    """(K, 6) t_mm + rotvec_deg → (K, 4, 4); empty-safe."""
    if len(a) == 0:
        return np.zeros((0, 4, 4))
    return se3.from_rotvec(np.radians(a[:, 3:]), a[:, :3])


class _Validator(DocChecker):
    """DocChecker plus the table's own fields (transforms, qualities, entries, correctors)."""

    def flags(self, fl: object, f: str) -> list[str]:
        if not isinstance(fl, list) or not all(isinstance(x, str) for x in fl):
            raise self.fail(f, "must be a list of strings")
        return list(fl)

    def tf(self, x: object, f: str) -> Array:
        t, rv = self.tf6(x, f)
        return se3.from_rotvec(np.radians(rv), t)

    def tf6(self, x: object, f: str) -> tuple[Array, Array]:
        d = self.obj(x, f)
        t = self.vec(self.key(d, "t_mm", f), 3, f"{f}.t_mm", POSITION_LIMIT_MM)
        rv = self.vec(self.key(d, "rotvec_deg", f), 3, f"{f}.rotvec_deg", ROTVEC_LIMIT_DEG)
        if np.linalg.norm(rv) > ROTVEC_LIMIT_DEG:
            raise self.fail(f"{f}.rotvec_deg", f"has norm {np.linalg.norm(rv):.6g} deg, above 180 deg")
        return t, rv

    def quality(self, x: object, f: str) -> QualityDoc:
        q = self.obj(x, f)
        for k in ("rot_rms_deg", "pos_rms_mm"):
            self.num(self.key(q, k, f), f"{f}.{k}", POSITION_LIMIT_MM, lo=0.0)
        self.int(self.key(q, "n_poses", f), f"{f}.n_poses", lo=0)
        self.flags(self.key(q, "flags", f), f"{f}.flags")
        return cast(QualityDoc, q)

    def entries(self, raw: list[object], n: int) -> tuple[dict[str, Array], list[list[str]]]:
        """Inline entries → the arrays of the binary form (degrees, mm), type-checked one by one."""
        K = len(raw)
        a = {k: np.zeros((K, n) if s == "q" else (K, s) if isinstance(s, int) and s else K,
                         dtype=np.int64 if s == "i" else float) for k, s in _ENTRY_KEYS.items()}
        flags: list[list[str]] = []
        for k, e in enumerate(raw):
            p = f"entries[{k}]"
            e = self.obj(e, p)
            a["target"][k] = self.int(self.key(e, "target", p), f"{p}.target")
            a["q_deg"][k] = self.vec(self.key(e, "q_deg", p), n, f"{p}.q_deg", JOINT_LIMIT_DEG)
            for name in ("target_pose", "X", "Y"):
                t, rv = self.tf6(self.key(e, name, p), f"{p}.{name}")
                a[name][k] = np.concatenate([t, rv])
            dom = self.obj(self.key(e, "domain", p), f"{p}.domain")
            for name in ("q_min_deg", "q_max_deg"):
                a[name][k] = self.vec(self.key(dom, name, f"{p}.domain"), n, f"{p}.domain.{name}",
                                      JOINT_LIMIT_DEG)
            a["radius_mm"][k] = self.num(self.key(dom, "radius_mm", f"{p}.domain"), f"{p}.domain.radius_mm",
                                         POSITION_LIMIT_MM, lo=0.0)
            qa = self.obj(self.key(e, "quality", p), f"{p}.quality")
            s = self.key(qa, "sigma_deg", f"{p}.quality")
            a["sigma_deg"][k] = np.nan if s is None else self.num(s, f"{p}.quality.sigma_deg", 180.0, lo=0.0)
            for name in ("rot_rms_deg", "pos_rms_mm"):
                a[name][k] = self.num(self.key(qa, name, f"{p}.quality"), f"{p}.quality.{name}",
                                      POSITION_LIMIT_MM, lo=0.0)
            a["n_poses"][k] = self.int(self.key(qa, "n_poses", f"{p}.quality"), f"{p}.quality.n_poses", lo=0)
            flags.append(self.flags(self.key(qa, "flags", f"{p}.quality"), f"{p}.quality.flags"))
        return a, flags

    def sparse_flags(self, x: object, K: int) -> list[list[str]]:
        d = self.obj(x, "entries.flags")
        flags: list[list[str]] = [[] for _ in range(K)]
        for k, fl in d.items():
            if not k.isdigit() or int(k) >= K:
                raise self.fail("entries.flags", f"has key {short(k)}, not an entry index below {K}")
            flags[int(k)] = self.flags(fl, f"entries.flags.{k}")
        return flags

    def entry_ranges(self, a: dict[str, Array], n: int, form: str) -> None:
        """Shapes, dtypes and plausible ranges of the entry arrays, vectorized; names the first bad entry."""
        K = len(a["target"])
        if K == 0:
            raise self.fail("entries", "is empty: a table needs at least one entry")
        def where(k: int, f: str) -> str:
            return f"entries[{k}].{f}" if form == "list" else f"arrays {f}[{k}]"
        for name, s in _ENTRY_KEYS.items():
            x = a[name]
            want = (K, n) if s == "q" else (K, s) if isinstance(s, int) and s else (K,)
            kind = "i" if s == "i" else "f"
            if x.shape != want or x.dtype != (np.int64 if kind == "i" else np.float64):
                dt = "int64" if kind == "i" else "float64"
                raise self.fail(f"arrays {name}", f"must be {want} of {dt}, got {x.shape} {x.dtype}")
        checks = [("q_deg", JOINT_LIMIT_DEG), ("q_min_deg", JOINT_LIMIT_DEG), ("q_max_deg", JOINT_LIMIT_DEG),
                  ("radius_mm", POSITION_LIMIT_MM), ("rot_rms_deg", POSITION_LIMIT_MM),
                  ("pos_rms_mm", POSITION_LIMIT_MM)]
        for name, lim in checks:
            x = a[name].reshape(K, -1)
            bad = ~np.isfinite(x).all(1) | (np.abs(x) > lim).any(1)
            if name in ("radius_mm", "rot_rms_deg", "pos_rms_mm"):
                bad |= (x < 0).any(1)
            if bad.any():
                raise self.fail(where(int(np.argmax(bad)), name), _RANGE)
        sig = a["sigma_deg"]
        bad = ~np.isnan(sig) & ((sig < 0) | (sig > 180.0)) | np.isinf(sig)
        if bad.any():
            raise self.fail(where(int(np.argmax(bad)), "sigma_deg"), "is out of the plausible range")
        for name in ("target_pose", "X", "Y"):
            x = a[name]
            bad = (~np.isfinite(x).all(1) | (np.abs(x[:, :3]) > POSITION_LIMIT_MM).any(1)
                   | (np.linalg.norm(np.nan_to_num(x[:, 3:]), axis=1) > ROTVEC_LIMIT_DEG))
            if bad.any():
                raise self.fail(where(int(np.argmax(bad)), name), _RANGE)
        if (a["n_poses"] < 0).any():
            raise self.fail(where(int(np.argmax(a["n_poses"] < 0)), "n_poses"), "is negative")
        bad = (a["q_min_deg"] > a["q_max_deg"]).any(1)
        if bad.any():
            raise self.fail(where(int(np.argmax(bad)), "domain"), "has q_min_deg > q_max_deg")
        ids, first, counts = np.unique(a["target"], return_index=True, return_counts=True)
        if (counts > 1).any():
            t = int(ids[np.argmax(counts > 1)])
            raise self.fail("entries", f"has target {t} more than once")

    def correctors(self, x: object, n: int) -> CorrectorsDoc:
        """The correctors block: names from the registry, the shared error models and region, then each
        registered corrector's own part (calib.correctors: its `validate`)."""
        c = self.obj(x, "correctors")
        for k, choices in (("default", registry.choices()), ("auto", registry.names())):
            if self.key(c, k, "correctors") not in choices:
                raise self.fail(f"correctors.{k}", f"must be one of {', '.join(choices)}, got {short(c[k])}")
        reg = self.obj(self.key(c, "region", "correctors"), "correctors.region")
        self.num(self.key(reg, "nearest_max_deg", "correctors.region"), "correctors.region.nearest_max_deg",
                 JOINT_LIMIT_DEG * n, lo=0.0)
        em = self.obj(self.key(c, "error_models", "correctors"), "correctors.error_models")
        for name, m in em.items():
            p = f"correctors.error_models.{name}"
            if name not in registry.REGISTRY:
                raise self.fail(p, "is not a corrector")
            self.error_model(m, p)
        self.obj(c.get("cross_validation", {}), "correctors.cross_validation")
        fd = self.key(c, "field", "correctors")
        if fd is not None:
            self.obj(fd, "correctors.field")
        parts = self.obj(c.get("parts", {}), "correctors.parts")
        for name in parts:
            if name not in registry.REGISTRY:
                raise self.fail(f"correctors.parts.{name}", "is not a corrector")
            self.obj(parts[name], f"correctors.parts.{name}")
        for corrector in registry.REGISTRY.values():
            corrector.validate(self, c, n)
        return cast("CorrectorsDoc", c)

    def error_model(self, x: object, p: str) -> None:
        m = self.obj(x, p)
        for k in ("a_p_mm2", "b_p_mm2_per_rad", "a_eta_rad2", "b_eta_rad2_per_rad", "c95_p", "c95_eta"):
            self.num(self.key(m, k, p), f"{p}.{k}", 1e12, lo=0.0)
        if not isinstance(self.key(m, "from_variance", p), bool):
            raise self.fail(f"{p}.from_variance", "must be true or false")
        if not isinstance(m.get("from_field", False), bool):
            raise self.fail(f"{p}.from_field", "must be true or false")
        for k in ("cap_p_mm", "cap_eta_rad", "d_max_rad", "c50_p", "c50_eta", "snr_p", "snr_eta"):
            if m.get(k) is not None:
                self.num(m[k], f"{p}.{k}", 1e12, lo=0.0)
        if m.get("by_distance") is not None:  # the factors by distance (calib.correctors.error_model)
            bd, f = self.obj(m["by_distance"], f"{p}.by_distance"), f"{p}.by_distance"
            d = self.key(bd, "d_rad", f)
            n = len(d) if isinstance(d, list) and d else 0
            if not n:
                raise self.fail(f"{f}.d_rad", "must be a non-empty list of numbers")
            for k in ("d_rad", "c50_p", "c95_p", "c50_eta", "c95_eta"):
                if (self.vec(self.key(bd, k, f), n, f"{f}.{k}", 1e12) < 0).any():
                    raise self.fail(f"{f}.{k}", "must not be negative")

    def inline_arrays(self, x: object, n: int, P: int = 0) -> dict[str, Array]:
        d = self.obj(x, "inline_arrays")
        out: dict[str, Array] = {}
        keys = _FIELD_KEYS | (_TREND_KEYS if P else {})
        for k, s in keys.items():
            rows = self.key(d, k, "inline_arrays")
            if s == "p":
                out[k] = self.vec(rows, P, f"inline_arrays.{k}")
                continue
            m = n if s == "q" else P if s == "pp" else int(s)
            if not isinstance(rows, list):
                raise self.fail(f"inline_arrays.{k}", "must be a list of rows")
            out[k] = np.array([self.vec(r, m, f"inline_arrays.{k}[{i}]") for i, r in enumerate(rows)]
                              ).reshape(len(rows), m)
        self.field_ranges(out, n, P)
        return out

    def field_ranges(self, a: dict[str, Array], n: int, P: int = 0) -> None:
        J = len(a["field_q_deg"])
        if P:
            self.trend_ranges(a, J, P)
        for k, s in _FIELD_KEYS.items():
            want = (J, n if s == "q" else s)
            if a[k].shape != want or a[k].dtype != np.float64:
                raise self.fail(f"arrays {k}", f"must be {want} of float64, got {a[k].shape} {a[k].dtype}")
            lim = {"field_q_deg": JOINT_LIMIT_DEG, "field_t_mm": POSITION_LIMIT_MM,
                   "field_rotvec_deg": ROTVEC_LIMIT_DEG}[k]
            bad = ~np.isfinite(a[k]).all(1) | (np.abs(a[k]) > lim).any(1)
            if bad.any():
                raise self.fail(f"arrays {k}[{int(np.argmax(bad))}]", _RANGE)
        if J < 4:
            raise self.fail("arrays field_q_deg", f"holds {J} poses; a residual field needs at least 4")

    def trend_ranges(self, a: dict[str, Array], J: int, P: int) -> None:
        """The arm trend's arrays: the GP residuals (J, 3) like the field's, coefficients (P,) and a
        symmetric covariance (P, P), finite."""
        for k, s in _TREND_KEYS.items():
            want = (P,) if s == "p" else (P, P) if s == "pp" else (J, int(s))
            if a[k].shape != want or a[k].dtype != np.float64:
                raise self.fail(f"arrays {k}", f"must be {want} of float64, got {a[k].shape} {a[k].dtype}")
            lim = {"field_gp_t_mm": POSITION_LIMIT_MM, "field_gp_rotvec_deg": ROTVEC_LIMIT_DEG}.get(
                k, TREND_VALUE_LIMIT)
            if not np.isfinite(a[k]).all() or (np.abs(a[k]) > lim).any():
                raise self.fail(f"arrays {k}", _RANGE)
        cov = a["field_trend_cov"]
        if not np.allclose(cov, cov.T, rtol=1e-9, atol=0.0):
            raise self.fail("arrays field_trend_cov", "must be symmetric")


def save(table: CalibrationTable, path: str | Path, *, binary: bool | None = None) -> Path:
    """Write the table atomically. Binary (None: when it has >= BINARY_MIN_ROWS entries or field poses):
    the arrays go to a companion '<stem>.npz' next to it, written first, named and checksummed in the JSON."""
    path = Path(path)
    rows = max(len(table), len(table.arrays.get("field_q_deg", ())))
    if binary is None:
        binary = rows >= BINARY_MIN_ROWS
    if not binary:
        write_atomic(path, json.dumps(table.to_json(), indent=1, allow_nan=False) + "\n")
        return path
    npz = path.with_suffix(".npz")
    if npz == path:
        raise InputError(f"{path}: a binary table needs a .json name (its arrays go to a .npz beside it)")
    doc, arrays = table.to_binary(npz.name)
    buf = io.BytesIO()
    np.savez(buf, allow_pickle=False, **arrays)
    data = buf.getvalue()
    doc["arrays"] = {"file": npz.name, "sha256": hashlib.sha256(data).hexdigest()}
    write_atomic(npz, data)
    write_atomic(path, json.dumps(doc, indent=1, allow_nan=False) + "\n")
    return path


def load(path: str | Path) -> CalibrationTable:
    """Read and validate a table file (and its binary companion); every problem is a one-line ValueError
    naming file and field."""
    path = Path(path)
    d = read_json(path, "calibration table")
    arrays = _load_arrays(path, d) if isinstance(d, dict) and "arrays" in d else None
    return CalibrationTable.from_json(d, str(path), arrays)


def _load_arrays(path: Path, d: JSONObj) -> dict[str, Array]:
    """The companion's arrays, after checking its name (a plain file beside the table) and sha256."""
    v = _Validator(str(path))
    a = v.obj(d["arrays"], "arrays")
    name = v.str(v.key(a, "file", "arrays"), "arrays.file")
    sha = v.str(v.key(a, "sha256", "arrays"), "arrays.sha256")
    if Path(name).name != name or not name.endswith(".npz"):
        raise v.fail("arrays.file", f"must be a .npz file name beside the table, got {short(name)}")
    npz = path.parent / name
    if not npz.is_file():
        raise v.fail("arrays.file", f"names {name}, which is missing")
    data = npz.read_bytes()
    if hashlib.sha256(data).hexdigest() != sha:
        raise v.fail("arrays.sha256", f"does not match {name} (the file was changed or belongs to another "
                     "table)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError) as exc:
        why = str(exc).splitlines()[0][:80] if str(exc) else type(exc).__name__
        raise v.fail("arrays.file", f"{name} is not a readable .npz: {why}") from None
    missing = [k for k in _ENTRY_KEYS if k not in out]
    if missing:
        raise v.fail("arrays.file", f"{name} lacks {', '.join(missing)}")
    return out
