"""The checks a plan passes before any motion, each naming the offending poses: pure and batched.

- joint_limits: every pose inside the model's joint limits.
- configuration: every fiducial in its target's arm configuration (the paper's Sect. 6). On the straight
  joint path from the target to the fiducial (sampled), the sign of det J (6x6: the joints the pattern
  moves when the arm has more than six, e.g. the LWR with joint 3 held) stays the target's and the
  dexterity (smallest singular value of J with its rotation rows scaled by the reach, over the reach)
  stays above a threshold: no singularity is crossed or approached, so the controller's IK branch (the
  configuration) cannot change. Delta theta_k (second Eq. 10) is reported per target.
- incidence, line_of_sight, range: each SMR faces the tracker within the acceptance half angle, no link
  capsule crosses its beam, the range is within limits (calib.visibility, the simulated cell's physics).
- self_collision: link capsules that are not always in contact (see collision_pairs) keep 2 radii apart;
  the plate is a sphere around its holders.
- planes: every pose's capsules and plate sphere stay on the free side of every plane (the robot's
  mounting plane, z = 0 of the base, and the floor, tables and walls a cell declares) by its clearance.
  The lowest point of a capsule over a plane is one of its ends, so the joint origins (and the flange and
  the plate's sphere) are what is tested; the base and shoulder (joints 1 and 2), which stand on the
  mounting plane by construction, are not tested against it.
- paths: every commanded joint path (start -> visit 0, visit -> visit in the visit order, and target ->
  fiducial) as the controller moves it (moveJ: a straight line in joint space), sampled every
  PATH_STEP_DEG at most, free of self-collision and clear of every plane. A bad path marks the pose it
  moves to; the check's detail names the transit and its end poses.

A check result is {"ok", "poses", "detail"} plus check-specific keys, as a plan file's `checks` holds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from calib import se3
from calib.errors import InputError
from calib.kinematics import RobotModel, joint_distance
from calib.se3 import Array
from calib.visibility import SMR_DIAMETER_MM, TrackerView, plate_beams, segment_distance

MIN_DEXTERITY = 0.01  # smallest scaled singular value allowed on a target-to-fiducial path
PATH_STEPS = 9  # samples on each target-to-fiducial joint path, both ends included
ALWAYS_IN_CONTACT = 0.95  # capsule pairs touching in this share of random poses are touching by design
N_SHOWN = 5  # offending poses described in a check's detail
PATH_STEP_DEG = 1.0  # largest joint step between samples of a commanded joint path
MOUNT_CLEARANCE_MM = 50.0  # default clearance of the link capsules over the robot's mounting plane
UR_JOINT_NAMES = ("base", "shoulder", "elbow", "wrist 1", "wrist 2", "wrist 3")


@dataclass
class CheckResult:
    """One check over P poses: which are bad, a one-line detail, extra values for the plan file."""

    name: str
    bad: se3.Mask  # (P,)
    detail: str
    values: dict[str, Any] = field(default_factory=dict)  # JSON-ready: numbers, strings, lists
    skipped: bool = False

    @property
    def ok(self) -> bool:
        return not bool(self.bad.any())

    def to_json(self, pose_numbers: ArrayLike | None = None) -> dict[str, Any]:
        nums = np.arange(len(self.bad)) if pose_numbers is None else np.asarray(pose_numbers)
        out = {"ok": self.ok, "poses": [int(p) for p in nums[self.bad]], "detail": self.detail}
        if self.skipped:
            out["skipped"] = True
        return out | self.values


def _label(labels: Sequence[str] | None, p: int) -> str:
    return f"pose {p}" if labels is None else labels[p]


def pose_labels(target_names: ArrayLike, target_index: ArrayLike, fiducial: ArrayLike) -> list[str]:
    """'pose p (target t, fiducial f)' for each pose: how the checks name offending poses."""
    names, k, f = np.asarray(target_names), np.asarray(target_index), np.asarray(fiducial)
    return [f"pose {p} (target {names[k[p]]}, fiducial {f[p]})" for p in range(len(k))]


def _detail(what: str, bad: se3.Mask, describe: list[str], ok_text: str) -> str:
    n = int(bad.sum())
    if not n:
        return ok_text
    more = f" (+{n - len(describe)} more)" if n > len(describe) else ""
    return f"{n} pose(s) {what}: " + "; ".join(describe) + more


def check_joint_limits(model: RobotModel, q_rad: ArrayLike, margin_rad: float = 0.0,
                       labels: Sequence[str] | None = None) -> CheckResult:
    """Poses outside the model's joint limits (shrunk by margin)."""
    q = np.asarray(q_rad, dtype=float)
    lo, hi = model.lower_rad + margin_rad, model.upper_rad - margin_rad
    out = (q < lo) | (q > hi)
    bad = se3.bools(out.any(axis=-1))
    desc = []
    for p in np.flatnonzero(bad)[:N_SHOWN]:
        j = int(np.argmax(out[p]))
        desc.append(f"{_label(labels, p)} joint {j + 1} at {np.degrees(q[p, j]):.2f}° outside "
                    f"[{np.degrees(lo[j]):.1f}, {np.degrees(hi[j]):.1f}]°")
    return CheckResult("joint_limits", bad, _detail("outside the joint limits", bad, desc,
                                                    f"all {len(q)} poses inside the {model.name} limits"))


