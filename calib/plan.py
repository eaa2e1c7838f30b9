"""A measurement campaign's plan: the poses to visit, in joint space, and the order to visit them in.

A plan is data, not code (Bluesky's lesson): `collector.campaign` interprets it against a robot and a
tracker, a dry run adds up its motion model, and the checks run on it before any motion. Fiducials are
joint offsets around each target (the paper's lesson, Sect. 6: fiducials commanded in Cartesian space
landed in other arm configurations), so every fiducial shares its target's configuration.

The plan file (`plan.json` in a session folder), schema "localcal.plan", schema_version 1, degrees and
mm, human-readable JSON::

    schema, schema_version  "localcal.plan", 1
    robot        {"name", "urdf_sha256", "flange", "joint_names": [n]}   (as in a calibration table)
    pattern      {"name": "paper" | "ur6" | file name, "offsets_deg": [[n] x F]}
    order        "target" | "holder"
    motion       {"speed_deg_s", "accel_deg_s2", "settle_s"}
    samples      tracker samples averaged per SMR measurement
    envelope     {"q_min_deg": [n], "q_max_deg": [n]}: no motion may leave this box
    targets      [{"target": id, "q_deg": [n]}]
    poses        [{"pose": p, "target": id, "fiducial": f, "q_deg": [n]}]   fiducial 0 = the target
    visits       [{"pose": p, "holders": [h, ...]}]  in execution order; holders 1..3 measured there
                 (a 6DoF probe plan: holders [], one probe measurement per visit)
    probe        optional {"kind": "6dof", "tool_mm": [x, y, z mm, rx, ry, rz rotation vector deg]}: a
                 6DoF probe (T-Mac style) measured once per pose, its frame the end-effector frame, the
                 optional tool offset (probe frame -> end-effector frame) applied on export; absent = SMRs
    drift        optional drift checks: {"every": "N-targets" | "M-min", "q_deg": [n] reference pose, or
                 "nest_mm": [x, y, z] a fixed nest SMR (tracker frame; the robot does not move for it),
                 "before_visits": [v, ...] (reference visit k is done before visit v; V = at the end;
                 every:M-min: the estimate's places, the run goes by its clock), "tol_rms_mm",
                 "tol_max_mm"}: the reference pose (or nest) measured again, compared with its first
    checks       {name: {"ok": bool, "poses": [p...], "detail": text}} results of the pre-motion checks
    check_setup  what the checks ran with, so they can be re-run from the file alone (optional; written
                 by `localcal plan`): {"tracker": {position_mm, acceptance_half_angle_deg, min_range_mm,
                 max_range_mm, link_radius_mm, los_clearance_mm} | null, "holders_mm", "smr_facing",
                 "link_radius_mm", "min_dexterity", "path_step_deg", "envelope_margin_deg",
                 "start_deg" | null, "planes": [{name, point_mm, normal, clearance_mm, mounting}]}
    estimate     {"duration_s", "travel_deg", "travel_unordered_deg", "smr_moves"} (informative)
    extra        free-form provenance (cell file, tracker pose, seed, software version, created_utc)

A pose is complete when all three holders have been measured at it; `visits` with order "target" visit
each pose once with holders [1, 2, 3]; with order "holder" (one hand-moved SMR) each target's poses
are visited three times, holder 1 at all of them, then 2, then 3.

Building (build_plan): poses are numbered in execution order (targets in the optimised order, each
target first, then its fiducials); fiducial f >= 1 is row f-1 of the pattern. Order "holder" walks a
target's poses forward for holder 1, backward for holder 2 and forward for holder 3, so a holder change
costs no motion. Targets are ordered by nearest neighbour + 2-opt on the max-abs joint distance from the
last pose of one target's group to the first pose of the next: a synchronized joint move takes as long
as its largest joint change needs (the trapezoid of drivers/sim/cell.py), so that is the cost that
governs time; `travel` sums the same distance over every move of the plan.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from calib import se3
from calib.errors import DataError, InputError
from calib.fileio import DocChecker, read_json, write_atomic
from calib.kinematics import RobotModel
from calib.motion import trapezoid_time_s
from calib.se3 import Array
from calib.table import robot_info, software_version

PLAN_FILE = "plan.json"  # a session folder's plan
PLAN_SCHEMA = "localcal.plan"
PLAN_SCHEMA_VERSION = 1
HOLDERS = (1, 2, 3)


class VisitOrder(StrEnum):
    """target: each pose once, its three holders there (three SMRs); holder: one hand-moved SMR, each
    target's poses visited once per holder."""

    TARGET = "target"
    HOLDER = "holder"


ORDERS = tuple(VisitOrder)
PAPER_DELTAS_DEG = (2.0, -2.0, 2.0, 3.0, 3.0, 4.0)  # Sect. 4.1: [2, -2, ±2, ±3, ±3, ±4]
PATTERNS = ("paper", "ur6")  # built-in fiducial patterns; anything else is a pattern file
DEFAULT_SAMPLE_RATE_HZ = 200.0  # a 115200-baud tracker link (bench/bench_link.py)
DEFAULT_SMR_MOVE_S = 20.0  # operator time to move one hand-held SMR to the next holder


