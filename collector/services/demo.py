"""`localcal demo`: plan → run → build → eval → corrected job moves on the campaign engine, then real data.

1. Plan: targets in joint space, each with the paper's 16 fiducials (joint offsets of 2-4 deg).
2. Run: the campaign engine (collector.campaign) moves the robot to every pose and measures the three
   SMRs, recording a session folder (MCAP segments); an unreachable or unmeasurable pose is skipped with
   its reason. By default through real processes: `localcal sim cell` on a loopback address (the
   unmodified ur-rtde client) and the tracker on a pseudo-terminal; `--in-process` uses the in-process
   fakes (instant motion); `--robot/--tracker` take any device URLs.
3. Build: global and local calibrations from the session, the paper's comparison, the table.
4. Use: "job" poses near each target, known only in the tracker frame, corrected with the global and
   with the local calibration and driven to; the tracker measures where the plate really landed. Joints
   of an unconverged IK are never driven to, and both calibrations are compared on the same poses.
5. Prove it: the ISO 9283 test (collector.services.validate) on the same cell and processes, nominal
   (the robot's model and the global registration) vs corrected (the field corrector: a Gaussian process
   with the arm trend), both through a table built from a spread of 12 of the campaign's targets (the GP's
   fit grows with the cube of its poses): P1-P5 on the largest cube that passes every check, a few cycles,
   AP and RP of each.
6. Real data: the hold-out comparison on the shipped ipa-ur10 series B (UR10 + Leica tracker).
"""

from __future__ import annotations

import contextlib
import os
import queue
import random
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import numpy as np
from rich.console import Console
from rich.table import Table

from calib import correct, evaluation, se3, table, triplet
from calib.dataset import PoseSet
from calib.kinematics import RobotModel
from calib.plan import HOLDERS, Plan, fiducial_offsets
from collector.campaign.engine import RunOptions
from collector.campaign.planning import Options, make_plan, sample_plan, setup_from_cell
from collector.campaign.progress import ProgressDisplay
from collector.campaign.runner import run_session
from collector.campaign.session import PLAN_FILE, read_poses
from collector.data import IPA_UR10
from collector.errors import UserError
from collector.formats.campaign_csv import write_campaign_csv
from collector.formats.measurements import read_poses as read_file
from collector.reporting import report
from collector.reporting.evaluation_docs import CampaignComparison
from collector.services import offline, validate
from drivers.base import MeasurementFailed, MotionRejected, Robot, Tracker
from drivers.guard import JointEnvelope
from drivers.registry import open_robot, open_tracker
from drivers.sim.cell import Cell, CellConfig

REAL_DATA = IPA_UR10 / "series_B_joint_configurations.csv"
SPEED_DEG_S = 20.0
ACCEL_DEG_S2 = 40.0
ENVELOPE_MARGIN_DEG = 2.0
DEFAULT_TIME_SCALE = 0.005  # accelerated motion of the simulated cell in the real-process demo
SKIPPABLE = (MeasurementFailed, MotionRejected)  # one pose lost; a protective stop or lost link ends the demo
ISO_CYCLES = 3  # ISO 9283 asks for 30; a few keep the demo short and already give RP
ISO_CORRECTOR = "field"
ISO_FIELD_TARGETS = 12  # the field corrector is fitted on this many of the campaign's targets
LANDING_COLUMNS = ("eta_deg: orientation error, the angle between the commanded and the measured plate "
                   "orientation; p_mm: position error, the distance between the commanded and the measured "
                   "plate origin (medians and max over the job poses, in the tracker frame)")
ISO_COLUMNS = ("AP_P_mm: pose accuracy, the distance from the commanded position to the mean of the "
               "positions attained over the cycles; AP_abc_deg: the largest of the mean orientation "
               "deviations about the base x, y, z axes; RP_l_mm: position repeatability, mean + 3 std of "
               "the attained positions' distances to their mean (ISO 9283 Sect. 7.2, robot base frame of "
               "the global registration)")


def choose_targets(cell: Cell, n: int, rng: np.random.Generator) -> np.ndarray:
    """n targets (rad) of the cell whose poses, fiducials and moves pass every plan check (the planner's
    sample_plan, seeded from rng), in the order of that plan."""
    seed = int(rng.integers(0, 2**31 - 1))
    return sample_plan(cell.config, n, seed, samples=4, smrs=3).target_q_rad