def reach_mm(model: RobotModel) -> float:
    """Sum of the link placement lengths: the scale that makes the Jacobian's rows comparable."""
    return float(np.linalg.norm(model.placements[:, :3, 3], axis=-1).sum())


def dexterity(
    model: RobotModel, q_rad: ArrayLike, columns: Sequence[int] | None = None
) -> tuple[Array, Array]:
    """(sign of det J, smallest singular value of J / reach with rotation rows x reach) at q (..., n),
    over the given joint columns (all by default); the sign is 0 unless J is square."""
    _, J = model.jacobian(q_rad)
    if columns is not None:
        J = J[..., list(columns)]
    reach = reach_mm(model)
    J = J.copy()
    J[..., 3:, :] *= reach
    sv = np.linalg.svd(J, compute_uv=False)[..., -1] / reach
    sign = np.sign(np.linalg.det(J)) if J.shape[-1] == J.shape[-2] else np.zeros(sv.shape)
    return se3.floats(sign), se3.floats(sv)


def free_joints(n_joints: int, offsets_rad: ArrayLike) -> list[int]:
    """The Jacobian columns that describe the configuration: all joints of an arm of six or fewer; for
    a redundant arm, the joints the pattern moves (the paper holds joint 3 of the LWR)."""
    if n_joints <= 6:
        return list(range(n_joints))
    moved = np.abs(np.asarray(offsets_rad, dtype=float)).max(axis=0) > 0
    return [int(i) for i in np.flatnonzero(moved)]


def delta_theta(targets_rad: ArrayLike, q_rad: ArrayLike, target_index: ArrayLike,
                fiducial: ArrayLike) -> Array:
    """Delta theta_k (K,) radians (second Eq. 10): the mean over target k's fiducials (fiducial > 0) of
    the summed absolute joint differences to the target; calib.metrics.delta_theta for uneven groups."""
    t = np.asarray(targets_rad, dtype=float)
    k = np.asarray(target_index, dtype=int)
    fid = np.asarray(fiducial) > 0
    d = joint_distance(np.asarray(q_rad, dtype=float), t[k])
    total = np.bincount(k[fid], weights=d[fid], minlength=len(t))
    count = np.bincount(k[fid], minlength=len(t))
    return np.where(count > 0, total / np.maximum(count, 1), 0.0)