def fiducial_offsets(
    n_joints: int,
    n_fiducials: int = 16,
    deltas_deg: ArrayLike | None = None,
    fixed_joints: Sequence[int] = (),
    n_fixed_sign: int = 2,
) -> Array:
    """Joint offsets (F, n) in radians of the fiducials around a target.

    The paper moves the six free joints by [2, -2, ±2, ±3, ±3, ±4] deg (the first two with fixed signs),
    giving 2^4 = 16 fiducials. For m free joints the magnitudes are the paper's, extended with 4 deg; the
    first n_fixed_sign keep their sign, the others take every sign combination (the first n_fiducials).
    """
    free = [i for i in range(n_joints) if i not in set(fixed_joints)]
    m = len(free)
    if deltas_deg is None:
        deltas_deg = (PAPER_DELTAS_DEG + (4.0,) * m)[:m]
    d = np.asarray(deltas_deg, dtype=float)
    if d.shape != (m,):
        raise InputError(f"deltas_deg needs {m} values (free joints {free}), got {d.shape[0]}")
    n_var = m - n_fixed_sign
    combos = np.array(list(itertools.product((1.0, -1.0), repeat=n_var))).reshape(-1, n_var)
    if n_fiducials > len(combos):
        raise InputError(f"{n_fiducials} fiducials asked but only {len(combos)} sign patterns exist")
    signs = np.concatenate([np.ones((n_fiducials, n_fixed_sign)), combos[:n_fiducials]], axis=1)
    out = np.zeros((n_fiducials, n_joints))
    out[:, free] = np.radians(signs * d)
    return out


def joint_plan(targets_rad: ArrayLike, offsets_rad: ArrayLike) -> tuple[Array, np.ndarray, np.ndarray]:
    """Joints (K*(F+1), n), target ids and fiducial numbers: each target, then its F offset fiducials.

    Fiducial 0 is the target itself; targets are numbered 0..K-1 in the given order."""
    targets = np.asarray(targets_rad, dtype=float)
    K, n = targets.shape
    offs = np.concatenate([np.zeros((1, n)), np.asarray(offsets_rad, dtype=float)])
    q = (targets[:, None, :] + offs[None]).reshape(-1, n)
    return q, np.repeat(np.arange(K), len(offs)), np.tile(np.arange(len(offs)), K)


def sample_targets(
    model: RobotModel,
    tracker_mm: ArrayLike,
    holders_flange_mm: Array,
    n: int,
    rng: np.random.Generator,
    *,
    margin_rad: float = 0.0,
    fixed_joints: Sequence[int] = (),
    max_view_deg: float = 60.0,
    min_dexterity: float = 0.03,
) -> Array:
    """Random joint targets (n, n_joints) for a tracker at tracker_mm (robot base): inside limits by
    margin, plate above the floor, in reach, facing the tracker (plate normal within max_view_deg of
    the line of sight), and away from singularities (smallest singular value of the reach-scaled
    Jacobian / reach > min_dexterity), where IK seeded at the target would wander off to another branch."""
    lo = np.maximum(model.lower_rad + margin_rad, -np.pi)
    hi = np.minimum(model.upper_rad - margin_rad, np.pi)
    if np.any(lo >= hi):
        raise InputError("joint limits too narrow for the fiducial pattern")
    reach = np.linalg.norm(model.placements[:, :3, 3], axis=-1).sum()
    tracker = np.asarray(tracker_mm, dtype=float)
    out: list[Array] = []
    batch = max(2000, 4 * n)
    for _ in range(100):  # rejection sampling in batches, sized by the acceptance seen so far
        q = rng.uniform(lo, hi, (batch, model.n_joints))
        q[:, list(fixed_joints)] = 0.0
        T = model.fk(q)
        centre = se3.apply(T, holders_flange_mm.mean(axis=0))
        normal = T[:, :3, 2]
        sight = unit(tracker - centre)
        r = np.linalg.norm(centre[:, :2], axis=-1)
        ok = (
            (np.einsum("ij,ij->i", normal, sight) > np.cos(np.radians(max_view_deg)))
            & (centre[:, 2] > 100.0)
            & (r > 0.3 * reach)
            & (np.linalg.norm(centre, axis=-1) < 0.85 * reach)
            & (centre[:, 0] > 0.0)  # the half-space on the tracker's side
        )
        ok[ok] = _dexterity(model, q[ok], reach) > min_dexterity
        out.extend(q[ok])
        if len(out) >= n:
            return np.array(out[:n])
        rate = max(ok.mean(), 1e-3)
        batch = int(min(max(2000, 1.3 * (n - len(out)) / rate), 200_000))
    raise DataError(f"could not find {n} reachable, tracker-visible targets for {model.name}")


def _dexterity(model: RobotModel, q: Array, reach_mm: float) -> Array:
    """Smallest singular value of the Jacobian with rotation rows scaled by the reach, over the reach."""
    _, J = model.jacobian(q)
    J[..., 3:, :] *= reach_mm
    return se3.floats(np.linalg.svd(J, compute_uv=False)[..., -1] / reach_mm)


def unit(v: Array) -> Array:
    """Unit vectors along the last axis."""
    return se3.floats(v / np.linalg.norm(v, axis=-1, keepdims=True))


