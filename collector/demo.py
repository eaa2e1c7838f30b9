"""`localcal demo`: the whole job on the simulated cell, then the offline pipeline on real UR10 data.

1. Plan: targets in joint space, each with the paper's 16 fiducials (joint offsets of 2-4 deg).
2. Measure: move the robot to every pose, measure the three SMRs with the tracker.
3. Build: global and local hand-eye calibrations, the paper's comparison, the calibration table.
4. Use: for "job" poses near each target (known only in the tracker frame), correct them with the
   global and with the local calibration, drive the robot there, and measure where it really landed.
5. Real data: the hold-out comparison on the shipped ipa-ur10 series B (UR10 + Leica tracker).

The devices are the in-process simulated cell by default; `--robot`/`--tracker` take any device URL
(ur://127.0.0.N and serial:/dev/pts/N of `localcal sim cell`, or real ones).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from calib import correct, evaluation, se3, table, triplet
from calib.dataset import PoseSet
from calib.kinematics import RobotModel
from calib.plan import fiducial_offsets, joint_plan, sample_targets
from collector import offline, report
from collector.errors import UserError
from collector.importers import read_poses, write_campaign_csv
from drivers.base import MeasurementFailed, MotionRejected, Robot, Tracker
from drivers.guard import JointEnvelope
from drivers.registry import open_robot, open_tracker
from drivers.sim.cell import Cell, CellConfig

REAL_DATA = Path(__file__).resolve().parents[1] / "tests/data/ipa-ur10/series_B_joint_configurations.csv"
SPEED_RAD_S = np.radians(20.0)
ACCEL_RAD_S2 = np.radians(40.0)
ENVELOPE_MARGIN_DEG = 0.5
SKIPPABLE = (MeasurementFailed, MotionRejected)  # one pose lost; a protective stop or lost link ends the demo


@dataclass
class Plan:
    """Joint poses to visit: target k's pose is fiducial 0, then its fiducials."""

    q_rad: np.ndarray  # (P, n)
    target: np.ndarray  # (P,)
    fiducial: np.ndarray  # (P,)


def plan_campaign(targets_rad: np.ndarray, n_fiducials: int = 16) -> Plan:
    """Each target followed by its fiducials, offset in joint space (never commanded in Cartesian space)."""
    return Plan(*joint_plan(targets_rad, fiducial_offsets(targets_rad.shape[1], n_fiducials)))


def measure_pose(
    robot: Robot, tracker: Tracker, q_rad: np.ndarray, n_samples: int
) -> tuple[np.ndarray, np.ndarray]:
    """Move, then measure the three SMRs: (joints read back (n,), SMR centres (3, 3) mm)."""
    q_read = robot.move_joints(q_rad, SPEED_RAD_S, ACCEL_RAD_S2)
    smr = np.array([tracker.measure(h, n_samples).point_mm for h in (1, 2, 3)])
    return np.asarray(q_read, dtype=float), smr


def run_campaign(robot: Robot, tracker: Tracker, plan: Plan, n_samples: int, console: Console) -> PoseSet:
    """Visit every planned pose; a pose that cannot be reached or measured is skipped with its reason."""
    q_read, smr, keep = [], [], []
    with console.status("measuring") as status:
        for p, q in enumerate(plan.q_rad):
            status.update(f"pose {p + 1}/{len(plan.q_rad)}: target {plan.target[p]}, fid. {plan.fiducial[p]}")
            try:
                qr, s = measure_pose(robot, tracker, q, n_samples)
            except SKIPPABLE as exc:
                console.print(f"[yellow]target {plan.target[p]} fiducial {plan.fiducial[p]}: skipped ({exc})")
                continue
            q_read.append(qr)
            smr.append(s)
            keep.append(p)
    if len(keep) < 3:
        raise ValueError(f"only {len(keep)} of {len(plan.q_rad)} planned poses could be measured")
    P = np.array(smr)
    plate = triplet.PlateGeometry.from_measurements(P)
    S, _ = triplet.register(plate, P)
    idx = np.array(keep)
    return PoseSet(np.array(q_read), S, plan.target[idx], plan.fiducial[idx], P, source="demo campaign",
                   meta={"plate": plate})


def choose_targets(cell: Cell, n: int, rng: np.random.Generator) -> np.ndarray:
    """Targets are the operator's choice; here: reachable poses whose 17 poses all see the tracker."""
    cand = sample_targets(cell.model, cell.Y[:3, 3], cell.holders_mm, 20 * n, rng,
                          margin_rad=np.radians(5.0), max_view_deg=25.0)
    plan = plan_campaign(cand)
    seen = cell.smr_visible(plan.q_rad).all(axis=-1).reshape(len(cand), -1).all(axis=-1)
    if seen.sum() < n:
        raise ValueError(f"only {int(seen.sum())} of {len(cand)} candidate targets keep all SMRs in sight")
    return cand[seen][:n]