def check_configuration(
    model: RobotModel, targets_rad: ArrayLike, q_rad: ArrayLike, target_index: ArrayLike, fiducial: ArrayLike,
    *, columns: Sequence[int] | None = None, min_dexterity: float = MIN_DEXTERITY, steps: int = PATH_STEPS,
    target_names: ArrayLike | None = None, labels: Sequence[str] | None = None,
) -> CheckResult:
    """Poses whose joint path from their target crosses or nears a singularity (module docstring)."""
    t = np.asarray(targets_rad, dtype=float)
    q = np.asarray(q_rad, dtype=float)
    k = np.asarray(target_index, dtype=int)
    s = np.linspace(0.0, 1.0, steps)
    path = t[k][:, None] + s[:, None] * (q - t[k])[:, None]  # (P, S, n)
    sign, sv = dexterity(model, path, columns)
    flipped = (sign != sign[:, :1]).any(axis=-1) if sign.any() else np.zeros(len(q), dtype=bool)
    weak = sv.min(axis=-1) < min_dexterity
    bad = flipped | weak
    names = np.arange(len(t)) if target_names is None else np.asarray(target_names)
    desc = []
    for p in np.flatnonzero(bad)[:N_SHOWN]:
        why = "crosses a singularity (det J changes sign)" if flipped[p] else \
            f"dexterity {sv[p].min():.4f} < {min_dexterity}"
        desc.append(f"{_label(labels or pose_labels(names, k, fiducial), p)} {why}")
    dth = np.degrees(delta_theta(t, q, k, fiducial))
    values = {"delta_theta_deg": {str(names[i]): round(float(v), 6) for i, v in enumerate(dth)},
              "min_dexterity": float(min_dexterity), "lowest_dexterity": float(sv.min()) if sv.size else None}
    ok_text = (f"every fiducial in its target's configuration (no singularity on the joint path; "
               f"delta theta {dth.min():.1f}..{dth.max():.1f}°)")
    detail = _detail("near or across a singularity (the arm configuration may change)", bad, desc, ok_text)
    return CheckResult("configuration", bad, detail, values)


def check_visibility(
    view: TrackerView, model: RobotModel, q_rad: ArrayLike, holders_flange_mm: ArrayLike,
    facing_flange: ArrayLike = (0.0, 0.0, 1.0), labels: Sequence[str] | None = None,
) -> list[CheckResult]:
    """incidence, line_of_sight and range: every SMR of every pose seen by the tracker."""
    rep = plate_beams(view, model, q_rad, holders_flange_mm, facing_flange)
    out = []
    lim = view.acceptance_half_angle_deg
    def at(p: int, h: int) -> str:
        return f"{_label(labels, p)} holder {h}"

    span = f"[{view.min_range_mm:.0f}, {view.max_range_mm:.0f}] mm"
    # (check, bad (P, H), what, describe(pose, holder), text when none is bad)
    checks: list[tuple[str, se3.Mask, str, Callable[[int, int], str], str]] = [
        ("range", ~rep.in_range, "out of tracker range",
         lambda p, h: f"{at(p, h)} at {rep.range_mm[p, h - 1]:.0f} mm", f"every SMR within range {span}"),
        ("incidence", rep.in_range & ~rep.faces, "with an SMR facing away",
         lambda p, h: f"{at(p, h)} at {rep.incidence_deg[p, h - 1]:.1f}° incidence (limit {lim:g}°)",
         f"every SMR within {lim:g}° of the line to the tracker"),
        ("line_of_sight", rep.in_range & rep.blocked, "with a link in the beam",
         lambda p, h: f"{at(p, h)} blocked", "no link capsule in any beam"),
    ]
    for name, bad_h, what, fmt, ok_text in checks:
        bad = se3.bools(bad_h.any(axis=-1))
        desc = [fmt(p, int(np.argmax(bad_h[p])) + 1) for p in np.flatnonzero(bad)[:N_SHOWN]]
        values = {"worst_incidence_deg": float(rep.incidence_deg.max())} if name == "incidence" else {}
        out.append(CheckResult(name, bad, _detail(what, bad, desc, ok_text), values))
    return out


def skipped_visibility(n_poses: int, reason: str) -> list[CheckResult]:
    """The visibility checks when there is no tracker position: recorded as skipped, never as passed."""
    return [CheckResult(n, np.zeros(n_poses, dtype=bool), f"skipped: {reason}", skipped=True)
            for n in ("range", "incidence", "line_of_sight")]


def plate_sphere(holders_flange_mm: ArrayLike) -> tuple[Array, float]:
    """Centre (3,) in the flange frame and radius (mm) of a sphere around the holders and their SMRs."""
    h = np.asarray(holders_flange_mm, dtype=float)
    c = h.mean(axis=0)
    return c, float(np.linalg.norm(h - c, axis=-1).max() + SMR_DIAMETER_MM)


Kin = tuple[Array, Array]  # model.joint_frames(q): joint frames (..., n, 4, 4) and flange (..., 4, 4)