@dataclass
class Plan:
    """A campaign plan in memory (radians; the file is in degrees). See the module docstring."""

    robot: dict[str, Any]  # calib.table.robot_info: name, urdf_sha256, flange, joint_names
    pattern: str
    offsets_rad: Array  # (F, n)
    order: VisitOrder
    speed_rad_s: float
    accel_rad_s2: float
    settle_s: float
    samples: int
    envelope_lo_rad: Array  # (n,)
    envelope_hi_rad: Array  # (n,)
    target_id: np.ndarray  # (K,)
    target_q_rad: Array  # (K, n)
    q_rad: Array  # (P, n) pose p's joints
    target: np.ndarray  # (P,)
    fiducial: np.ndarray  # (P,)
    visit_pose: np.ndarray  # (V,) pose index of each visit, in execution order
    visit_holders: list[tuple[int, ...]]  # (V,) holders measured at each visit
    checks: dict[str, Any] = field(default_factory=dict)
    estimate: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    check_setup: dict[str, Any] = field(default_factory=dict)
    probe: dict[str, Any] = field(default_factory=dict)  # {} = three SMRs; {"kind": "6dof", "tool_mm": [6]}
    drift: dict[str, Any] = field(default_factory=dict)  # {} = no drift checks (see the module docstring)

    @property
    def sixdof(self) -> bool:
        """A 6DoF probe plan: one pose measurement per visit, no holders."""
        return self.probe.get("kind") == "6dof"

    @property
    def drift_minutes(self) -> int | None:
        """M of drift checks every:M-min (by the run clock), None for every:N-targets or none."""
        if not self.drift:
            return None
        count, unit = parse_drift_every(f"every:{self.drift['every']}")
        return count if unit == "min" else None

    @property
    def n_poses(self) -> int:
        return len(self.q_rad)

    @property
    def n_joints(self) -> int:
        return int(self.q_rad.shape[1])

    def to_json(self) -> dict[str, Any]:
        deg = np.degrees
        return {
            "schema": PLAN_SCHEMA, "schema_version": PLAN_SCHEMA_VERSION,
            "robot": self.robot,
            "pattern": {"name": self.pattern, "offsets_deg": deg(self.offsets_rad).tolist()},
            "order": self.order,
            "motion": {"speed_deg_s": float(deg(self.speed_rad_s)),
                       "accel_deg_s2": float(deg(self.accel_rad_s2)), "settle_s": float(self.settle_s)},
            "samples": int(self.samples),
            "envelope": {"q_min_deg": deg(self.envelope_lo_rad).tolist(),
                         "q_max_deg": deg(self.envelope_hi_rad).tolist()},
            "targets": [{"target": int(t), "q_deg": deg(q).tolist()}
                        for t, q in zip(self.target_id, self.target_q_rad, strict=True)],
            "poses": [{"pose": p, "target": int(t), "fiducial": int(f), "q_deg": deg(q).tolist()}
                      for p, (t, f, q) in enumerate(
                          zip(self.target, self.fiducial, self.q_rad, strict=True))],
            "visits": [{"pose": int(p), "holders": list(h)}
                       for p, h in zip(self.visit_pose, self.visit_holders, strict=True)],
            "checks": self.checks, **({"check_setup": self.check_setup} if self.check_setup else {}),
            "estimate": self.estimate, "extra": self.extra,
            **({"probe": self.probe} if self.probe else {}), **({"drift": self.drift} if self.drift else {}),
        }

    @classmethod
    def from_json(cls, d: object, where: str = "plan") -> Plan:
        """Validate a plan document; every problem is one ValueError line naming the file and field."""
        v = _Check(where)
        d = v.obj(d, "top level")
        if d.get("schema") != PLAN_SCHEMA:
            raise InputError(
                f"{where}: not a localcal plan (schema {d.get('schema')!r}, expected {PLAN_SCHEMA!r})")
        if type(d.get("schema_version")) is not int or d["schema_version"] != PLAN_SCHEMA_VERSION:
            raise InputError(f"{where}: unsupported schema_version {d.get('schema_version')!r} "
                             f"(this software reads {PLAN_SCHEMA_VERSION})")
        robot = v.obj(v.key(d, "robot"), "robot")
        names = v.key(robot, "joint_names", "robot")
        if not isinstance(names, list) or not names or not all(isinstance(x, str) for x in names):
            raise InputError(f"{where}: robot.joint_names must be a non-empty list of strings")
        for k in ("name", "urdf_sha256", "flange"):
            v.str(v.key(robot, k, "robot"), f"robot.{k}")
        n = len(names)
        pat = v.obj(v.key(d, "pattern"), "pattern")
        offs = v.mat(v.key(pat, "offsets_deg", "pattern"), n, "pattern.offsets_deg")
        order = v.str(v.key(d, "order"), "order")
        if order not in ORDERS:
            raise InputError(f"{where}: order must be one of {', '.join(ORDERS)}, got {order!r}")
        mo = v.obj(v.key(d, "motion"), "motion")
        speed = v.pos(v.key(mo, "speed_deg_s", "motion"), "motion.speed_deg_s")
        accel = v.pos(v.key(mo, "accel_deg_s2", "motion"), "motion.accel_deg_s2")
        settle = v.num(v.key(mo, "settle_s", "motion"), "motion.settle_s")
        samples = v.int(v.key(d, "samples"), "samples")
        if not 1 <= samples <= 100_000 or settle < 0:
            raise InputError(f"{where}: samples must be 1..100000 and motion.settle_s >= 0")
        env = v.obj(v.key(d, "envelope"), "envelope")
        lo = v.vec(v.key(env, "q_min_deg", "envelope"), n, "envelope.q_min_deg")
        hi = v.vec(v.key(env, "q_max_deg", "envelope"), n, "envelope.q_max_deg")
        if np.any(lo > hi):
            raise InputError(f"{where}: envelope has q_min_deg > q_max_deg")
        targets = v.list(v.key(d, "targets"), "targets")
        tid = np.array([v.int(v.key(v.obj(t, f"targets[{i}]"), "target", f"targets[{i}]"),
                              f"targets[{i}].target") for i, t in enumerate(targets)], dtype=int)
        tq = np.array([v.vec(v.key(v.obj(t, f"targets[{i}]"), "q_deg", f"targets[{i}]"), n,
                             f"targets[{i}].q_deg") for i, t in enumerate(targets)]).reshape(-1, n)
        poses = v.list(v.key(d, "poses"), "poses")
        if not poses:
            raise InputError(f"{where}: poses is empty")
        P = len(poses)
        tgt, fid, q = np.zeros(P, dtype=int), np.zeros(P, dtype=int), np.zeros((P, n))
        for p, e in enumerate(poses):
            w = f"poses[{p}]"
            e = v.obj(e, w)
            if v.int(v.key(e, "pose", w), f"{w}.pose") != p:
                raise InputError(f"{where}: {w}.pose must be {p} (poses are numbered in order)")
            tgt[p] = v.int(v.key(e, "target", w), f"{w}.target")
            fid[p] = v.int(v.key(e, "fiducial", w), f"{w}.fiducial")
            q[p] = v.vec(v.key(e, "q_deg", w), n, f"{w}.q_deg")
        probe = _probe(v.obj(d.get("probe", {}), "probe"), where)
        visits = v.list(v.key(d, "visits"), "visits")
        vp, vh = np.zeros(len(visits), dtype=int), list[tuple[int, ...]]()
        for i, e in enumerate(visits):
            w = f"visits[{i}]"
            e = v.obj(e, w)
            vp[i] = v.int(v.key(e, "pose", w), f"{w}.pose")
            hs = v.list(v.key(e, "holders", w), f"{w}.holders")
            if probe:
                if hs:
                    raise InputError(f"{where}: {w}.holders must be [] in a 6DoF probe plan")
            elif not hs or any(type(h) is not int or h not in HOLDERS for h in hs) or len(set(hs)) != len(hs):
                raise InputError(f"{where}: {w}.holders must be distinct holders among 1, 2, 3")
            vh.append(tuple(h for h in hs if isinstance(h, int)))  # all are: checked just above
        drift = _drift(v, v.obj(d.get("drift", {}), "drift"), n, len(visits), where)
        if np.any((vp < 0) | (vp >= len(poses))):
            raise InputError(f"{where}: a visit names a pose that does not exist")
        return cls(
            robot=robot, pattern=v.str(v.key(pat, "name", "pattern"), "pattern.name"),
            offsets_rad=np.radians(offs), order=VisitOrder(order), speed_rad_s=float(np.radians(speed)),
            accel_rad_s2=float(np.radians(accel)), settle_s=settle, samples=samples,
            envelope_lo_rad=np.radians(lo), envelope_hi_rad=np.radians(hi), target_id=tid,
            target_q_rad=np.radians(tq), q_rad=np.radians(q), target=tgt, fiducial=fid, visit_pose=vp,
            visit_holders=vh, checks=v.obj(d.get("checks", {}), "checks"),
            estimate=v.obj(d.get("estimate", {}), "estimate"), extra=v.obj(d.get("extra", {}), "extra"),
            check_setup=v.obj(d.get("check_setup", {}), "check_setup"), probe=probe, drift=drift,
        )


