"""Serial-arm kinematics: a URDF parsed by pinocchio, evaluated batched in numpy.

Pinocchio reads the URDF and gives the chain (joint placements, axes, limits, flange frame); forward
kinematics, Jacobians and IK are then evaluated for J poses at once with numpy, looping over joints
only, never over poses. Lengths in mm, angles in radians.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg.lapack import dposv as _dposv

from calib import se3
from calib.dh import FLANGE_FRAME, MODELS
from calib.errors import DataError
from calib.se3 import Array, Mask

MODEL_DIR = Path(__file__).parent / "models"
BUILTIN_MODELS = tuple(sorted(MODELS))


class KinematicsError(DataError):
    """A model cannot be loaded or used as asked (unknown name, missing frame, non-serial chain)."""


@dataclass(frozen=True)
class RobotModel:
    """A serial chain of revolute joints: T(q) = M_0 Rot(a_0, q_0) M_1 ... Rot(a_{n-1}, q_{n-1}) M_n."""

    name: str
    urdf_sha256: str
    flange: str
    joint_names: tuple[str, ...]
    placements: Array  # (n+1, 4, 4), mm; the last one is last joint → flange
    axes: Array  # (n, 3) unit axes in each joint's frame
    lower_rad: Array
    upper_rad: Array
    velocity_rad_s: Array

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    # ---- loading -------------------------------------------------------------------------
    @classmethod
    def load(cls, model: str | Path, flange: str | None = None) -> RobotModel:
        """A built-in model by name (see BUILTIN_MODELS) or a URDF file with its flange frame name."""
        path = MODEL_DIR / f"{model}.urdf" if str(model) in MODELS else Path(model)
        if path.suffix.lower() != ".urdf" or not path.is_file():
            raise KinematicsError(
                f"unknown robot model '{model}': not a built-in ({', '.join(BUILTIN_MODELS)}) nor an "
                "existing *.urdf file"
            )
        try:
            xml = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            why = getattr(exc, "strerror", None) or exc
            raise KinematicsError(f"cannot read URDF {path}: {why}") from None
        return cls.from_urdf_string(xml, flange or FLANGE_FRAME, name=path.stem)

    @classmethod
    def from_urdf_string(cls, xml: str, flange: str, name: str = "urdf") -> RobotModel:
        import pinocchio as pin  # heavy import kept off the CLI's start-up path

        with _captured_stderr() as said:  # urdfdom prints its parse errors on fd 2: into the message
            try:
                model = pin.buildModelFromXML(xml)
            except (RuntimeError, ValueError) as exc:
                model, error = None, exc
        if model is None:
            why = next((ln.strip()[6:].strip() for ln in said() if ln.strip().startswith("Error:")), "")
            raise KinematicsError(f"cannot parse URDF '{name}': {error}" + (f" ({why})" if why else ""))
        if not model.existFrame(flange):
            frames = ", ".join(f.name for f in model.frames)
            raise KinematicsError(f"URDF '{name}' has no frame '{flange}' (frames: {frames})")
        n = model.njoints - 1
        placements, axes = [], []
        for i in range(1, n + 1):
            if model.parents[i] != i - 1:
                raise KinematicsError(f"URDF '{name}' is not a serial chain at joint {model.names[i]}")
            if model.nvs[i] != 1:
                raise KinematicsError(f"joint {model.names[i]} is not a revolute joint")
            placements.append(model.jointPlacements[i].homogeneous)
            axes.append(_joint_axis(model.joints[i]))
        frame = model.frames[model.getFrameId(flange)]
        if frame.parentJoint != n:
            raise KinematicsError(f"frame '{flange}' is not attached to the last joint of '{name}'")
        placements.append(frame.placement.homogeneous)
        P = np.array(placements)
        P[:, :3, 3] *= 1000.0
        return cls(
            name=name,
            urdf_sha256=hashlib.sha256(xml.encode()).hexdigest(),
            flange=flange,
            joint_names=tuple(model.names[1:]),
            placements=P,
            axes=np.array(axes),
            # a continuous joint (nq 2: cos, sin) has no position limit
            lower_rad=np.array([model.lowerPositionLimit[model.idx_qs[i]] if model.nqs[i] == 1 else -np.inf
                                for i in range(1, n + 1)], dtype=float),
            upper_rad=np.array([model.upperPositionLimit[model.idx_qs[i]] if model.nqs[i] == 1 else np.inf
                                for i in range(1, n + 1)], dtype=float),
            velocity_rad_s=np.array([model.velocityLimit[model.idx_vs[i]] for i in range(1, n + 1)],
                                    dtype=float),
        )

    # ---- kinematics ---------------------------------------------------------------------
    def _q(self, q: ArrayLike) -> Array:
        q = np.asarray(q, dtype=float)
        if q.shape[-1] != self.n_joints:
            raise KinematicsError(f"{self.name} has {self.n_joints} joints, got arrays of {q.shape[-1]}")
        return q

    @cached_property
    def _rodrigues_terms(self) -> tuple[Array, Array]:
        """P_i K_i and P_i K_i^2 (n, 4, 4): P_i Rot(a_i, q) = P_i + sin q P_i K_i + (1 - cos q) P_i K_i^2."""
        K = np.zeros((self.n_joints, 4, 4))
        K[:, :3, :3] = se3.skew(self.axes)
        P = self.placements[:-1]
        return P @ K, P @ (K @ K)

    @cached_property
    def _rodrigues_one(self) -> tuple[Array, Array]:
        """The same terms for one pose: P_i Rot(a_i, q) = (P_i + P_i K_i^2) + [sin q, cos q] B_i, with
        B_i = [P_i K_i; -P_i K_i^2] (n, 2, 16), so all n local transforms come from one small matmul."""
        PK, PK2 = self._rodrigues_terms
        return self.placements[:-1] + PK2, np.stack([PK, -PK2], axis=1).reshape(self.n_joints, 2, 16)

    def joint_frames(self, q: ArrayLike) -> tuple[Array, Array]:
        """Frames of every joint (..., n, 4, 4) after its rotation, and the flange (..., 4, 4)."""
        q = self._q(q)
        if q.ndim == 1:
            frames, flange = self._frames_one(q)
            return np.array(frames), flange
        PK, PK2 = self._rodrigues_terms
        # every joint's local transform at once (Rodrigues), then the chain product: n small matmuls
        A = self.placements[:-1] + np.sin(q)[..., None, None] * PK + (1.0 - np.cos(q))[..., None, None] * PK2
        F = np.empty_like(A)
        F[..., 0, :, :] = A[..., 0, :, :]
        for i in range(1, self.n_joints):
            np.matmul(F[..., i - 1, :, :], A[..., i, :, :], out=F[..., i, :, :])
        return F, F[..., -1, :, :] @ self.placements[-1]

    def _frames_one(self, q: Array) -> tuple[list[Array], Array]:
        """Joint frames of one pose as a list of (4, 4), and the flange: plain 2-D
        products, cheaper than broadcast matmul; stacked only where a Jacobian needs them."""
        P1, B = self._rodrigues_one
        sc = np.empty((len(q), 1, 2))
        sc[:, 0, 0], sc[:, 0, 1] = np.sin(q), np.cos(q)
        A = P1 + (sc @ B).reshape(P1.shape)
        T = A[0]
        F = [T]
        for a in A[1:]:
            T = T.dot(a)
            F.append(T)
        return F, T.dot(self.placements[-1])

    def fk(self, q: ArrayLike) -> Array:
        """Flange poses (..., 4, 4) in the base frame, translations in mm."""
        return self.joint_frames(q)[1]

    def jacobian(self, q: ArrayLike) -> tuple[Array, Array]:
        """Flange poses and geometric Jacobians (..., 6, n), base frame: rows v (mm/rad) then w."""
        frames, T = self.joint_frames(q)
        return T, self._jacobian_from(frames, T)

    def _jacobian_from(self, frames: Array, T: Array) -> Array:
        z = (frames[..., :3, :3] @ self.axes[:, :, None])[..., 0]  # (..., n, 3) joint axes in the base
        d = T[..., None, :3, 3] - frames[..., :3, 3]
        J = np.empty(T.shape[:-2] + (6, self.n_joints))
        # z x d written out: np.cross costs more than the whole product on small batches
        J[..., 0, :] = z[..., 1] * d[..., 2] - z[..., 2] * d[..., 1]
        J[..., 1, :] = z[..., 2] * d[..., 0] - z[..., 0] * d[..., 2]
        J[..., 2, :] = z[..., 0] * d[..., 1] - z[..., 1] * d[..., 0]
        J[..., 3:, :] = np.swapaxes(z, -1, -2)
        return J

    def ik(
        self,
        T_target: ArrayLike,
        seed: ArrayLike,
        *,
        tol_mm: float = 1e-6,
        tol_rad: float = 1e-9,
        max_iter: int = 50,
        rad_weight_mm: float = 1000.0,
        path_steps: int = 0,
    ) -> tuple[Array, Mask]:
        """Joint angles reaching T_target, found by damped Gauss-Newton from `seed` (batched).

        The answer is the solution nearest the seed: each joint is taken to the 2*pi-equivalent value
        nearest the seed's within the model's joint limits (no extra wrist turns). path_steps > 0 walks
        from the seed's own pose to T_target in that many steps of an SE(3) path, each solved from the
        last: the solution then stays in the seed's arm configuration even from a far seed, and a pose
        not reachable in it fails (a path step that does not converge, or a step turning a joint by more
        than 90 degrees, i.e. a singularity crossed) rather than being answered from another one.
        Returns the joints (..., n) and a boolean mask of poses that converged within tolerance and
        joint limits.
        """
        T_target = np.asarray(T_target, dtype=float)
        w2 = np.array([1.0, 1.0, 1.0, rad_weight_mm**2, rad_weight_mm**2, rad_weight_mm**2])
        damp = 1e-6 * rad_weight_mm**2 * np.eye(self.n_joints)
        if path_steps > 0:
            return self._ik_path(T_target, seed, path_steps, tol_mm, tol_rad, max_iter, rad_weight_mm)
        if T_target.ndim == 2:
            q = np.array(seed, dtype=float)
            q = q if q.shape == (self.n_joints,) else np.array(np.broadcast_to(q, (self.n_joints,)))
            q0 = q
            q, ok = self._ik_one(T_target, q, tol_mm, tol_rad, max_iter, w2, damp)
            if not ok or not self._near_one(q, q0):  # a whole turn away, or outside the limits
                q = self.nearest_turn(q, q0)
                _, hit = _pose_error_one(T_target[:3, 3], T_target[:3, :3], self._frames_one(q)[1], tol_mm,
                                         tol_rad)
                ok = np.array(hit and self._within_one(q))
            return q, ok
        q = np.array(np.broadcast_to(seed, T_target.shape[:-2] + (self.n_joints,)), dtype=float)
        seed0 = q.copy()
        p_t, R_t = T_target[..., :3, 3], T_target[..., :3, :3]
        done = np.zeros(q.shape[:-1], dtype=bool)
        for _ in range(max_iter):
            frames, T = self.joint_frames(q)
            e, done = _pose_error(p_t, R_t, T, tol_mm, tol_rad)
            if done.all():
                break
            J = self._jacobian_from(frames, T)
            JT = np.swapaxes(J, -1, -2) * w2  # J^T W^2
            dq = np.linalg.solve(JT @ J + damp, (JT @ e[..., None]))[..., 0]
            if done.any():
                dq[done] = 0.0
            q += dq
        q = self.nearest_turn(q, seed0)  # the same poses, whole turns nearest the seed inside the limits
        ok = done & self.within_limits(q)
        return q, ok

    def nearest_turn(self, q: ArrayLike, seed: ArrayLike) -> Array:
        """Each joint of q moved by whole turns to the value nearest the seed's inside the joint limits
        (the same pose: a revolute joint's 2*pi-equivalents); a joint with no such value is kept."""
        q, seed = np.asarray(q, dtype=float), np.broadcast_to(np.asarray(seed, dtype=float), np.shape(q))
        two_pi = 2.0 * np.pi
        k = np.round((seed - q) / two_pi)
        best = q + k * two_pi
        lo, hi = self.lower_rad, self.upper_rad
        # nearest whole-turn value inside the limits: step one turn towards them when outside
        best = np.where(best > hi, best - two_pi * np.ceil((best - hi) / two_pi), best)
        best = np.where(best < lo, best + two_pi * np.ceil((lo - best) / two_pi), best)
        inside = (best >= lo) & (best <= hi)
        return np.where(inside, best, q)

    def _near_one(self, q: Array, seed: ArrayLike) -> bool:
        """Every joint within half a turn of the seed (no whole-turn question), in plain Python."""
        s = np.broadcast_to(np.asarray(seed, dtype=float), q.shape).tolist()
        return all(abs(a - b) <= math.pi for a, b in zip(q.tolist(), s, strict=True))

    def _ik_path(self, T_target: Array, seed: ArrayLike, steps: int, tol_mm: float, tol_rad: float,
                 max_iter: int, rad_weight_mm: float) -> tuple[Array, Mask]:
        """ik(path_steps=steps): continuation from the seed's pose along the SE(3) geodesic, batched."""
        one = T_target.ndim == 2
        T = T_target.reshape(-1, 4, 4)
        q = np.array(np.broadcast_to(seed, (len(T), self.n_joints)), dtype=float)
        seed0 = q.copy()
        T0 = self.fk(q)
        rv = se3.rotvec_of(np.swapaxes(T0[:, :3, :3], -1, -2) @ T[:, :3, :3])
        dt = T[:, :3, 3] - T0[:, :3, 3]
        ok = np.ones(len(T), dtype=bool)
        for i in range(1, steps + 1):
            s = i / steps
            Ts = T if i == steps else se3.make(T0[:, :3, :3] @ se3.exp_so3(s * rv), T0[:, :3, 3] + s * dt)
            last = i == steps
            q_new, conv = self.ik(Ts, q, tol_mm=tol_mm if last else 1e-3, tol_rad=tol_rad if last else 1e-6,
                                  max_iter=max_iter if last else 20, rad_weight_mm=rad_weight_mm)
            ok &= conv & (np.abs(q_new - q).max(axis=-1) <= np.pi / 2)
            q = q_new
        q = self.nearest_turn(q, seed0)
        ok &= self.within_limits(q)
        return (q[0], np.array(ok[0])) if one else (q.reshape(T_target.shape[:-2] + (-1,)),
                                                     ok.reshape(T_target.shape[:-2]))

    def _ik_one(
        self, T_target: Array, q: Array, tol_mm: float, tol_rad: float, max_iter: int, w2: Array, damp: Array
    ) -> tuple[Array, Mask]:
        """ik of one pose: the same damped Gauss-Newton steps with numpy's per-call overhead cut (scalar
        error, a Cholesky solve of the normal equations straight through LAPACK)."""
        p_t, R_t = T_target[:3, 3], T_target[:3, :3]
        done = False
        for _ in range(max_iter):
            frames, T = self._frames_one(q)
            e, done = _pose_error_one(p_t, R_t, T, tol_mm, tol_rad)
            if done:
                break
            J = self._jacobian_from(np.array(frames), T)
            JT = J.T * w2  # J^T W^2
            H, g = JT @ J + damp, JT @ e
            _, dq, info = _dposv(H, g)
            q = q + (dq if info == 0 else np.linalg.lstsq(H, g)[0])
        return q, np.array(done and self._within_one(q))

    def _within_one(self, q: Array) -> bool:
        """within_limits(q) of one pose in plain Python (a third of the numpy version's time)."""
        return all(lo <= x <= hi for lo, hi, x in zip(*self._limits, q.tolist(), strict=True))

    @cached_property
    def _limits(self) -> tuple[list[float], list[float]]:
        return self.lower_rad.tolist(), self.upper_rad.tolist()

    def within_limits(self, q: ArrayLike, margin_rad: float = 0.0) -> Mask:
        """True where every joint is inside the model's limits, shrunk by margin_rad."""
        q = np.asarray(q, dtype=float)
        inside = (q >= self.lower_rad + margin_rad) & (q <= self.upper_rad - margin_rad)
        return se3.bools(np.all(inside, axis=-1))

    def perturbed(self, joint_offsets_rad: ArrayLike, placement_errors: ArrayLike) -> RobotModel:
        """A 'true' robot: joint zero offsets and small errors of every placement, as a plain model.

        placement_errors is (n+1, 6): translation error in mm then rotation vector in radians, applied
        on the right of each nominal placement (link length and twist errors of the DH chain). A zero
        offset o_i is folded into its placement, M_i Rot(a_i, q + o_i) = (M_i Rot(a_i, o_i)) Rot(a_i, q),
        so the true model's fk(q) takes encoder joints and carries no simulator-only fields.
        """
        err = np.asarray(placement_errors, dtype=float)
        off = np.asarray(joint_offsets_rad, dtype=float)
        dT = se3.from_rotvec(err[:, 3:], err[:, :3])
        zero = np.concatenate([se3.from_rotvec(self.axes * off[:, None]), np.eye(4)[None]])
        return replace(self, name=f"{self.name}+errors", placements=self.placements @ dT @ zero)


def _pose_error(p_t: Array, R_t: Array, T: Array, tol_mm: float, tol_rad: float) -> tuple[Array, Mask]:
    """IK error (..., 6): position (mm) then rotation vector of R_t R^T (rad), and the converged mask."""
    M = R_t @ np.swapaxes(T[..., :3, :3], -1, -2)
    e = np.concatenate([p_t - T[..., :3, 3], se3.rotvec_of(M)], axis=-1)
    done = (np.linalg.norm(e[..., :3], axis=-1) < tol_mm) & (np.linalg.norm(e[..., 3:], axis=-1) < tol_rad)
    return e, done


def _pose_error_one(p_t: Array, R_t: Array, T: Array, tol_mm: float, tol_rad: float) -> tuple[Array, bool]:
    """_pose_error of one pose in scalar Python: at 6-vector sizes numpy's per-call overhead dominates."""
    (a, b, c), (d, e_, f), (g, h, i) = R_t.dot(T[:3, :3].T).tolist()
    wx, wy, wz = h - f, c - g, d - b
    s = math.sqrt(wx * wx + wy * wy + wz * wz)
    k = 0.5 if s < 1e-12 else math.atan2(s, a + e_ + i - 1.0) / s
    ex, ey, ez = (p_t - T[:3, 3]).tolist()
    ok = math.sqrt(ex * ex + ey * ey + ez * ez) < tol_mm and s * k < tol_rad
    return np.array([ex, ey, ez, wx * k, wy * k, wz * k]), ok


def _joint_axis(joint: Any) -> Array:  # a pinocchio JointModel (pinocchio has no type stubs)
    kind = joint.shortname()
    fixed = {"JointModelRX": (1, 0, 0), "JointModelRY": (0, 1, 0), "JointModelRZ": (0, 0, 1)}
    fixed |= {f"JointModelRUB{k}": v for k, v in zip("XYZ", fixed.values(), strict=True)}  # continuous
    if kind in fixed:
        return np.array(fixed[kind], dtype=float)
    if kind in ("JointModelRevoluteUnaligned", "JointModelRevoluteUnboundedUnaligned"):
        return np.asarray(joint.extract().axis, dtype=np.float64)
    raise KinematicsError(f"unsupported joint type {kind}: only revolute joints are handled")


@contextlib.contextmanager
def _captured_stderr() -> Iterator[Callable[[], list[str]]]:
    """File descriptor 2 into a temporary file for the block (C++ libraries write there, not to
    sys.stderr); yields a function returning the captured lines."""
    import tempfile

    lines: list[str] = []
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        try:
            sys.stderr.flush()
            saved = os.dup(2)
        except (OSError, ValueError, AttributeError):  # no fd 2 to capture: let it through
            yield lambda: lines
            return
        os.dup2(tmp.fileno(), 2)
        try:
            yield lambda: lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            lines.extend(tmp.read(65536).decode("utf-8", "replace").splitlines())


def joint_distance(qa: ArrayLike, qb: ArrayLike) -> Array:
    """Sum of absolute joint differences (radians), the paper's Eq. 10 measure, broadcast."""
    return se3.floats(np.abs(np.asarray(qa, dtype=float) - np.asarray(qb, dtype=float)).sum(axis=-1))