def _bodies(kin: Kin, plate_centre: Array | None) -> tuple[Array, Array]:
    """Capsule axes (..., B, 3): the links (joint origin to next), then the plate as a point."""
    frames, T = kin
    o = frames[..., :3, 3]
    a, b = o[..., :-1, :], o[..., 1:, :]
    if plate_centre is not None:
        c = se3.apply(T, plate_centre)[..., None, :]
        a, b = np.concatenate([a, c], axis=-2), np.concatenate([b, c], axis=-2)
    return a, b


_PAIRS: dict[tuple[Any, ...], tuple[Array, Array]] = {}  # collision_pairs' cache, keyed by its arguments


def collision_pairs(
    model: RobotModel, link_radius_mm: float, plate_centre: ArrayLike | None = None,
    plate_radius_mm: float = 0.0, n_samples: int = 2000,
) -> tuple[Array, Array]:
    """Body pairs (i, j) to check: every pair except those in contact at >= 95 % of random poses within
    the limits (neighbours along the chain, short wrist links; the allowed-collision matrix MoveIt's
    setup assistant samples the same way). Deterministic (fixed seed), cached per model and sizes."""
    pc = None if plate_centre is None else np.asarray(plate_centre, dtype=float)
    key = (model.urdf_sha256, model.flange, float(link_radius_mm),
           None if pc is None else tuple(pc), float(plate_radius_mm), n_samples)
    if key not in _PAIRS:
        rng = np.random.default_rng(12345)
        lo, hi = np.maximum(model.lower_rad, -np.pi), np.minimum(model.upper_rad, np.pi)
        q = rng.uniform(lo, hi, (n_samples, model.n_joints))
        a, b = _bodies(model.joint_frames(q), pc)
        radius = _radii(a.shape[-2], link_radius_mm, pc is not None, plate_radius_mm)
        i, j = np.triu_indices(a.shape[-2], 1)
        d = segment_distance(a[:, i], b[:, i], a[:, j], b[:, j])
        touching = (d < radius[i] + radius[j]).mean(axis=0)
        keep = touching < ALWAYS_IN_CONTACT
        _PAIRS[key] = (i[keep], j[keep])
    return _PAIRS[key]


def _radii(n_bodies: int, link_radius_mm: float, plate: bool, plate_radius_mm: float) -> Array:
    r = np.full(n_bodies, float(link_radius_mm))
    if plate:
        r[-1] = plate_radius_mm
    return r


def _self_hits(model: RobotModel, kin: Kin, link_radius_mm: float, holders_flange_mm: ArrayLike | None
               ) -> tuple[Array, Array, Array, Array, Array]:
    """Capsule pair distances d (..., pairs), hits, pair indices i, j and the body radii."""
    pc, pr = plate_sphere(holders_flange_mm) if holders_flange_mm is not None else (None, 0.0)
    i, j = collision_pairs(model, link_radius_mm, pc, pr)
    a, b = _bodies(kin, pc)
    radius = _radii(a.shape[-2], link_radius_mm, pc is not None, pr)
    d = segment_distance(a[..., i, :], b[..., i, :], a[..., j, :], b[..., j, :])
    return d, d < radius[i] + radius[j], i, j, radius


def _collision_text(model: RobotModel, d: Array, hit: Array, i: Array, j: Array, radius: Array) -> str:
    """'link 2 and link 4 80 mm apart (need 120)' for the first hit pair of one pose."""
    n_links = model.n_joints - 1

    def body(x: int) -> str:
        return "the plate" if x >= n_links else f"link {x + 1}"

    c = int(np.argmax(hit))
    return (f"{body(int(i[c]))} and {body(int(j[c]))} {d[c]:.0f} mm apart "
            f"(need {radius[i[c]] + radius[j[c]]:.0f})")


def check_self_collision(
    model: RobotModel, q_rad: ArrayLike, link_radius_mm: float = 60.0,
    holders_flange_mm: ArrayLike | None = None, labels: Sequence[str] | None = None,
) -> CheckResult:
    """Poses where two link capsules (or the plate's sphere and a link) come closer than their radii."""
    q = np.asarray(q_rad, dtype=float)
    d, hit, i, j, radius = _self_hits(model, model.joint_frames(q), link_radius_mm, holders_flange_mm)
    bad = se3.bools(hit.any(axis=-1))
    desc = [f"{_label(labels, p)}: {_collision_text(model, d[p], hit[p], i, j, radius)}"
            for p in np.flatnonzero(bad)[:N_SHOWN]]
    return CheckResult("self_collision", bad, _detail("in self-collision", bad, desc,
                                                      f"no self-collision ({len(i)} capsule pairs checked)"),
                       {"link_radius_mm": float(link_radius_mm), "pairs_checked": int(len(i))})


