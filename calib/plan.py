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
    checks       {name: {"ok": bool, "poses": [p...], "detail": text}} results of the pre-motion checks
    estimate     {"duration_s", "travel_deg", "travel_unordered_deg", "smr_moves"} (informative)
    extra        free-form provenance (cell file, tracker pose, seed, software version, created_utc)

A pose is complete when all three holders have been measured at it; `visits` with order "target" visit
each pose once with holders [1, 2, 3]; with order "holder" (one hand-moved SMR) each target's poses
are visited three times, holder 1 at all of them, then 2, then 3.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from calib import se3
from calib.fileio import write_atomic
from calib.kinematics import RobotModel
from calib.se3 import Array

PLAN_SCHEMA = "localcal.plan"
PLAN_SCHEMA_VERSION = 1
HOLDERS = (1, 2, 3)
ORDERS = ("target", "holder")
PAPER_DELTAS_DEG = (2.0, -2.0, 2.0, 3.0, 3.0, 4.0)  # Sect. 4.1: [2, -2, ±2, ±3, ±3, ±4]


def fiducial_offsets(
    n_joints: int,
    n_fiducials: int = 16,
    deltas_deg: Sequence[float] | None = None,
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
        raise ValueError(f"deltas_deg needs {m} values (free joints {free}), got {d.shape[0]}")
    n_var = m - n_fixed_sign
    combos = np.array(list(itertools.product((1.0, -1.0), repeat=n_var))).reshape(-1, n_var)
    if n_fiducials > len(combos):
        raise ValueError(f"{n_fiducials} fiducials asked but only {len(combos)} sign patterns exist")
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
        raise ValueError("joint limits too narrow for the fiducial pattern")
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
    raise ValueError(f"could not find {n} reachable, tracker-visible targets for {model.name}")


def _dexterity(model: RobotModel, q: Array, reach_mm: float) -> Array:
    """Smallest singular value of the Jacobian with rotation rows scaled by the reach, over the reach."""
    _, J = model.jacobian(q)
    J[..., 3:, :] *= reach_mm
    return np.linalg.svd(J, compute_uv=False)[..., -1] / reach_mm


def unit(v: Array) -> Array:
    """Unit vectors along the last axis."""
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@dataclass
class Plan:
    """A campaign plan in memory (radians; the file is in degrees). See the module docstring."""

    robot: dict
    pattern: str
    offsets_rad: Array  # (F, n)
    order: str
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
    checks: dict = field(default_factory=dict)
    estimate: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    @property
    def n_poses(self) -> int:
        return len(self.q_rad)

    @property
    def n_joints(self) -> int:
        return self.q_rad.shape[1]

    def to_json(self) -> dict:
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
            "checks": self.checks, "estimate": self.estimate, "extra": self.extra,
        }

    @classmethod
    def from_json(cls, d: object, where: str = "plan") -> Plan:
        """Validate a plan document; every problem is one ValueError line naming the file and field."""
        v = _Check(where)
        d = v.obj(d, "top level")
        if d.get("schema") != PLAN_SCHEMA:
            raise ValueError(
                f"{where}: not a localcal plan (schema {d.get('schema')!r}, expected {PLAN_SCHEMA!r})")
        if type(d.get("schema_version")) is not int or d["schema_version"] != PLAN_SCHEMA_VERSION:
            raise ValueError(f"{where}: unsupported schema_version {d.get('schema_version')!r} "
                             f"(this software reads {PLAN_SCHEMA_VERSION})")
        robot = v.obj(v.key(d, "robot"), "robot")
        names = v.key(robot, "joint_names", "robot")
        if not isinstance(names, list) or not names or not all(isinstance(x, str) for x in names):
            raise ValueError(f"{where}: robot.joint_names must be a non-empty list of strings")
        for k in ("name", "urdf_sha256", "flange"):
            v.str(v.key(robot, k, "robot"), f"robot.{k}")
        n = len(names)
        pat = v.obj(v.key(d, "pattern"), "pattern")
        offs = v.mat(v.key(pat, "offsets_deg", "pattern"), n, "pattern.offsets_deg")
        order = v.str(v.key(d, "order"), "order")
        if order not in ORDERS:
            raise ValueError(f"{where}: order must be one of {', '.join(ORDERS)}, got {order!r}")
        mo = v.obj(v.key(d, "motion"), "motion")
        speed = v.pos(v.key(mo, "speed_deg_s", "motion"), "motion.speed_deg_s")
        accel = v.pos(v.key(mo, "accel_deg_s2", "motion"), "motion.accel_deg_s2")
        settle = v.num(v.key(mo, "settle_s", "motion"), "motion.settle_s")
        samples = v.int(v.key(d, "samples"), "samples")
        if not 1 <= samples <= 100_000 or settle < 0:
            raise ValueError(f"{where}: samples must be 1..100000 and motion.settle_s >= 0")
        env = v.obj(v.key(d, "envelope"), "envelope")
        lo = v.vec(v.key(env, "q_min_deg", "envelope"), n, "envelope.q_min_deg")
        hi = v.vec(v.key(env, "q_max_deg", "envelope"), n, "envelope.q_max_deg")
        if np.any(lo > hi):
            raise ValueError(f"{where}: envelope has q_min_deg > q_max_deg")
        targets = v.list(v.key(d, "targets"), "targets")
        tid = np.array([v.int(v.key(v.obj(t, f"targets[{i}]"), "target", f"targets[{i}]"),
                              f"targets[{i}].target") for i, t in enumerate(targets)], dtype=int)
        tq = np.array([v.vec(v.key(t, "q_deg", f"targets[{i}]"), n, f"targets[{i}].q_deg")
                       for i, t in enumerate(targets)]).reshape(-1, n)
        poses = v.list(v.key(d, "poses"), "poses")
        if not poses:
            raise ValueError(f"{where}: poses is empty")
        P = len(poses)
        tgt, fid, q = np.zeros(P, dtype=int), np.zeros(P, dtype=int), np.zeros((P, n))
        for p, e in enumerate(poses):
            w = f"poses[{p}]"
            e = v.obj(e, w)
            if v.int(v.key(e, "pose", w), f"{w}.pose") != p:
                raise ValueError(f"{where}: {w}.pose must be {p} (poses are numbered in order)")
            tgt[p] = v.int(v.key(e, "target", w), f"{w}.target")
            fid[p] = v.int(v.key(e, "fiducial", w), f"{w}.fiducial")
            q[p] = v.vec(v.key(e, "q_deg", w), n, f"{w}.q_deg")
        visits = v.list(v.key(d, "visits"), "visits")
        vp, vh = np.zeros(len(visits), dtype=int), []
        for i, e in enumerate(visits):
            w = f"visits[{i}]"
            e = v.obj(e, w)
            vp[i] = v.int(v.key(e, "pose", w), f"{w}.pose")
            hs = v.list(v.key(e, "holders", w), f"{w}.holders")
            if not hs or any(type(h) is not int or h not in HOLDERS for h in hs) or len(set(hs)) != len(hs):
                raise ValueError(f"{where}: {w}.holders must be distinct holders among 1, 2, 3")
            vh.append(tuple(hs))
        if np.any((vp < 0) | (vp >= len(poses))):
            raise ValueError(f"{where}: a visit names a pose that does not exist")
        return cls(
            robot=robot, pattern=v.str(v.key(pat, "name", "pattern"), "pattern.name"),
            offsets_rad=np.radians(offs), order=order, speed_rad_s=float(np.radians(speed)),
            accel_rad_s2=float(np.radians(accel)), settle_s=settle, samples=samples,
            envelope_lo_rad=np.radians(lo), envelope_hi_rad=np.radians(hi), target_id=tid,
            target_q_rad=np.radians(tq), q_rad=np.radians(q), target=tgt, fiducial=fid, visit_pose=vp,
            visit_holders=vh, checks=v.obj(d.get("checks", {}), "checks"),
            estimate=v.obj(d.get("estimate", {}), "estimate"), extra=v.obj(d.get("extra", {}), "extra"),
        )