def job_poses(targets_rad: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Joints of one job pose per target, drawn inside the joint box its fiducials span (its domain)."""
    offsets = fiducial_offsets(targets_rad.shape[1])
    lo, hi = np.minimum(offsets.min(0), 0.0), np.maximum(offsets.max(0), 0.0)
    return targets_rad + rng.uniform(lo, hi, targets_rad.shape)


def land(robot: Robot, tracker: Tracker, q_rad: np.ndarray, plate: triplet.PlateGeometry, n_samples: int,
         console: Console, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Drive to each joint vector, measure where the plate landed: (poses (K, 4, 4) in the sensor frame,
    NaN where the pose could not be reached or measured (reported), measured mask (K,))."""
    T = np.full((len(q_rad), 4, 4), np.nan)
    ok = np.zeros(len(q_rad), dtype=bool)
    for i, q in enumerate(q_rad):
        try:
            smr = measure_pose(robot, tracker, q, n_samples)[1]
        except SKIPPABLE as exc:
            console.print(f"[yellow]job pose {i} ({what}): skipped ({exc})")
            continue
        T[i], ok[i] = triplet.register(plate, smr[None])[0][0], True
    return T, ok


def accuracy_rows(T_cmd: np.ndarray, T_got: np.ndarray) -> tuple[float, float, float]:
    """Median orientation (deg), median and max position (mm) error of achieved vs commanded poses."""
    eta = np.degrees(se3.relative_angle(T_got[:, :3, :3], T_cmd[:, :3, :3]))
    p = np.linalg.norm(T_got[:, :3, 3] - T_cmd[:, :3, 3], axis=-1)
    return float(np.median(eta)), float(np.median(p)), float(p.max())


def run_demo(out_dir: Path, n_targets: int = 12, seed: int = 7, n_samples: int = 20,
             robot_url: str = "fake", tracker_url: str = "fake", console: Console | None = None,
             cell_config: Path | None = None) -> dict:
    """The demo; returns its figures (also printed). cell_config: the cell TOML the simulators were
    started with, so that the demo's truth (job poses, achieved errors) is theirs."""
    console = console or Console()
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"--out {out_dir}: is a file, not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)  # before the campaign, not after it
    cell = Cell(CellConfig.load(cell_config))
    model = cell.model
    rng = np.random.default_rng(seed)
    targets = choose_targets(cell, n_targets, rng)
    plan = plan_campaign(targets)
    console.rule(f"[bold]1-2. Campaign on the simulated cell: {n_targets} targets x 17 poses, {model.name}")
    # No motion outside the plan: every pose (job poses too) lies in the box of the planned joints.
    envelope = JointEnvelope.around(plan.q_rad, np.radians(ENVELOPE_MARGIN_DEG))
    with (open_robot(robot_url, cell=cell, envelope=envelope) as robot,
          open_tracker(tracker_url, cell=cell) as tracker):
        poses = run_campaign(robot, tracker, plan, n_samples, console)
        write_campaign_csv(poses, out_dir / "campaign.csv")
        console.print(f"{len(poses)} of {len(plan.q_rad)} planned poses measured, written to "
                      f"{out_dir / 'campaign.csv'}")

        console.rule("[bold]3. Global vs local hand-eye calibration (the paper's comparison)")
        plate = poses.meta["plate"]
        csv_path = out_dir / "campaign.csv"
        tab, comparison = evaluation.build_and_compare(poses, model, plate, provenance=str(csv_path))
        table.save(tab, out_dir / "table.json")
        cmp = comparison.to_dict()
        report.print_renderable(report.render_comparison({"mode": "campaign", "robot": model.name, **cmp}),
                                console=console)
        console.print(f"table written to {out_dir / 'table.json'}")

        console.rule("[bold]4. Landing where told: job poses corrected with global vs local calibration")
        truth = cell.truth()
        q_job = job_poses(targets, rng)
        T_cmd = se3.inv(truth.Y) @ cell.true_flange(q_job) @ truth.X  # where the job wants the plate
        local = correct.correct(tab, T_cmd, model, choice="joint", ik=True)
        # the global calibration's IK from the same seeds as the local one (the targets' joints)
        q_glob, ok_glob = model.ik(tab.Y0 @ T_cmd @ se3.inv(tab.X0), targets)
        solved = local.ik_ok & ok_glob  # joints of an unconverged IK are never driven to
        for i in np.flatnonzero(~solved):
            status = (("local", local.ik_ok[i]), ("global", ok_glob[i]))
            failed = " and ".join(name for name, ok in status if not ok)
            console.print(f"[yellow]job pose {i}: skipped (IK through the {failed} calibration did not "
                          "converge)")
        T_loc, got_loc = land(robot, tracker, local.q_rad[solved], plate, n_samples, console, "local")
        T_glob, got_glob = land(robot, tracker, q_glob[solved], plate, n_samples, console, "global")
    got = got_loc & got_glob  # compare both calibrations on the same poses
    T_want = T_cmd[solved][got]
    figures: dict = {"campaign": cmp, "landing": None}
    if got.any():
        rows = {"global": accuracy_rows(T_want, T_glob[got]), "local": accuracy_rows(T_want, T_loc[got])}
        t = Table(title=f"Achieved vs commanded, {int(got.sum())} of {n_targets} job poses (tracker)",
                  title_justify="left")
        for c in ("calibration", "median eta_deg", "median p_mm", "max p_mm"):
            t.add_column(c, justify="right")
        for name, (e, p, pmax) in rows.items():
            t.add_row(name, f"{e:.4f}", f"{p:.3f}", f"{pmax:.3f}")
        console.print(t)
        figures["landing"] = {k: dict(zip(("eta_median_deg", "p_median_mm", "p_max_mm"), v, strict=True))
                              for k, v in rows.items()}
    else:
        console.print("[yellow]no job pose could be both corrected and measured: no landing figures")
    console.print(f"local entries used: {int((local.entry >= 0).sum())} of {n_targets}; "
                  f"IK converged: local {int(local.ik_ok.sum())}, global {int(ok_glob.sum())} of {n_targets}")
    if REAL_DATA.is_file():
        console.rule("[bold]5. Real data: UR10 + laser tracker (ipa-ur10 series B), 200 held-out poses")
        real = read_poses(REAL_DATA, fmt="6dof", preset="ipa-ur10")
        ev = offline.evaluate(real, RobotModel.load("ur10"), holdout=200, seed=0, neighbours=16)
        report.print_renderable(report.render_comparison(ev), console=console)
        figures["real_holdout"] = ev
    return figures