# ---- planes: the mounting plane, floors, tables, walls ------------------------------------------------
@dataclass(frozen=True)
class Plane:
    """A plane the robot must stay clear of: a point on it and its normal (towards the robot's free side),
    in the robot base frame (mm), and the clearance (mm) every capsule surface keeps from it. `mounting`:
    the robot's own mounting plane, which its base and shoulder stand on (not tested against it)."""

    name: str
    point_mm: Array
    normal: Array
    clearance_mm: float = 0.0
    mounting: bool = False

    def __post_init__(self) -> None:
        p = np.asarray(self.point_mm, dtype=float).reshape(-1)
        n = np.asarray(self.normal, dtype=float).reshape(-1)
        if not isinstance(self.name, str) or not self.name.strip():
            raise InputError("a plane needs a name")
        if p.shape != (3,) or n.shape != (3,) or not np.all(np.isfinite(p)) or not np.all(np.isfinite(n)):
            raise InputError(f"plane {self.name!r}: point_mm and normal must be three finite numbers")
        if np.linalg.norm(n) < 1e-9:
            raise InputError(f"plane {self.name!r}: the normal must not be zero")
        if not (np.isfinite(self.clearance_mm) and 0 <= self.clearance_mm <= 1e5):
            raise InputError(f"plane {self.name!r}: clearance_mm must be 0..100000, got {self.clearance_mm}")
        object.__setattr__(self, "point_mm", p)
        object.__setattr__(self, "normal", n / np.linalg.norm(n))
        object.__setattr__(self, "clearance_mm", float(self.clearance_mm))

    def height_mm(self, points_mm: ArrayLike) -> Array:
        """Signed distance (...,) of points (..., 3) from the plane, positive on the free side."""
        return (np.asarray(points_mm, dtype=float) - self.point_mm) @ self.normal

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "point_mm": self.point_mm.tolist(), "normal": self.normal.tolist(),
                "clearance_mm": self.clearance_mm, "mounting": bool(self.mounting)}

    @classmethod
    def from_json(cls, d: object, where: str = "plane") -> Plane:
        """A plane from {name, point_mm, normal, clearance_mm[, mounting]}; one-line ValueError."""
        if not isinstance(d, dict):
            raise InputError(f"{where}: a plane must be a table/object with name, point_mm, normal, "
                             "clearance_mm")
        unknown = sorted(set(d) - {"name", "point_mm", "normal", "clearance_mm", "mounting"})
        missing = [k for k in ("name", "point_mm", "normal") if k not in d]
        if unknown or missing:
            raise InputError(f"{where}: plane keys are name, point_mm, normal, clearance_mm"
                             + (f"; unknown {', '.join(unknown)}" if unknown else "")
                             + (f"; missing {', '.join(missing)}" if missing else ""))
        clearance = d.get("clearance_mm", 0.0)
        vals = (d["point_mm"], d["normal"])
        if (not all(isinstance(v, list) and all(_is_number(x) for x in v) for v in vals)
                or not _is_number(clearance) or not isinstance(d.get("mounting", False), bool)):
            raise InputError(f"{where}: point_mm and normal must be [x, y, z] numbers, clearance_mm a number")
        try:
            return cls(d["name"], np.array(vals[0], dtype=float), np.array(vals[1], dtype=float),
                       float(clearance), bool(d.get("mounting", False)))
        except ValueError as exc:
            raise InputError(f"{where}: {exc}") from None


def _is_number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def mounting_plane(clearance_mm: float = MOUNT_CLEARANCE_MM) -> Plane:
    """The robot's mounting plane: z = 0 of the base frame, the robot above it."""
    return Plane("the mounting plane", np.zeros(3), np.array([0.0, 0.0, 1.0]), clearance_mm, mounting=True)