def plan_for_targets(
    model: RobotModel, targets_rad: np.ndarray, *, n_fiducials: int = 16, order: str = "target",
    samples: int = 10, settle_s: float = 0.0, speed_deg_s: float = SPEED_DEG_S,
    accel_deg_s2: float = ACCEL_DEG_S2, cell: CellConfig | None = None,
) -> Plan:
    """A plan in the given target order (no path optimisation): each target, then its fiducials (joint
    offsets, never Cartesian), checked like any plan against the cell's tracker, plate and planes (the
    shipped cell's by default), so `run` re-checks it as it does a `localcal plan` one."""
    offs = fiducial_offsets(model.n_joints, n_fiducials)
    opts = Options(order=order, speed_deg_s=speed_deg_s, accel_deg_s2=accel_deg_s2, settle_s=settle_s,
                   samples=samples, smrs=3, envelope_margin_deg=ENVELOPE_MARGIN_DEG, optimize=False)
    setup = setup_from_cell(cell or CellConfig.default(), "default cell" if cell is None else "cell")
    return make_plan(model, np.arange(len(targets_rad)), np.asarray(targets_rad, dtype=float), "paper", offs,
                     setup, opts, {"source": "localcal demo"})


def demo_plan(cfg: CellConfig, n_targets: int, seed: int, samples: int, settle_s: float) -> Plan:
    """The planner's sample_plan: N targets of the cell whose fiducials pass every pre-motion check."""
    return sample_plan(cfg, n_targets, seed, samples=samples, settle_s=settle_s,
                       speed_deg_s=SPEED_DEG_S, accel_deg_s2=ACCEL_DEG_S2, smrs=3)