def _probe(d: dict[str, object], where: str) -> dict[str, Any]:
    """The plan's probe entry, checked: {} or {"kind": "6dof", "tool_mm": [6 finite numbers]?}."""
    if not d:
        return {}
    if d.get("kind") != "6dof":
        raise InputError(f"{where}: probe.kind must be \"6dof\", got {d.get('kind')!r}")
    tool = d.get("tool_mm")
    if tool is not None:
        t = np.asarray(tool, dtype=float) if isinstance(tool, list) and all(
            isinstance(x, int | float) and not isinstance(x, bool) for x in tool) else np.zeros(0)
        if t.shape != (6,) or not np.all(np.isfinite(t)):
            raise InputError(f"{where}: probe.tool_mm must be [x, y, z, rx, ry, rz] (mm, rotvec deg)")
    return dict(d)


def _drift(v: DocChecker, d: dict[str, object], n: int, n_visits: int, where: str) -> dict[str, Any]:
    """The plan's drift entry, checked (see the module docstring); {} when absent."""
    if not d:
        return {}
    if "nest_mm" in d:
        v.vec(d["nest_mm"], 3, "drift.nest_mm")
        if "q_deg" in d:
            raise InputError(f"{where}: drift has both nest_mm and q_deg: one reference, not two")
    else:
        v.vec(v.key(d, "q_deg", "drift"), n, "drift.q_deg")
    every = v.str(v.key(d, "every", "drift"), "drift.every")
    try:
        parse_drift_every(f"every:{every}")
    except InputError:
        raise v.fail("drift.every", "must be N-targets or M-min (N, M >= 1)") from None
    before = v.list(v.key(d, "before_visits", "drift"), "drift.before_visits")
    visits = [b for b in before if type(b) is int]  # bool is an int subclass: refused, as before
    if not before or len(visits) != len(before) or any(not 0 <= b <= n_visits for b in visits) \
            or visits != sorted(visits):
        raise InputError(f"{where}: drift.before_visits must be visit numbers 0..{n_visits}, ascending")
    for k in ("tol_rms_mm", "tol_max_mm"):
        if v.num(v.key(d, k, "drift"), f"drift.{k}") <= 0:
            raise InputError(f"{where}: drift.{k} must be > 0")
    return dict(d)


def save_plan(plan: Plan, path: str | Path) -> Path:
    """Write the plan file atomically: JSON laid out for people (one pose, visit or offset per line,
    degrees to 1e-9), which any JSON reader reads."""
    path = Path(path)
    write_atomic(path, dumps_readable(plan.to_json()) + "\n")
    return path