def body_names(n_joints: int) -> list[str]:
    """Names of the points the plane test uses: the joint origins, the flange, the plate."""
    joints = list(UR_JOINT_NAMES) if n_joints == 6 else [f"joint {k + 1}" for k in range(n_joints)]
    return [*joints, "the flange", "the plate"]


def _plane_deficit(model: RobotModel, kin: Kin, planes: Sequence[Plane], link_radius_mm: float,
                   holders_flange_mm: ArrayLike | None) -> tuple[Array, Array]:
    """How far (mm) each body's surface comes inside each plane's clearance, (..., L, B) (<= 0: clear;
    -inf: not tested), and the signed surface height over the plane (..., L, B)."""
    frames, T = kin
    pts = [frames[..., :3, 3], T[..., None, :3, 3]]
    radii = [np.full(model.n_joints + 1, float(link_radius_mm))]
    if holders_flange_mm is not None:
        c, r = plate_sphere(holders_flange_mm)
        pts.append(se3.apply(T, c)[..., None, :])
        radii.append(np.array([r]))
    P = np.concatenate(pts, axis=-2)  # (..., B, 3)
    radius = np.concatenate(radii)
    normals = np.array([p.normal for p in planes]).reshape(-1, 3)
    offsets = np.array([p.point_mm @ p.normal for p in planes])
    height = P @ normals.T - offsets - radius[:, None]  # (..., B, L) surface height over each plane
    height = np.swapaxes(height, -1, -2)
    deficit = np.array([p.clearance_mm for p in planes])[:, None] - height
    skip = np.zeros((len(planes), P.shape[-2]), dtype=bool)
    skip[[k for k, p in enumerate(planes) if p.mounting], :2] = True  # base and shoulder stand on it
    return np.where(skip, -np.inf, deficit), height


def _plane_text(planes: Sequence[Plane], names: Sequence[str], deficit: Array, height: Array) -> str:
    """'elbow 37 mm below the floor' for the worst body of one pose (deficit (L, B))."""
    k, b = (int(i) for i in np.unravel_index(int(np.argmax(deficit)), deficit.shape))
    h, plane = float(height[k, b]), planes[k]
    where = f"{-h:.0f} mm below {plane.name}" if h < 0 else f"{h:.0f} mm above {plane.name}"
    return f"{names[b]} {where} (clearance {plane.clearance_mm:g} mm)"


def check_planes(
    model: RobotModel, q_rad: ArrayLike, planes: Sequence[Plane], link_radius_mm: float = 60.0,
    holders_flange_mm: ArrayLike | None = None, labels: Sequence[str] | None = None,
) -> CheckResult:
    """Poses whose capsules or plate come within a plane's clearance (or cross it)."""
    q = np.asarray(q_rad, dtype=float)
    if not planes:
        return CheckResult("planes", np.zeros(len(q), dtype=bool), "no planes given")
    deficit, height = _plane_deficit(model, model.joint_frames(q), planes, link_radius_mm, holders_flange_mm)
    bad = se3.bools((deficit > 0).any(axis=(-1, -2)))
    names = body_names(model.n_joints)
    desc = [f"{_label(labels, p)}: {_plane_text(planes, names, deficit[p], height[p])}"
            for p in np.flatnonzero(bad)[:N_SHOWN]]
    what = ", ".join(f"{p.name} ({p.clearance_mm:g} mm)" for p in planes)
    lowest = float(np.where(np.isfinite(deficit), height, np.inf).min()) if q.size else None
    return CheckResult("planes", bad, _detail("too near a plane", bad, desc, f"every pose clear of {what}"),
                       {"planes": [p.name for p in planes], "lowest_mm": lowest})


# ---- paths: what the controller moves through -------------------------------------------------------
@dataclass(frozen=True)
class Paths:
    """Straight joint paths q_from -> q_to (M, n); each marks pose `mark` (M,) and has a label."""

    q_from: Array
    q_to: Array
    mark: np.ndarray
    labels: list[str]