def job_poses(targets_rad: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Joints of one job pose per target, drawn inside the joint box its fiducials span (its domain)."""
    offsets = fiducial_offsets(targets_rad.shape[1])
    lo, hi = np.minimum(offsets.min(0), 0.0), np.maximum(offsets.max(0), 0.0)
    return targets_rad + rng.uniform(lo, hi, targets_rad.shape)


def measure_pose(robot: Robot, tracker: Tracker, q_rad: np.ndarray, n_samples: int,
                 settle_s: float = 0.0) -> np.ndarray:
    """Move, settle, then measure the three SMRs: their centres (3, 3) mm."""
    robot.move_joints(q_rad, np.radians(SPEED_DEG_S), np.radians(ACCEL_DEG_S2))
    if settle_s > 0:
        time.sleep(settle_s)
    return np.array([tracker.measure(h, n_samples).point_mm for h in HOLDERS])


def land(robot: Robot, tracker: Tracker, q_rad: np.ndarray, plate: triplet.PlateGeometry, n_samples: int,
         console: Console, what: str, settle_s: float = 0.0, index0: int = 0
         ) -> tuple[np.ndarray, np.ndarray]:
    """Drive to each joint vector, measure where the plate landed: (poses (K, 4, 4) in the sensor frame,
    NaN where the pose could not be reached or measured (reported), measured mask (K,))."""
    T = np.full((len(q_rad), 4, 4), np.nan)
    ok = np.zeros(len(q_rad), dtype=bool)
    for i, q in enumerate(q_rad):
        try:
            smr = measure_pose(robot, tracker, q, n_samples, settle_s)
        except SKIPPABLE as exc:
            console.print(f"[yellow]job pose {index0 + i} ({what}): skipped ({exc})")
            continue
        T[i], ok[i] = triplet.register(plate, smr[None])[0][0], True
    return T, ok


def drive_jobs(robot: Robot, tracker: Tracker, tab: table.CalibrationTable, model: RobotModel,
               T_cmd: np.ndarray, seeds_rad: np.ndarray, plate: triplet.PlateGeometry, n_samples: int,
               console: Console, settle_s: float = 0.0) -> dict:
    """Correct the job poses T_cmd (sensor frame) with the local and the global calibration (IK seeded at
    the same joints), drive to those whose IK converged through BOTH (each job pose: local, then global,
    a millimetre apart), measure; compare on the poses measured under both."""
    local = correct.correct(tab, T_cmd, model, choice="joint", ik=True)
    q_glob, ok_glob = model.ik(tab.Y0 @ T_cmd @ se3.inv(tab.X0), seeds_rad)
    solved = local.ik_ok & ok_glob  # joints of an unconverged IK are never driven to
    for i in np.flatnonzero(~solved):
        failed = " and ".join(n for n, ok in (("local", local.ik_ok[i]), ("global", ok_glob[i])) if not ok)
        console.print(f"[yellow]job pose {i}: skipped (IK through the {failed} calibration did not converge)")
    idx = np.flatnonzero(solved)
    n = len(idx)
    T_loc, T_glob = np.full((n, 4, 4), np.nan), np.full((n, 4, 4), np.nan)
    got_loc, got_glob = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    for k, i in enumerate(idx):
        runs = ((local.q_rad[i], T_loc, got_loc, "local"), (q_glob[i], T_glob, got_glob, "global"))
        for q, T, got, what in runs:
            T1, ok1 = land(robot, tracker, q[None], plate, n_samples, console, what, settle_s, int(i))
            T[k], got[k] = T1[0], ok1[0]
    got = got_loc & got_glob  # compare both calibrations on the same poses
    return {"solved": solved, "got": got, "T_want": T_cmd[solved][got], "T_local": T_loc[got],
            "T_global": T_glob[got], "entries_used": int((local.entry >= 0).sum()),
            "ik_local": int(local.ik_ok.sum()), "ik_global": int(ok_glob.sum())}


def accuracy_rows(T_cmd: np.ndarray, T_got: np.ndarray) -> tuple[float, float, float]:
    """Median orientation (deg), median and max position (mm) error of achieved vs commanded poses."""
    eta = np.degrees(se3.relative_angle(T_got[:, :3, :3], T_cmd[:, :3, :3]))
    p = np.linalg.norm(T_got[:, :3, 3] - T_cmd[:, :3, 3], axis=-1)
    return float(np.median(eta)), float(np.median(p)), float(p.max())


SIM_START_S = 120.0  # generous: on a loaded machine the simulator's imports alone can take tens of seconds


@contextlib.contextmanager
def sim_cell_process(cell_file: Path, timeout_s: float = SIM_START_S, tracker: str = "serial"
                     ) -> Iterator[tuple[str, str, subprocess.Popen[str]]]:
    """`localcal sim cell` on a random loopback address: yields (robot URL, tracker URL, the process)
    once it is ready (its controller prints `ur_controller: ready` when every port listens), tracker
    "serial" (a pty) or "tpi" (the emScon TPI emulator on a random port of the same address). It is
    ended on exit, also on error or Ctrl-C. One deadline, timeout_s, for the whole start; a process that
    exits first fails at once. Its stdout is read by a thread (a select on a buffered pipe misses lines
    already read ahead), its stderr goes to a file (a pipe nobody reads fills up and blocks the
    simulator)."""
    host = f"127.{random.randint(100, 250)}.{random.randint(0, 255)}.{random.randint(2, 254)}"
    cmd = [sys.executable, "-m", "collector", "sim", "cell", "--host", host, "--cell", str(cell_file),
           "--baud", "4000000", "--tracker", tracker]
    if tracker == "tpi":
        cmd += ["--tpi-port", str(random.randint(7000, 7999))]
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
        lines: queue.Queue[str] = queue.Queue()
        assert proc.stdout is not None  # stdout=PIPE
        threading.Thread(target=_pump, args=(proc.stdout, lines), daemon=True).start()
        deadline = time.monotonic() + timeout_s
        try:
            tracker_url = _read_line(proc, lines, err, "tracker ", deadline, timeout_s)
            robot_url = _read_line(proc, lines, err, "robot ", deadline, timeout_s)
            _read_line(proc, lines, err, "ur_controller: ready", deadline, timeout_s)
            yield robot_url, tracker_url, proc
        finally:
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)


def _pump(stream: IO[str], lines: queue.Queue[str]) -> None:
    for line in stream:
        lines.put(line)
    lines.put("")  # end of output


def _read_line(proc: subprocess.Popen[str], lines: queue.Queue[str], err: IO[str], prefix: str,
               deadline: float, timeout_s: float) -> str:
    """The rest of the next line starting with prefix; UserError if the process ends first or the
    deadline passes, with what it printed on stderr."""
    while (left := deadline - time.monotonic()) > 0:
        try:
            line = lines.get(timeout=left)
        except queue.Empty:
            break
        if line.startswith(prefix):
            return line[len(prefix):].strip()
        if not line:  # its stdout closed: it has ended or is ending
            try:
                code: int | None = proc.wait(5)
            except subprocess.TimeoutExpired:
                code = None
            raise UserError(f"`localcal sim cell` exited (code {code}) before `{prefix.strip()}`: "
                            f"{_tail(err)}")
    raise UserError(f"`localcal sim cell` not ready within {timeout_s:g} s (no `{prefix.strip()}` line; "
                    f"a heavily loaded machine?): {_tail(err)}")


def _tail(err: IO[str]) -> str:
    err.seek(0)
    return " ".join(err.read().split())[-300:] or "nothing on stderr"


def run_demo(out_dir: Path, n_targets: int = 50, seed: int = 7, n_samples: int = 10,
             robot_url: str | None = None, tracker_url: str | None = None, console: Console | None = None,
             cell_config: Path | None = None, in_process: bool = False,
             time_scale: float = DEFAULT_TIME_SCALE, sim_tracker: str = "serial") -> dict:
    """The demo; returns its figures (also printed). cell_config: the cell TOML (of the simulators when
    --robot/--tracker are given), so that the demo's truth (job poses, achieved errors) is theirs.
    sim_tracker: the tracker `localcal sim cell` serves, "serial" (a pty) or "tpi" (the emScon TPI
    emulator, measured through the tpi:// client)."""
    console = console or Console()
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"--out {out_dir}: is a file, not a folder")
    if (robot_url is None) != (tracker_url is None):
        raise UserError("give both --robot and --tracker, or neither")
    out_dir.mkdir(parents=True, exist_ok=True)  # before the campaign, not after it
    cfg = CellConfig.load(cell_config)
    external = robot_url is not None
    if not external and not in_process and cell_config is None:  # accelerated motion for the simulator
        cfg = cfg.replace(time_scale=time_scale)
        cell_config = out_dir / "cell.toml"
        cell_config.write_text(f"# written by localcal demo: the shipped cell, accelerated\n[motion]\n"
                               f"time_scale = {time_scale!r}\n")
    if in_process:
        cfg = cfg.replace(time_scale=0.0)
    settle = 1.5 * cfg.settle_s * cfg.time_scale + 0.002 if cfg.time_scale > 0 else 0.0
    plan = demo_plan(cfg, n_targets, seed, n_samples, settle)
    model = RobotModel.load(cfg.model)
    session_dir = out_dir / "session"
    if (session_dir / PLAN_FILE).exists():
        shutil.rmtree(session_dir)  # the demo's own previous session
    if sim_tracker not in ("serial", "tpi"):
        raise UserError(f"--tracker {sim_tracker}: a tracker URL, or tpi (the simulated cell's TPI emulator)")
    if sim_tracker == "tpi" and (in_process or external):
        raise UserError("--tracker tpi starts `localcal sim cell --tracker tpi`: not with --in-process or "
                        "--robot")
    how = ("in-process fakes" if in_process else f"{robot_url} + {tracker_url}" if external
           else "`localcal sim cell` (ur-rtde on loopback, tracker on a pty)" if sim_tracker == "serial"
           else "`localcal sim cell --tracker tpi` (ur-rtde on loopback, tracker over emScon TPI)")
    console.rule(f"[bold]1-2. Plan and run: {len(plan.target_id)} targets x "
                 f"{plan.n_poses // max(len(plan.target_id), 1)} poses, {model.name}, {how}")
    cell = Cell(cfg)  # the truth of the simulated cell (the simulators build the same one from cfg)
    with contextlib.ExitStack() as stack:
        if in_process:
            robot_at, tracker_at = "fake", "fake"
        elif robot_url is not None and tracker_url is not None:  # devices already running
            robot_at, tracker_at = robot_url, tracker_url
        else:
            assert cell_config is not None  # the accelerated cell written above, or the one given
            robot_at, tracker_at, _ = stack.enter_context(sim_cell_process(cell_config, tracker=sim_tracker))
        t0 = time.perf_counter()
        with ProgressDisplay(console) as display:
            out = run_session(session_dir, robot_at, tracker_at, plan=plan, options=RunOptions(),
                              subscribers=(display,), cell=cell if in_process else None,
                              meta={"cell": str(cell_config) if cell_config else None})
        res = out.result
        assert res is not None
        console.print(f"{out.message} in {time.perf_counter() - t0:.1f} s; session {session_dir}")
        if not res.finished:
            raise UserError(out.message)
        poses = read_poses(session_dir)
        csv_path = out_dir / "campaign.csv"
        write_campaign_csv(poses, csv_path)
        console.print(f"{len(poses)} poses exported to {csv_path}")

        console.rule("[bold]3. Global vs local hand-eye calibration (the paper's comparison)")
        plate = poses.meta["plate"]
        tab, comparison = evaluation.build_and_compare(poses, model, plate, provenance=str(session_dir))
        table.save(tab, out_dir / "table.json")
        cmp = comparison.to_dict()
        shown = CampaignComparison(mode="campaign", robot=model.name, **cmp)
        report.print_renderable(report.render_comparison(shown), console=console)
        console.print(f"table written to {out_dir / 'table.json'}")

        console.rule("[bold]4. Landing where told: job poses corrected with global vs local calibration")
        truth = cell.truth()
        targets = plan.target_q_rad
        q_job = job_poses(targets, np.random.default_rng(seed + 1))
        T_cmd = se3.inv(truth.Y) @ cell.true_flange(q_job) @ truth.X  # where the job wants the plate
        envelope = JointEnvelope(plan.envelope_lo_rad, plan.envelope_hi_rad)
        with (open_robot(robot_at, cell=cell if in_process else None, envelope=envelope) as robot,
              open_tracker(tracker_at, cell=cell if in_process else None) as tracker):
            t1 = time.perf_counter()
            jobs = drive_jobs(robot, tracker, tab, model, T_cmd, targets, plate, n_samples, console,
                              plan.settle_s)
            jobs["wall_s"] = time.perf_counter() - t1
        landing = print_landing(jobs, len(targets), console)
        console.rule(f"[bold]5. ISO 9283 test: nominal vs corrected ({ISO_CORRECTOR}), {ISO_CYCLES} cycles")
        try:
            iso = iso_test(out_dir, poses, model, cfg, robot_at, tracker_at, cell if in_process else None,
                           n_samples, plan.settle_s, console)
            print_iso(iso, console)
        except UserError as exc:  # a campaign too small or too cramped for a cube: the rest still stands
            iso = None
            console.print(f"[yellow]ISO 9283 test skipped: {exc} (a larger campaign, --targets 12 or more)")
    figures: dict = {"campaign": cmp, "landing": landing, "iso9283": iso, "run": {
        "reason": res.reason, "poses_complete": res.poses_complete, "poses_planned": res.poses_planned,
        "skipped": len(res.skipped), "timing_s": res.timing}}
    if REAL_DATA.is_file():
        console.rule("[bold]6. Real data: UR10 + laser tracker (ipa-ur10 series B), 200 held-out poses")
        real = read_file(REAL_DATA, fmt="6dof", preset="ipa-ur10")
        ev = offline.evaluate(real, RobotModel.load("ur10"), holdout=200, seed=0, neighbours=16)
        report.print_renderable(report.render_comparison(ev), console=console)
        figures["real_holdout"] = ev
    return figures


def print_landing(jobs: dict, n_jobs: int, console: Console) -> dict | None:
    """The job poses' landing errors, global vs local, then the columns in words; the figures."""
    landing = None
    got = jobs["got"]
    if got.any():
        rows = {"global": accuracy_rows(jobs["T_want"], jobs["T_global"]),
                "local": accuracy_rows(jobs["T_want"], jobs["T_local"])}
        t = Table(title=f"Achieved vs commanded, {int(got.sum())} of {n_jobs} job poses (tracker)",
                  title_justify="left")
        for c in ("calibration", "median eta_deg", "median p_mm", "max p_mm"):
            t.add_column(c, justify="right")
        for name, (e, p, pmax) in rows.items():
            t.add_row(name, f"{e:.4f}", f"{p:.3f}", f"{pmax:.3f}")
        console.print(t)
        console.print(f"[dim]{LANDING_COLUMNS}")
        landing = {k: dict(zip(("eta_median_deg", "p_median_mm", "p_max_mm"), v, strict=True))
                   for k, v in rows.items()}
    else:
        console.print("[yellow]no job pose could be both corrected and measured: no landing figures")
    console.print(f"local entries used: {jobs['entries_used']} of {n_jobs}; IK converged: local "
                  f"{jobs['ik_local']}, global {jobs['ik_global']} of {n_jobs}; job moves "
                  f"{jobs['wall_s']:.1f} s")
    return landing


def iso_test(out_dir: Path, poses: PoseSet, model: RobotModel, cfg: CellConfig,
             robot_url: str, tracker_url: str, cell: Cell | None, n_samples: int, settle_s: float,
             console: Console) -> dict:
    """Build the test's table (field corrector, from field_poses; OUT/iso9283/table.json), plan the ISO
    test with the validate service (the cube that passes every check for the corrected joints, the same
    cube for the nominal ones), run both through the same devices as the campaign, and report them side
    by side (validate.session_report; validation.html in OUT/iso9283)."""
    path = out_dir / "iso9283" / "table.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    tab = offline.build(field_poses(poses), model, corrector=ISO_CORRECTOR,
                        provenance={"session": str(out_dir / "session"), "targets": ISO_FIELD_TARGETS})
    table.save(tab, path)
    setup = setup_from_cell(cfg, "cell")

    def plan(corrector: str, centre_mm: np.ndarray | None = None, edge_mm: float | None = None
             ) -> validate.TestPlan:
        return validate.plan_test(tab, model, corrector, setup, cycles=ISO_CYCLES, table_path=str(path),
                                  centre_mm=centre_mm, edge_mm=edge_mm, samples=n_samples, settle_s=settle_s,
                                  speed_deg_s=SPEED_DEG_S, accel_deg_s2=ACCEL_DEG_S2)

    corr = plan(ISO_CORRECTOR)
    nom = plan("global", corr.centre_mm, corr.edge_mm)  # the same cube, nominal joints
    folders = []
    for name, t in (("nominal", nom), ("corrected", corr)):
        if t.failures:
            raise UserError(f"ISO 9283 test ({name}): plan checks failed: {' | '.join(t.failures)}")
        folder = out_dir / f"iso-{name}"
        if (folder / PLAN_FILE).exists():
            shutil.rmtree(folder)  # the demo's own previous test
        t0 = time.perf_counter()
        out = run_session(folder, robot_url, tracker_url, plan=t.plan, options=RunOptions(), cell=cell)
        console.print(f"{name}: {out.message} in {time.perf_counter() - t0:.1f} s; session {folder}")
        if out.result is None or not out.result.finished:
            raise UserError(f"ISO 9283 test ({name}): {out.message}")
        folders.append(folder)
    from collector.reporting import report_html

    d = validate.session_report(folders, model.name)
    written = report_html.write_validation(d, out_dir / "iso9283")
    c = d["blocks"][0]["cube"]
    console.print(f"cube {c['edge_mm']:g} mm at ({', '.join(f'{x:.0f}' for x in c['centre_mm'])}) mm, plane "
                  f"{c['plane']}; page {written[-1]}")
    return d


