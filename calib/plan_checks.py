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

A check result is {"ok", "poses", "detail"} plus check-specific keys, as a plan file's `checks` holds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from calib import se3
from calib.kinematics import RobotModel, joint_distance
from calib.se3 import Array
from calib.visibility import SMR_DIAMETER_MM, TrackerView, plate_beams, segment_distance

MIN_DEXTERITY = 0.01  # smallest scaled singular value allowed on a target-to-fiducial path
PATH_STEPS = 9  # samples on each target-to-fiducial joint path, both ends included
ALWAYS_IN_CONTACT = 0.95  # capsule pairs touching in this share of random poses are touching by design
N_SHOWN = 5  # offending poses described in a check's detail


@dataclass
class CheckResult:
    """One check over P poses: which are bad, a one-line detail, extra values for the plan file."""

    name: str
    bad: np.ndarray  # (P,) bool
    detail: str
    values: dict = field(default_factory=dict)
    skipped: bool = False

    @property
    def ok(self) -> bool:
        return not bool(self.bad.any())

    def to_json(self, pose_numbers: ArrayLike | None = None) -> dict:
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


def _detail(what: str, bad: np.ndarray, describe: list[str], ok_text: str) -> str:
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
    bad = out.any(axis=-1)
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
    return sign, sv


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
    for name, bad_h, what, fmt, ok_text in (
        ("range", ~rep.in_range, "out of tracker range",
         lambda p, h: f"{at(p, h)} at {rep.range_mm[p, h - 1]:.0f} mm", f"every SMR within range {span}"),
        ("incidence", rep.in_range & ~rep.faces, "with an SMR facing away",
         lambda p, h: f"{at(p, h)} at {rep.incidence_deg[p, h - 1]:.1f}° incidence (limit {lim:g}°)",
         f"every SMR within {lim:g}° of the line to the tracker"),
        ("line_of_sight", rep.in_range & rep.blocked, "with a link in the beam",
         lambda p, h: f"{at(p, h)} blocked", "no link capsule in any beam"),
    ):
        bad = bad_h.any(axis=-1)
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


def _bodies(model: RobotModel, q: Array, plate_centre: Array | None) -> tuple[Array, Array]:
    """Capsule axes (..., B, 3): the links (joint origin to next), then the plate as a point."""
    frames, T = model.joint_frames(q)
    o = frames[..., :3, 3]
    a, b = o[..., :-1, :], o[..., 1:, :]
    if plate_centre is not None:
        c = se3.apply(T, plate_centre)[..., None, :]
        a, b = np.concatenate([a, c], axis=-2), np.concatenate([b, c], axis=-2)
    return a, b


_PAIRS: dict[tuple, tuple[Array, Array]] = {}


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
        a, b = _bodies(model, q, pc)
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


def check_self_collision(
    model: RobotModel, q_rad: ArrayLike, link_radius_mm: float = 60.0,
    holders_flange_mm: ArrayLike | None = None, labels: Sequence[str] | None = None,
) -> CheckResult:
    """Poses where two link capsules (or the plate's sphere and a link) come closer than their radii."""
    q = np.asarray(q_rad, dtype=float)
    pc, pr = plate_sphere(holders_flange_mm) if holders_flange_mm is not None else (None, 0.0)
    i, j = collision_pairs(model, link_radius_mm, pc, pr)
    a, b = _bodies(model, q, pc)
    radius = _radii(a.shape[-2], link_radius_mm, pc is not None, pr)
    d = segment_distance(a[:, i], b[:, i], a[:, j], b[:, j])  # (P, pairs)
    hit = d < radius[i] + radius[j]
    bad = hit.any(axis=-1)
    n_links = model.n_joints - 1

    def body(x: int) -> str:
        return "the plate" if x >= n_links else f"link {x + 1}"

    desc = []
    for p in np.flatnonzero(bad)[:N_SHOWN]:
        c = int(np.argmax(hit[p]))
        desc.append(f"{_label(labels, p)}: {body(int(i[c]))} and {body(int(j[c]))} {d[p, c]:.0f} mm apart "
                    f"(need {radius[i[c]] + radius[j[c]]:.0f})")
    return CheckResult("self_collision", bad, _detail("in self-collision", bad, desc,
                                                      f"no self-collision ({len(i)} capsule pairs checked)"),
                       {"link_radius_mm": float(link_radius_mm), "pairs_checked": int(len(i))})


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
) -> list[CheckResult]:
    """Every pre-motion check over the poses (P, n); target_index (P,) indexes targets_rad (K, n).

    Without a tracker view the visibility checks are recorded as skipped; without holders the plate is
    left out of the self-collision check (its sphere needs the holders)."""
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
    return out


def checks_json(results: Sequence[CheckResult], pose_numbers: ArrayLike | None = None) -> dict:
    """The plan file's `checks` object."""
    return {r.name: r.to_json(pose_numbers) for r in results}


def failed(results: Sequence[CheckResult]) -> np.ndarray:
    """(P,) poses that fail any check."""
    return np.any([r.bad for r in results], axis=0)