def save_plan(plan: Plan, path: str | Path) -> Path:
    """Write the plan file atomically (indented JSON, one pose per line is not attempted: plain json)."""
    path = Path(path)
    write_atomic(path, json.dumps(plan.to_json(), indent=1, allow_nan=False) + "\n")
    return path


def load_plan(path: str | Path) -> Plan:
    """Read and validate a plan file: a corrupt or foreign file is one ValueError line."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"plan file not found: {path}")
    try:
        d = json.loads(path.read_text())
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text file ({exc.reason})") from exc
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from exc
    except RecursionError:
        raise ValueError(f"{path}: JSON nested too deeply") from None
    return Plan.from_json(d, str(path))


class _Check:
    """Type checks that name the file and the field in one line."""

    def __init__(self, where: str) -> None:
        self.where = where

    def fail(self, f: str, msg: str) -> ValueError:
        return ValueError(f"{self.where}: {f} {msg}")

    def key(self, d: dict, k: str, parent: str = "") -> object:
        if k not in d:
            raise self.fail(f"{parent}.{k}" if parent else k, "is missing")
        return d[k]

    def obj(self, x: object, f: str) -> dict:
        if not isinstance(x, dict):
            raise self.fail(f, f"must be an object, got {type(x).__name__}")
        return x

    def list(self, x: object, f: str) -> list:
        if not isinstance(x, list):
            raise self.fail(f, f"must be a list, got {type(x).__name__}")
        return x

    def str(self, x: object, f: str) -> str:
        if not isinstance(x, str):
            raise self.fail(f, f"must be a string, got {x!r}")
        return x

    def num(self, x: object, f: str) -> float:
        if type(x) not in (int, float) or not np.isfinite(x) or abs(x) > 1e9:
            raise self.fail(f, f"must be a finite number, got {x!r}")
        return float(x)

    def pos(self, x: object, f: str) -> float:
        val = self.num(x, f)
        if val <= 0:
            raise self.fail(f, f"must be > 0, got {x!r}")
        return val

    def int(self, x: object, f: str) -> int:
        if type(x) is not int or abs(x) > 2**53:
            raise self.fail(f, f"must be an integer, got {x!r}")
        return x

    def vec(self, x: object, n: int, f: str) -> Array:
        if not isinstance(x, list) or len(x) != n:
            got = len(x) if isinstance(x, list) else type(x).__name__
            raise self.fail(f, f"must be a list of {n} numbers, got {got}")
        return np.array([self.num(val, f) for val in x])

    def mat(self, x: object, n: int, f: str) -> Array:
        rows = self.list(x, f)
        return np.array([self.vec(r, n, f"{f}[{i}]") for i, r in enumerate(rows)]).reshape(-1, n)