def field_poses(poses: PoseSet) -> PoseSet:
    """The campaign's poses of ISO_FIELD_TARGETS targets spread over all of them (every k-th): the table of
    the ISO test (a GP field's fit grows with the cube of its poses; its arm trend needs poses all over
    the arm's range)."""
    ids = poses.target_ids
    keep = ids[np.linspace(0, len(ids) - 1, min(ISO_FIELD_TARGETS, len(ids))).round().astype(int)]
    return poses.subset(np.isin(poses.target, keep))


def print_iso(d: dict, console: Console) -> None:
    """AP and RP per pose, nominal beside corrected, then the columns in words."""
    blocks = d["blocks"]
    t = Table(title=f"ISO 9283 pose accuracy and repeatability, {d['cycles']} cycles per pose (tracker, "
              "robot base)", title_justify="left")
    t.add_column("pose", justify="right")
    for b in blocks:
        for c in ("AP_P_mm", "AP_abc_deg", "RP_l_mm"):
            t.add_column(f"{b['key']} {c}", justify="right")
    for i in range(len(blocks[0]["poses"])):
        row = [blocks[0]["poses"][i]["pose"]]
        for b in blocks:
            p = b["poses"][i]
            abc = max(abs(p[f"AP_{k}_deg"]) for k in "abc")
            rp = "-" if p["RP_l_mm"] is None else f"{p['RP_l_mm']:.3f}"
            row += [f"{p['AP_P_mm']:.3f}", f"{abc:.4f}", rp]
        t.add_row(*row)
    console.print(t)
    console.print(f"[dim]{ISO_COLUMNS}; nominal: commanded through the robot's own model and the global "
                  f"hand-eye registration; corrected: through the {ISO_CORRECTOR} corrector of a table built "
                  f"from {ISO_FIELD_TARGETS} of the campaign's targets.")
    for b in blocks:
        s = b["summary"]
        rp = "-" if s["RP_l_max_mm"] is None else f"{s['RP_l_max_mm']:.3f} mm"
        console.print(f"{b['label']}: AP_P median {s['AP_P_median_mm']:.3f} mm, max "
                      f"{s['AP_P_max_mm']:.3f} mm; RP_l max {rp}")
