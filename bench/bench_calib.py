"""Calibration benchmark (not a test): prints figures against their targets.

Run from the repository root: `.venv/bin/python bench/bench_calib.py [--quick]`.

- build: global + 50 local calibrations + every metric of the paper, on a paper-sized campaign
  (KUKA LWR 4+, 50 targets x 17 poses) — evaluation.build_and_compare: the table `localcal build` writes
  and the comparison `localcal eval` reports, from one solve;
- global Shah over the 800 fiducials vs OpenCV's calibrateRobotWorldHandEye (SHAH), same arrays,
  same process (the results are checked to agree before timing means anything);
- batched Shah: 10,000 independent groups of 16 poses in one handeye.shah call (the local solver's core);
- a dense local table: 10,000 poses, each with its 16 nearest neighbours (calibrate.dense_local);
- correction of one pose (Cartesian choice without IK; joint choice with IK), median per call;
- 100,000 poses corrected at once without IK (poses/s).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

from calib import calibrate, correct, evaluation, handeye, metrics, se3
from calib.kinematics import RobotModel
from calib.synthetic import make_campaign, make_dense


def timed(fn: Callable[[], object], repeat: int, warmup: int = 1) -> float:
    """Median wall time of fn() in seconds."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def opencv_shah(R: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R_j X = Y S_j through OpenCV: world2cam := R_j, base2gripper := S_j gives base2world = X,
    gripper2cam = Y (its A_i X = Z B_i form)."""
    Rx, tx, Ry, ty = cv2.calibrateRobotWorldHandEye(
        list(R[:, :3, :3]), list(R[:, :3, 3:4]), list(S[:, :3, :3]), list(S[:, :3, 3:4]),
        method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
    )
    return se3.make(Rx, tx[:, 0]), se3.make(Ry, ty[:, 0])


X_BENCH = se3.from_rotvec([0.2, -0.5, 0.9], [12.0, -30.0, 180.0])
Y_BENCH = se3.from_rotvec([-1.0, 0.4, 2.2], [1500.0, -700.0, 300.0])


def _exact_groups(model: RobotModel, n_groups: int, n_poses: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Flange poses over random joints and exact sensor poses S = Y^-1 R X, each (n_groups, n_poses, 4, 4)."""
    rng = np.random.default_rng(seed)
    R = model.fk(rng.uniform(-np.pi, np.pi, (n_groups, n_poses, model.n_joints)))
    return R, se3.inv(Y_BENCH) @ R @ X_BENCH


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = ap.parse_args()
    rep = 3 if args.quick else 15
    rows: list[tuple[str, str, str, bool | None]] = []

    lwr = RobotModel.load("kuka-lwr4p")
    camp = make_campaign(lwr, n_targets=50, n_fiducials=16, seed=1)
    poses = camp.poses

    t_build = timed(lambda: evaluation.build_and_compare(poses, lwr, camp.plate), rep)
    rows.append(("build: global + 50 local + all metrics (850 poses)", f"{t_build * 1e3:.1f} ms", "< 50 ms",
                 t_build < 0.050))
    # where the time goes (printed so a miss names its function)
    R = lwr.fk(poses.q_rad)
    fid = poses.fiducial > 0
    sol = calibrate.solve_campaign(poses, lwr, camp.plate)
    parts = {
        "calibrate.solve_campaign (FK, global, 50 local, sigma)": lambda: calibrate.solve_campaign(
            poses, lwr, camp.plate),
        "calibrate.table_of": lambda: calibrate.table_of(sol, lwr, camp.plate),
        "evaluation.comparison_of": lambda: evaluation.comparison_of(sol),
        "  of it metrics.beta_all_pairs": lambda: metrics.beta_all_pairs(R[fid], poses.S[fid]),
        "  of it metrics.rigid_summary": lambda: metrics.rigid_summary(poses.smr_mm),
    }
    for name, fn in parts.items():
        rows.append((f"  {name}", f"{timed(fn, rep) * 1e3:.1f} ms", "", None))

    Rf, Sf = R[fid], poses.S[fid]
    ours = handeye.shah(Rf, Sf)
    X_cv, Y_cv = opencv_shah(Rf, Sf)
    agree_rot = float(np.degrees(max(se3.relative_angle(ours.X[:3, :3], X_cv[:3, :3]),
                                     se3.relative_angle(ours.Y[:3, :3], Y_cv[:3, :3]))))
    agree_mm = float(max(np.linalg.norm(ours.X[:3, 3] - X_cv[:3, 3]),
                         np.linalg.norm(ours.Y[:3, 3] - Y_cv[:3, 3])))
    t_shah = timed(lambda: handeye.shah(Rf, Sf), rep * 3)
    t_cv = timed(lambda: opencv_shah(Rf, Sf), rep * 3)
    rows.append((f"global Shah, {len(Rf)} poses (OpenCV {t_cv * 1e3:.2f} ms; agree {agree_rot:.1e}°, "
                 f"{agree_mm:.1e} mm)", f"{t_shah * 1e3:.2f} ms = {t_cv / t_shah:.1f}x faster", ">= 5x",
                 t_cv / t_shah >= 5.0 and agree_rot < 1e-3 and agree_mm < 1e-2))

    ur = RobotModel.load("ur10")
    Rg, Sg = _exact_groups(ur, 10_000, 16, seed=4)
    batched = handeye.shah(Rg, Sg)
    exact = not batched.degenerate.any() and float(np.abs(batched.X - X_BENCH).max()) < 1e-8
    t_groups = timed(lambda: handeye.shah(Rg, Sg), max(1, rep // 3))
    rows.append((f"batched Shah, 10,000 groups x 16 poses (exact: {'yes' if exact else 'NO'})",
                 f"{t_groups:.2f} s", "< 1 s", t_groups < 1.0 and exact))

    dense = make_dense(ur, 10_000, seed=2).poses
    Rd = ur.fk(dense.q_rad)
    centres = np.arange(len(dense))
    t_dense = timed(lambda: calibrate.dense_local(Rd, dense.S, dense.q_rad, centres, 16), max(1, rep // 5))
    t_fk = timed(lambda: ur.fk(dense.q_rad), rep)
    rows.append((f"dense local table, 10,000 poses x 16 neighbours (+ FK {t_fk * 1e3:.0f} ms)",
                 f"{t_dense:.2f} s", "< 2 s", t_dense + t_fk < 2.0))

    table = calibrate.build_table(poses, lwr, camp.plate)
    t_idx = np.flatnonzero(poses.is_target_pose)
    one = poses.S[t_idx[7]]
    t_cart = timed(lambda: correct.correct(table, one, lwr, choice="cartesian", ik=False), 2000, warmup=50)
    rows.append(("correct one pose, Cartesian choice, no IK", f"{t_cart * 1e6:.1f} µs", "< 50 µs",
                 t_cart < 50e-6))
    t_joint = timed(lambda: correct.correct(table, one, lwr, choice="joint", ik=True), 200, warmup=10)
    rows.append(("correct one pose, joint choice + IK", f"{t_joint * 1e3:.3f} ms", "< 1 ms", t_joint < 1e-3))

    rng = np.random.default_rng(3)
    many = poses.S[rng.integers(0, len(poses), 100_000)]
    t_many = timed(lambda: correct.correct(table, many, lwr, choice="cartesian", ik=False), max(1, rep // 3))
    rate = 1e5 / t_many
    rows.append(("correct 10^5 poses at once, no IK", f"{rate:,.0f} poses/s", "> 100,000 poses/s",
                 rate > 1e5))

    out = Table(title="localcal calibration benchmark", title_justify="left")
    for c in ("figure", "measured", "target", "pass"):
        out.add_column(c)
    for name, value, target, ok in rows:
        out.add_row(name, value, target, "" if ok is None else "[green]pass[/]" if ok else "[red]FAIL[/]")
    Console(width=150).print(out)


if __name__ == "__main__":
    main()