def plan_paths(
    targets_rad: ArrayLike, q_rad: ArrayLike, target_index: ArrayLike, fiducial: ArrayLike,
    visit_pose: ArrayLike, start_rad: ArrayLike | None = None, target_names: ArrayLike | None = None,
    transits: str = "all", fiducial_paths: bool = True,
) -> Paths:
    """Every joint path of a plan: start -> visit 0 (if a start is known), each visit -> the next one
    at another pose (transits "within": only those between poses of one target; "between": only those
    from one target's group to another's), and each target -> its fiducials (the configuration check's
    path) unless fiducial_paths is False."""
    t, q = np.asarray(targets_rad, dtype=float), np.asarray(q_rad, dtype=float)
    k, f = np.asarray(target_index, dtype=int), np.asarray(fiducial, dtype=int)
    vp = np.asarray(visit_pose, dtype=int)
    names = np.arange(len(t)) if target_names is None else np.asarray(target_names)
    moved = vp[1:] != vp[:-1]
    if transits != "all":
        moved &= (k[vp[1:]] == k[vp[:-1]]) == (transits == "within")
    v = np.flatnonzero(moved) + 1  # visits reached by a move
    # a move between the same two poses again (order holder walks a group back and forth) is the same
    # straight joint path: checked once, under its first visit
    key = np.minimum(vp[v - 1], vp[v]) * (len(q) + 1) + np.maximum(vp[v - 1], vp[v])
    v = v[np.sort(np.unique(key, return_index=True)[1])]
    a, b = vp[v - 1], vp[v]
    labels = [f"transit visit {i - 1} → {i} (pose {x} → {y})" for i, x, y in zip(v, a, b, strict=True)]
    fid = np.flatnonzero(f > 0) if fiducial_paths else np.zeros(0, dtype=int)
    labels += [f"path target {names[k[p]]} → fiducial {f[p]} (pose {p})" for p in fid]
    q_from, q_to, mark = [q[a], t[k[fid]]], [q[b], q[fid]], [b, fid]
    if start_rad is not None and len(vp):
        labels.insert(0, f"transit start → visit 0 (pose {vp[0]})")
        q_from.insert(0, np.asarray(start_rad, dtype=float).reshape(1, -1))
        q_to.insert(0, q[vp[:1]])
        mark.insert(0, vp[:1])
    n = q.shape[-1]
    return Paths(np.concatenate(q_from).reshape(-1, n), np.concatenate(q_to).reshape(-1, n),
                 np.concatenate(mark).astype(int), labels)


def sample_paths(q_from: ArrayLike, q_to: ArrayLike, step_rad: float) -> tuple[Array, np.ndarray, Array]:
    """The inner samples (S, n) of straight joint paths, no joint step above step_rad between them and
    the ends (the ends are poses, checked as such); each sample's path (S,) and fraction of the way (S,)."""
    a, b = np.asarray(q_from, dtype=float), np.asarray(q_to, dtype=float)
    # steps of at most step_rad; 1e-9 spares a whole-degree move the extra step of its rounding error
    k = np.maximum(np.ceil(np.abs(b - a).max(axis=-1, initial=0.0) / step_rad - 1e-9), 1).astype(int)
    path = np.repeat(np.arange(len(a)), k - 1)
    first = np.cumsum(k - 1) - (k - 1)
    s = (np.arange(len(path)) - first[path] + 1) / k[path]
    return a[path] + s[:, None] * (b - a)[path], path, s