def dumps_readable(obj: object, indent: int = 0) -> str:
    """JSON with small objects and lists of numbers on one line, everything else indented."""
    flat = _flat(obj)
    text = json.dumps(flat, allow_nan=False)
    pad, inner = " " * indent, " " * (indent + 1)
    if not isinstance(obj, (dict, list)) or len(text) + indent <= 110 or _is_row(obj):
        return text
    if isinstance(obj, dict):
        items = [f"{inner}{json.dumps(str(k))}: {dumps_readable(v, indent + 1)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    return "[\n" + ",\n".join(inner + dumps_readable(v, indent + 1) for v in obj) + "\n" + pad + "]"


def _is_row(obj: object) -> bool:
    """A list of numbers or an object whose values are numbers, strings or lists of them: one line."""
    scalar = (int, float, str, bool, type(None))
    if isinstance(obj, list):
        return all(isinstance(v, scalar) for v in obj)
    return isinstance(obj, dict) and all(
        isinstance(v, scalar) or (isinstance(v, list) and all(isinstance(x, scalar) for x in v))
        for v in obj.values())


def _flat(obj: object) -> object:
    """Floats rounded to 9 decimals (3.0000000000000004 deg is 3 deg), recursively."""
    if isinstance(obj, float):
        return round(obj, 9)
    if isinstance(obj, dict):
        return {k: _flat(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_flat(v) for v in obj]
    return obj


def load_plan(path: str | Path) -> Plan:
    """Read and validate a plan file: a corrupt or foreign file is one ValueError line."""
    return Plan.from_json(read_json(path, "plan file"), str(path))


# ---- patterns -------------------------------------------------------------------------------------
def pattern_offsets(name: str, n_joints: int) -> Array:
    """A built-in pattern's joint offsets (16, n) in radians: 'paper' (Sect. 4.1: the KUKA LWR's six
    free joints, joint 3 held) or 'ur6' (the same magnitudes on six joints)."""
    if name == "paper":
        if n_joints != 7:
            raise InputError(f"pattern 'paper' is for a 7-joint arm with joint 3 held; this robot has "
                             f"{n_joints} joints (use 'ur6' for six joints, or a pattern file)")
        return fiducial_offsets(7, 16, fixed_joints=(2,))
    if name == "ur6":
        if n_joints != 6:
            raise InputError(f"pattern 'ur6' is for six joints; this robot has {n_joints} "
                             "(use 'paper' for a 7-joint arm, or a pattern file)")
        return fiducial_offsets(6, 16)
    raise InputError(f"unknown pattern {name!r}: use {', '.join(PATTERNS)} or a pattern file")


def default_pattern(n_joints: int) -> str:
    """'paper' for a 7-joint arm, 'ur6' otherwise."""
    return "paper" if n_joints == 7 else "ur6"


# ---- ordering -------------------------------------------------------------------------------------
def max_abs_distance(qa: ArrayLike, qb: ArrayLike) -> Array:
    """Largest absolute joint change (radians), broadcast: what a synchronized joint move's time follows."""
    return se3.floats(np.abs(np.asarray(qa, dtype=float) - np.asarray(qb, dtype=float)).max(axis=-1))


def order_path(cost: ArrayLike, start_cost: ArrayLike | None = None, max_rounds: int = 10_000) -> np.ndarray:
    """An open path through K nodes, short in cost[a, b] (a to b, need not be symmetric): nearest
    neighbour, then best-improvement 2-opt; from the identity order too, keeping the better, so the
    result is never longer than the given order. start_cost (K,) is the cost from a fixed start (the
    robot's current joints) to each node; None fixes node 0 as the first."""
    C = np.asarray(cost, dtype=float)
    K = len(C)
    if K <= 1:
        return np.arange(K)
    big = 1e6 * (1.0 + np.abs(C).max())
    # node 0: the start; node K+1: a sentinel end (zero cost to it), so an open path is a closed formula
    D = np.zeros((K + 2, K + 2))
    D[1:K + 1, 1:K + 1] = C
    if start_cost is None:
        D[0, 1:K + 1] = big
        D[0, 1] = 0.0
    else:
        D[0, 1:K + 1] = np.asarray(start_cost, dtype=float)
    tours = [_two_opt(D, tour, max_rounds) for tour in (_nearest_neighbour(D, K), np.arange(K + 1))]
    nn, identity = (float(D[t[:-1], t[1:]].sum()) for t in tours)
    best = tours[1] if identity < nn - 1e-12 else tours[0]  # the identity only when strictly shorter
    return best[1:] - 1


def _nearest_neighbour(D: Array, K: int) -> np.ndarray:
    tour = [0]
    free = np.ones(K + 1, dtype=bool)
    free[0] = False
    for _ in range(K):
        row = np.where(free, D[tour[-1], :K + 1], np.inf)
        nxt = int(np.argmin(row))
        tour.append(nxt)
        free[nxt] = False
    return np.array(tour)


def _two_opt(D: Array, tour: np.ndarray, max_rounds: int) -> np.ndarray:
    """Reverse the segment tour[i..j] that shortens the path most, until none does. Asymmetric costs:
    the reversed segment is charged its backward edges (prefix sums make every candidate O(1))."""
    K = len(tour) - 1
    end = len(D) - 1
    i, j = np.triu_indices(K + 1, 1)
    keep = i >= 1
    i, j = i[keep], j[keep]
    for _ in range(max_rounds):
        t = np.append(tour, end)
        fwd = np.concatenate([[0.0], np.cumsum(D[t[:-2], t[1:-1]])])  # fwd[k]: cost of t[0..k]
        bwd = np.concatenate([[0.0], np.cumsum(D[t[1:-1], t[:-2]])])
        delta = (D[t[i - 1], t[j]] + D[t[i], t[j + 1]] - D[t[i - 1], t[i]] - D[t[j], t[j + 1]]
                 + (bwd[j] - bwd[i]) - (fwd[j] - fwd[i]))
        k = int(np.argmin(delta))
        if delta[k] >= -1e-12:
            break
        tour = tour.copy()
        tour[i[k]:j[k] + 1] = tour[i[k]:j[k] + 1][::-1]
    return tour


def group_order(offsets_rad: ArrayLike, optimize: bool = True) -> np.ndarray:
    """Fiducial numbers 0..F in visiting order: the target (0) first, then a short path through the
    offsets (the same for every target, since distances within a group are offset differences)."""
    offs = np.concatenate([np.zeros((1, np.shape(offsets_rad)[1])), np.asarray(offsets_rad, dtype=float)])
    if not optimize or len(offs) <= 2:
        return np.arange(len(offs))
    return order_path(max_abs_distance(offs[:, None], offs[None]))


def target_order(
    targets_rad: ArrayLike, last_offset_rad: ArrayLike, start_rad: ArrayLike | None = None
) -> np.ndarray:
    """Targets in a short visiting order: cost a -> b from the last pose of a's group (a + last offset)
    to b's first (b itself), from start_rad if given, else starting at target 0."""
    t = np.asarray(targets_rad, dtype=float)
    cost = max_abs_distance(t[:, None] + np.asarray(last_offset_rad, dtype=float), t[None])
    start = None if start_rad is None else max_abs_distance(np.asarray(start_rad, dtype=float), t)
    return order_path(cost, start)


def travel_rad(q_rad: ArrayLike, start_rad: ArrayLike | None = None) -> float:
    """Sum of the max-abs joint change over consecutive joint vectors (from start_rad if given)."""
    q = np.asarray(q_rad, dtype=float)
    if start_rad is not None:
        q = np.concatenate([np.asarray(start_rad, dtype=float)[None], q])
    return float(max_abs_distance(q[1:], q[:-1]).sum()) if len(q) > 1 else 0.0


# ---- the motion model and the duration estimate --------------------------------------------------
trapezoid_duration = trapezoid_time_s  # the one motion-time model (calib.motion), under its planner name


def smr_moves(visit_holders: Sequence[Sequence[int]]) -> int:
    """How often one hand-moved SMR is placed: every change of holder along the visits, the first too."""
    seq = [h for hs in visit_holders for h in hs]
    return int(sum(1 for k, h in enumerate(seq) if k == 0 or h != seq[k - 1]))


def estimate(
    q_rad: ArrayLike, visit_pose: ArrayLike, visit_holders: Sequence[Sequence[int]], *, speed_rad_s: float,
    accel_rad_s2: float, settle_s: float, samples: int, sample_rate_hz: float = DEFAULT_SAMPLE_RATE_HZ,
    smr_move_s: float = DEFAULT_SMR_MOVE_S, start_rad: ArrayLike | None = None,
) -> dict[str, Any]:
    """Duration of a plan's visits: each move (trapezoid, governed by the largest joint change) + settle
    after every move, samples / rate per holder measured, smr_move_s per SMR placement (0 when three
    SMRs stay in their holders). Without start_rad the way to the first pose is not counted."""
    q = np.asarray(q_rad, dtype=float)[np.asarray(visit_pose, dtype=int)]
    if start_rad is not None:
        q = np.concatenate([np.asarray(start_rad, dtype=float)[None], q])
    d = max_abs_distance(q[1:], q[:-1]) if len(q) > 1 else np.zeros(0)
    moving = d > 0
    motion = float(trapezoid_duration(d, speed_rad_s, accel_rad_s2).sum())
    settle = float(settle_s * moving.sum())
    n_meas = sum(len(h) or 1 for h in visit_holders)  # a 6DoF visit (no holders) is one measurement
    measure = float(n_meas * samples / sample_rate_hz)
    placements = smr_moves(visit_holders)
    operator = float(placements * smr_move_s)
    return {
        "duration_s": motion + settle + measure + operator, "motion_s": motion, "settle_s": settle,
        "measure_s": measure, "operator_s": operator, "moves": int(moving.sum()), "measurements": n_meas,
        "travel_deg": float(np.degrees(d.sum())), "smr_moves": placements,
        "sample_rate_hz": float(sample_rate_hz), "smr_move_s": float(smr_move_s),
        "from_start": start_rad is not None,
    }


# ---- building a plan ----------------------------------------------------------------------------
def visits_for(order: str, groups: Sequence[np.ndarray]) -> tuple[np.ndarray, list[tuple[int, ...]]]:
    """Visits (pose, holders) of pose groups (pose indices per target, in execution order): order
    'target' measures 1, 2, 3 at each pose; 'holder' walks each group forward, back, forward."""
    if order not in ORDERS:
        raise InputError(f"order must be one of {', '.join(ORDERS)}, got {order!r}")
    vp: list[int] = []
    vh: list[tuple[int, ...]] = []
    for g in groups:
        if order == VisitOrder.TARGET:
            vp.extend(int(p) for p in g)
            vh.extend([HOLDERS] * len(g))
            continue
        for h in HOLDERS:
            walk = g if h % 2 else g[::-1]
            vp.extend(int(p) for p in walk)
            vh.extend([(h,)] * len(g))
    return np.array(vp, dtype=int), vh


def build_plan(
    model: RobotModel,
    targets_rad: ArrayLike,
    target_ids: ArrayLike,
    offsets_rad: ArrayLike,
    order: str = "target",
    *,
    pattern: str = "custom",
    speed_rad_s: float = float(np.radians(20.0)),
    accel_rad_s2: float = float(np.radians(40.0)),
    settle_s: float = 0.3,
    samples: int = 50,
    envelope_margin_rad: float = float(np.radians(2.0)),
    start_rad: ArrayLike | None = None,
    optimize: bool = True,
    sample_rate_hz: float = DEFAULT_SAMPLE_RATE_HZ,
    smr_move_s: float = DEFAULT_SMR_MOVE_S,
    extra: dict[str, Any] | None = None,
    probe: dict[str, Any] | None = None,
) -> Plan:
    """The plan of K targets (K, n) with their fiducials (target + offsets, joint space), ordered to
    shorten joint travel (optimize=False keeps the given order), with its duration estimate.

    The envelope is the box around every pose (and start_rad) plus the margin, clipped to the joint
    limits. Checks are not run here (calib.plan_checks); plan.checks stays empty."""
    targets = np.asarray(targets_rad, dtype=float)
    ids = np.asarray(target_ids, dtype=int).reshape(-1)
    offs = np.asarray(offsets_rad, dtype=float).reshape(-1, targets.shape[-1] if targets.ndim == 2 else 0)
    if targets.ndim != 2 or targets.shape[1] != model.n_joints:
        raise InputError(f"targets must be (K, {model.n_joints}) joint vectors for {model.name}, "
                         f"got shape {targets.shape}")
    if len(targets) == 0 or len(ids) != len(targets):
        raise InputError(f"need at least one target and one id per target ({len(ids)} ids, "
                         f"{len(targets)} targets)")
    if len(np.unique(ids)) != len(ids):
        raise InputError(f"target ids repeat: {sorted({int(i) for i in ids if (ids == i).sum() > 1})}")
    if not np.all(np.isfinite(targets)) or not np.all(np.isfinite(offs)):
        raise InputError("targets and offsets must be finite")
    if not (speed_rad_s > 0 and accel_rad_s2 > 0 and settle_s >= 0 and samples >= 1 and sample_rate_hz > 0
            and smr_move_s >= 0 and envelope_margin_rad >= 0):
        raise InputError("speed, acceleration and sample rate must be > 0; settle, SMR move time and "
                         "envelope margin >= 0; samples >= 1")
    start = None if start_rad is None else np.asarray(start_rad, dtype=float).reshape(model.n_joints)
    fid_order = group_order(offs, optimize)
    all_offs = np.concatenate([np.zeros((1, model.n_joints)), offs])
    t_order = (target_order(targets, all_offs[fid_order[-1]], start) if optimize
               else np.arange(len(targets)))
    F1 = len(all_offs)
    q = (targets[t_order][:, None, :] + all_offs[fid_order][None]).reshape(-1, model.n_joints)
    tgt = np.repeat(ids[t_order], F1)
    fid = np.tile(fid_order, len(targets))
    groups = [np.arange(k * F1, (k + 1) * F1) for k in range(len(targets))]
    vp, vh = visits_for(order, groups)
    if probe:  # a 6DoF probe: each pose once, one measurement, no holders
        vp, vh = np.concatenate(groups).astype(int), [()] * sum(len(g) for g in groups)
    est = estimate(q, vp, vh, speed_rad_s=speed_rad_s, accel_rad_s2=accel_rad_s2, settle_s=settle_s,
                   samples=samples, sample_rate_hz=sample_rate_hz, smr_move_s=smr_move_s, start_rad=start)
    # the same visits with targets and fiducials in the given order: what the ordering saved
    q0 = (targets[:, None, :] + all_offs[None]).reshape(-1, model.n_joints)
    vp0, _ = visits_for(order, groups)
    est["travel_unordered_deg"] = float(np.degrees(travel_rad(q0[vp0], start)))
    est["travel_saved_deg"] = est["travel_unordered_deg"] - est["travel_deg"]
    box = q if start is None else np.concatenate([q, start[None]])
    lo = np.maximum(box.min(axis=0) - envelope_margin_rad, model.lower_rad)
    hi = np.minimum(box.max(axis=0) + envelope_margin_rad, model.upper_rad)
    info = {"software_version": software_version(),
            "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
            "target_order": [int(i) for i in ids[t_order]], "fiducial_order": [int(f) for f in fid_order]}
    if start is not None:
        info["start_deg"] = np.degrees(start).tolist()
    return Plan(
        robot=dict(robot_info(model)), pattern=pattern, offsets_rad=offs, order=VisitOrder(order),
        speed_rad_s=float(speed_rad_s), accel_rad_s2=float(accel_rad_s2), settle_s=float(settle_s),
        samples=int(samples), envelope_lo_rad=lo, envelope_hi_rad=hi, target_id=ids, target_q_rad=targets,
        q_rad=q, target=tgt, fiducial=fid, visit_pose=vp, visit_holders=vh, checks={}, estimate=est,
        extra=info | (extra or {}), probe=dict(probe or {}),
    )


DRIFT_TOL_RMS_MM = 0.050  # the usual metrology-software defaults for a reference re-measure
DRIFT_TOL_MAX_MM = 0.100


def parse_drift_every(text: str) -> tuple[int, str]:
    """'every:N-targets' | 'every:M-min' -> (N or M, "targets" | "min"); one-line ValueError."""
    body = text.removeprefix("every:")
    count, _, unit = body.partition("-")
    if not text.startswith("every:") or unit not in ("targets", "min") or not count.isdigit() \
            or int(count) < 1:
        raise InputError(f"--drift-check {text}: use every:N-targets or every:M-min (N, M >= 1)")
    return int(count), unit


def reference_slots(plan: Plan, count: int, unit: str, sample_rate_hz: float = DEFAULT_SAMPLE_RATE_HZ
                    ) -> list[int]:
    """Before which visits the reference visits go: the first one (the baseline), then after every
    `count` targets (before a new target's first visit) or `count` minutes of the plan's estimated time,
    and one at the end (len(visits))."""
    V = len(plan.visit_pose)
    slots = [0]
    tgt = plan.target[plan.visit_pose]
    if unit == "targets":
        starts = [v for v in range(1, V) if tgt[v] != tgt[v - 1]]
        slots += starts[count - 1::count]
    else:
        q = plan.q_rad[plan.visit_pose]
        d = np.concatenate([[0.0], max_abs_distance(q[1:], q[:-1])])
        measure_s = np.array([(len(h) or 1) * plan.samples / sample_rate_hz for h in plan.visit_holders])
        t = np.cumsum(trapezoid_duration(d, plan.speed_rad_s, plan.accel_rad_s2) + plan.settle_s * (d > 0)
                      + measure_s)  # estimated end of each visit, s
        last = 0.0
        for v in range(1, V):
            if t[v - 1] - last >= 60.0 * count:
                slots.append(v)
                last = t[v - 1]
    if slots[-1] != V:
        slots.append(V)
    return slots


def with_drift_checks(plan: Plan, every: str, q_ref_rad: ArrayLike | None = None,
                      tol_rms_mm: float = DRIFT_TOL_RMS_MM, tol_max_mm: float = DRIFT_TOL_MAX_MM,
                      model: RobotModel | None = None, nest_mm: ArrayLike | None = None) -> Plan:
    """The plan with reference visits (drift checks) of q_ref (default: its first pose), or of a fixed
    nest SMR at nest_mm (tracker frame: no motion, the estimate adds its measurements only); the envelope
    grows to hold q_ref (within the model's limits) and the estimate counts the reference visits."""
    count, unit = parse_drift_every(every)
    if nest_mm is not None:
        return _with_nest_checks(plan, count, unit, np.asarray(nest_mm, dtype=float), tol_rms_mm, tol_max_mm)
    q_ref = plan.q_rad[int(plan.visit_pose[0])] if q_ref_rad is None else np.asarray(q_ref_rad, dtype=float)
    if q_ref.shape != (plan.n_joints,) or not np.all(np.isfinite(q_ref)):
        raise InputError(f"--reference-pose needs {plan.n_joints} finite joint angles")
    if model is not None and np.any((q_ref < model.lower_rad) | (q_ref > model.upper_rad)):
        raise InputError(f"--reference-pose is outside the {model.name} joint limits")
    if not (tol_rms_mm > 0 and tol_max_mm > 0):
        raise InputError("--drift-tol-mm must be > 0")
    slots = reference_slots(plan, count, unit)
    margin = float(np.radians(plan.check_setup.get("envelope_margin_deg", 2.0)))
    lo = np.minimum(plan.envelope_lo_rad, q_ref - margin)
    hi = np.maximum(plan.envelope_hi_rad, q_ref + margin)
    if model is not None:
        lo, hi = np.maximum(lo, model.lower_rad), np.minimum(hi, model.upper_rad)
    est = dict(plan.estimate)
    if plan.estimate:  # the estimate with the reference visits in their places (pose P = the reference)
        q_all = np.concatenate([plan.q_rad, q_ref[None]])
        seq: list[int] = []
        holders: list[tuple[int, ...]] = []
        for v in range(len(plan.visit_pose) + 1):
            seq += [plan.n_poses] * slots.count(v)
            holders += [() if plan.sixdof else HOLDERS] * slots.count(v)
            if v < len(plan.visit_pose):
                seq.append(int(plan.visit_pose[v]))
                holders.append(plan.visit_holders[v])
        start = plan.extra.get("start_deg")
        new = estimate(q_all, seq, holders, speed_rad_s=plan.speed_rad_s, accel_rad_s2=plan.accel_rad_s2,
                       settle_s=plan.settle_s, samples=plan.samples,
                       sample_rate_hz=plan.estimate.get("sample_rate_hz", DEFAULT_SAMPLE_RATE_HZ),
                       smr_move_s=0.0, start_rad=None if start is None else np.radians(start))
        est.update({k: new[k] for k in ("motion_s", "settle_s", "measure_s", "moves", "measurements",
                                         "travel_deg")})
        est["duration_s"] = new["motion_s"] + new["settle_s"] + new["measure_s"] + est.get("operator_s", 0.0)
        est["reference_visits"] = len(slots)
    drift = {"every": f"{count}-{unit}", "q_deg": np.degrees(q_ref).tolist(), "before_visits": slots,
             "tol_rms_mm": float(tol_rms_mm), "tol_max_mm": float(tol_max_mm)}
    return dataclasses.replace(plan, envelope_lo_rad=lo, envelope_hi_rad=hi, estimate=est, drift=drift)


def _with_nest_checks(plan: Plan, count: int, unit: str, nest: Array, tol_rms_mm: float,
                      tol_max_mm: float) -> Plan:
    if nest.shape != (3,) or not np.all(np.isfinite(nest)) or float(np.linalg.norm(nest)) == 0.0:
        raise InputError("--drift-nest needs a nest position x,y,z (mm, tracker frame) away from its origin")
    if plan.sixdof:
        raise InputError("--drift-nest measures an SMR in a nest: a 6DoF probe plan re-measures the probe "
                         "(--reference-pose)")
    if not (tol_rms_mm > 0 and tol_max_mm > 0):
        raise InputError("--drift-tol-mm must be > 0")
    slots = reference_slots(plan, count, unit)
    est = dict(plan.estimate)
    if est:
        rate = est.get("sample_rate_hz", DEFAULT_SAMPLE_RATE_HZ)
        extra_s = len(slots) * plan.samples / rate
        est["measure_s"] = est.get("measure_s", 0.0) + extra_s
        est["duration_s"] = est.get("duration_s", 0.0) + extra_s
        est["measurements"] = est.get("measurements", 0) + len(slots)
        est["reference_visits"] = len(slots)
    drift = {"every": f"{count}-{unit}", "nest_mm": nest.tolist(), "before_visits": slots,
             "tol_rms_mm": float(tol_rms_mm), "tol_max_mm": float(tol_max_mm)}
    return dataclasses.replace(plan, estimate=est, drift=drift)


PLAN_LIMIT = 1e9  # no plan value (degrees, seconds, counts) is anywhere near this


class _Check(DocChecker):
    """DocChecker with the plan's bound on every number, positive values and matrices of joint rows."""

    def num(self, x: object, f: str, limit: float = PLAN_LIMIT, lo: float = -np.inf) -> float:
        return super().num(x, f, limit, lo)

    def vec(self, x: object, n: int, f: str, limit: float = PLAN_LIMIT) -> Array:
        return super().vec(x, n, f, limit)

    def pos(self, x: object, f: str) -> float:
        val = self.num(x, f)
        if val <= 0:
            raise self.fail(f, f"must be > 0, got {x!r}")
        return val

    def mat(self, x: object, n: int, f: str) -> Array:
        rows = self.list(x, f)
        return np.array([self.vec(r, n, f"{f}[{i}]") for i, r in enumerate(rows)]).reshape(-1, n)