def check_paths(
    model: RobotModel, paths: Paths, n_poses: int, planes: Sequence[Plane] = (), link_radius_mm: float = 60.0,
    holders_flange_mm: ArrayLike | None = None, step_deg: float = PATH_STEP_DEG,
) -> CheckResult:
    """Paths in self-collision or too near a plane anywhere along them (sampled every step_deg)."""
    M = len(paths.mark)
    bad_pose = np.zeros(n_poses, dtype=bool)
    values: dict[str, Any] = {"paths_checked": M, "path_step_deg": float(step_deg)}
    if M == 0:
        return CheckResult("paths", bad_pose, "no joint paths", values | {"samples": 0, "bad_paths": []})
    qs, path, frac = sample_paths(paths.q_from, paths.q_to, np.radians(step_deg))
    kin = model.joint_frames(qs)
    d, hit, i, j, radius = _self_hits(model, kin, link_radius_mm, holders_flange_mm)
    collides = se3.bools(hit.any(axis=-1))
    worst = np.full(len(qs), -np.inf)  # the deepest intrusion into a plane's clearance at each sample
    if planes:
        deficit, height = _plane_deficit(model, kin, planes, link_radius_mm, holders_flange_mm)
        worst = deficit.max(axis=(-1, -2))
    bad = np.bincount(path[collides | (worst > 0)], minlength=M) > 0
    bad_pose[paths.mark[bad]] = True
    names = body_names(model.n_joints)
    desc = []
    for m in np.flatnonzero(bad)[:N_SHOWN]:
        on = np.flatnonzero(path == m)
        why = []
        if worst[on].max() > 0:  # the deepest point of the move
            s = on[int(np.argmax(worst[on]))]
            why.append(f"{_plane_text(planes, names, deficit[s], height[s])} {_way(frac[s])}")
        if collides[on].any():
            s = on[int(np.argmax(collides[on]))]
            why.append(f"{_collision_text(model, d[s], hit[s], i, j, radius)} {_way(frac[s])}")
        desc.append(f"{paths.labels[m]}: " + ", and ".join(why))
    n = int(bad.sum())
    more = f" (+{n - len(desc)} more)" if n > len(desc) else ""
    detail = (f"{n} joint path(s) in collision or too near a plane: " + "; ".join(desc) + more if n else
              f"all {M} joint paths clear ({len(qs)} inner samples, every {step_deg:g}° or less: no "
              "self-collision" + (", clear of every plane)" if planes else ")"))
    values |= {"samples": int(len(qs)), "bad_paths": [paths.labels[m] for m in np.flatnonzero(bad)]}
    return CheckResult("paths", bad_pose, detail, values)


def _way(frac: float) -> str:
    return f"at {100 * frac:.0f} % of the way"


def run_checks(
    model: RobotModel,
    targets_rad: ArrayLike,
    q_rad: ArrayLike,
    target_index: ArrayLike,
    fiducial: ArrayLike,
    *,
    offsets_rad: ArrayLike | None = None,
    view: TrackerView | None = None,
    holders_flange_mm: ArrayLike | None = None,
    facing_flange: ArrayLike = (0.0, 0.0, 1.0),
    link_radius_mm: float = 60.0,
    min_dexterity: float = MIN_DEXTERITY,
    target_names: ArrayLike | None = None,
    planes: Sequence[Plane] = (),
    paths: Paths | None = None,
    path_step_deg: float = PATH_STEP_DEG,
) -> list[CheckResult]:
    """Every pre-motion check over the poses (P, n); target_index (P,) indexes targets_rad (K, n).

    Without a tracker view the visibility checks are recorded as skipped; without holders the plate is
    left out of the self-collision check (its sphere needs the holders). paths: the joint paths to
    check (plan_paths), by default each target -> its fiducials."""
    q = np.asarray(q_rad, dtype=float)
    cols = None if offsets_rad is None else free_joints(model.n_joints, offsets_rad)
    names = np.arange(len(np.asarray(targets_rad))) if target_names is None else target_names
    labels = pose_labels(names, target_index, fiducial)
    out = [check_joint_limits(model, q, labels=labels),
           check_configuration(model, targets_rad, q, target_index, fiducial, columns=cols,
                               min_dexterity=min_dexterity, target_names=names, labels=labels)]
    if view is None:
        out += skipped_visibility(len(q), "no tracker position (give --cell or --tracker-pose)")
    else:
        holders = holders_flange_mm if holders_flange_mm is not None else np.zeros((1, 3))
        out += check_visibility(view, model, q, holders, facing_flange, labels)
    out.append(check_self_collision(model, q, link_radius_mm, holders_flange_mm, labels))
    out.append(check_planes(model, q, planes, link_radius_mm, holders_flange_mm, labels))
    if paths is None:
        paths = plan_paths(targets_rad, q, target_index, fiducial, np.zeros(0, dtype=int), None, names)
    out.append(check_paths(model, paths, len(q), planes, link_radius_mm, holders_flange_mm, path_step_deg))
    return out


def checks_json(results: Sequence[CheckResult], pose_numbers: ArrayLike | None = None) -> dict[str, Any]:
    """The plan file's `checks` object."""
    return {r.name: r.to_json(pose_numbers) for r in results}


def failed(results: Sequence[CheckResult]) -> se3.Mask:
    """(P,) poses that fail any check."""
    return se3.bools(np.any([r.bad for r in results], axis=0))
